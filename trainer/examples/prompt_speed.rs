//! How fast a BFM moves when Direction's joint-conditioning prompt asks for a speed: for each
//! asked speed, 32 environments run the Direction task with that fixed target speed (the task's
//! own prompt: the pelvis's position, heading and ground velocity 0.5 s and 1 s ahead) and the
//! BFM alone acts (no task token, deterministic, through the runtime's engine). Prints, over the
//! steps after the first second of each 10-s episode, the mean root speed along the asked
//! direction and the share of episodes that fell. The Direction ceiling at a top speed comes
//! from `examples/ceilings`.
//!
//! ```sh
//! cargo run --release -p tasktokens-trainer --example prompt_speed -- runs/bfm/bfm.safetensors 1,2,3,4
//! ```

use anyhow::{Context, Result};
use tasktokens_runtime::BfmFile;
use tasktokens_trainer::ppo::{EnginePolicy, VecEnv as _};
use tasktokens_trainer::sim::tasks::{Direction, DirectionConfig, TaskKind, CONTROL_DT};
use tasktokens_trainer::sim::vec_env::VecEnvConfig;
use tasktokens_trainer::sim_env::SimTaskEnv;

fn main() -> Result<()> {
    let mut args = std::env::args().skip(1);
    let path = args
        .next()
        .context("usage: prompt_speed BFM [SPEEDS, e.g. 1,2,3,4]")?;
    let speeds: Vec<f32> = args
        .next()
        .unwrap_or_else(|| "1,2,3,4".into())
        .split(',')
        .map(|s| s.parse().with_context(|| format!("speed {s:?}")))
        .collect::<Result<_>>()?;
    let bfm = BfmFile::load(&path).with_context(|| path.clone())?;
    let (n, steps) = (32usize, 300usize);
    println!("{path}: Direction prompt only, {n} episodes of {steps} steps per asked speed");
    println!(
        "| asked speed (m/s) | speed along the direction (m/s), after 1 s | episodes that fell |"
    );
    println!("|---|---|---|");
    for &v in &speeds {
        let direction = DirectionConfig {
            speed_range: [v, v + 1e-3],
            speed_change: 1e-3,
            zero_speed_probability: 0.0,
            // One target per episode.
            change_every: steps + 1,
            ..DirectionConfig::default()
        };
        let cfg = VecEnvConfig {
            num_envs: n,
            task: TaskKind::Direction,
            seed: 21,
            max_episode_steps: steps,
            early_termination: true,
            ..VecEnvConfig::default()
        };
        let mut env = SimTaskEnv::with_tasks(cfg, &bfm.config, &|_| {
            Box::new(Direction::new(direction.clone()))
        })?
        .with_prompt(true)?;
        let spec = env.obs_spec();
        let mut policy = EnginePolicy::new(&bfm, &spec, n)?;
        let bodies = bfm.config.skeleton.num_bodies();
        let (mut along, mut samples) = (0f64, 0usize);
        let mut fell = vec![false; n];
        let mut ended = vec![false; n];
        for step in 0..steps {
            // The asked direction, from the prompt's root velocity.
            let dirs: Vec<Option<[f32; 2]>> = (0..n)
                .map(|i| {
                    env.sim().prompt(i).and_then(|p| {
                        p.targets.iter().find_map(|t| t.root_velocity).map(|u| {
                            let l = (u[0] * u[0] + u[1] * u[1]).sqrt().max(1e-6);
                            [u[0] / l, u[1] / l]
                        })
                    })
                })
                .collect();
            let before: Vec<[f32; 2]> = (0..n)
                .map(|i| {
                    let p = env.sim().body_states()[i * bodies].position;
                    [p[0], p[1]]
                })
                .collect();
            let obs = env.observe()?;
            let mu = policy.mean(&obs)?;
            let out = env.step(&mu)?;
            for i in 0..n {
                if ended[i] {
                    continue;
                }
                if out.dones[i] {
                    ended[i] = true;
                    fell[i] = step + 1 < steps;
                    continue;
                }
                if step as f32 * CONTROL_DT >= 1.0 {
                    if let Some(d) = dirs[i] {
                        let p = env.sim().body_states()[i * bodies].position;
                        let dx = [p[0] - before[i][0], p[1] - before[i][1]];
                        along += ((dx[0] * d[0] + dx[1] * d[1]) / CONTROL_DT) as f64;
                        samples += 1;
                    }
                }
            }
        }
        println!(
            "| {v:.1} | {:.2} | {:.0}% ({}/{n}) |",
            along / samples.max(1) as f64,
            100.0 * fell.iter().filter(|f| **f).count() as f64 / n as f64,
            fell.iter().filter(|f| **f).count()
        );
    }
    Ok(())
}
