//! How fast a BFM moves when Direction's joint-conditioning prompt asks for a speed: for each
//! asked speed, 32 environments run the Direction task with that fixed target speed (the task's
//! own prompt: the pelvis's position, heading and ground velocity 0.5 s and 1 s ahead) and the
//! BFM alone acts (no task token, deterministic, through the runtime's engine). Prints, over the
//! steps after the first second of each 10-s episode, the mean root speed along the asked
//! direction (over every episode, and over those that never fell), the share of episodes that
//! fell and when their falls came, and the falls of episodes that start facing within 90 degrees
//! of the asked direction against those that start facing further away. `--start stand` starts
//! the episodes in the standing clip's pose instead of the rest pose; `--turn-rate DEG` lets the
//! prompt's pelvis face at most DEG degrees per second of look-ahead beyond the pelvis's own
//! heading (`DirectionConfig::prompt_turn_rate`) instead of facing the direction at once. The Direction ceiling at a top speed comes
//! from `examples/ceilings`.
//!
//! ```sh
//! cargo run --release -p tasktokens-trainer --example prompt_speed -- runs/bfm/bfm.safetensors 1,2,3,4 --start stand
//! ```

use anyhow::{Context, Result};
use rapier3d::glamx::{Quat, Vec3};
use tasktokens_runtime::BfmFile;
use tasktokens_trainer::ppo::{EnginePolicy, VecEnv as _};
use tasktokens_trainer::sim::tasks::{
    heading_of, Direction, DirectionConfig, TaskKind, CONTROL_DT,
};
use tasktokens_trainer::sim::vec_env::{StartPose, VecEnvConfig};
use tasktokens_trainer::sim_env::SimTaskEnv;

fn main() -> Result<()> {
    let mut args = std::env::args().skip(1);
    let path = args.next().context(
        "usage: prompt_speed BFM [SPEEDS, e.g. 1,2,3,4] [--start rest|stand] [--turn-rate DEG]",
    )?;
    let mut rest: Vec<String> = args.collect();
    // `--start stand` starts every episode in the standing clip's pose (default: the rest pose).
    let start_pose = match rest.iter().position(|a| a == "--start") {
        Some(k) => {
            let v = rest
                .get(k + 1)
                .context("--start needs rest or stand")?
                .clone();
            rest.drain(k..k + 2);
            match v.as_str() {
                "rest" => StartPose::Rest,
                "stand" => StartPose::Stand,
                other => anyhow::bail!("--start {other}: expected rest or stand"),
            }
        }
        None => StartPose::Rest,
    };
    let turn_rate = match rest.iter().position(|a| a == "--turn-rate") {
        Some(k) => {
            let v: f32 = rest.get(k + 1).context("--turn-rate DEG")?.parse()?;
            rest.drain(k..k + 2);
            Some(v.to_radians())
        }
        None => None,
    };
    let speeds: Vec<f32> = rest
        .into_iter()
        .next()
        .unwrap_or_else(|| "1,2,3,4".into())
        .split(',')
        .map(|s| s.parse().with_context(|| format!("speed {s:?}")))
        .collect::<Result<_>>()?;
    let bfm = BfmFile::load(&path).with_context(|| path.clone())?;
    let (n, steps) = (32usize, 300usize);
    println!("{path}: Direction prompt only, {n} episodes of {steps} steps per asked speed");
    println!(
        "| asked speed (m/s) | speed along the direction (m/s), after 1 s | the same, episodes that never fell | episodes that fell | falls between (s) | fell, starting within 90 degrees of the direction / beyond |"
    );
    println!("|---|---|---|---|---|---|");
    for &v in &speeds {
        let direction = DirectionConfig {
            speed_range: [v, v + 1e-3],
            speed_change: 1e-3,
            zero_speed_probability: 0.0,
            // One target per episode.
            change_every: steps + 1,
            prompt_turn_rate: turn_rate,
            ..DirectionConfig::default()
        };
        let cfg = VecEnvConfig {
            num_envs: n,
            task: TaskKind::Direction,
            seed: 21,
            max_episode_steps: steps,
            early_termination: true,
            start_pose,
            ..VecEnvConfig::default()
        };
        let mut env = SimTaskEnv::with_tasks(cfg, &bfm.config, &|_| {
            Box::new(Direction::new(direction.clone()))
        })?
        .with_prompt(true)?;
        let spec = env.obs_spec();
        let mut policy = EnginePolicy::new(&bfm, &spec, n)?;
        let bodies = bfm.config.skeleton.num_bodies();
        // Per episode: the summed speed along the direction and its samples.
        let mut along = vec![(0f64, 0usize); n];
        let mut fell = vec![false; n];
        let mut fall_times = Vec::new();
        let mut ended = vec![false; n];
        let mut turn = vec![0f32; n];
        for step in 0..steps {
            // The asked direction: the task's target, which Direction's observation (the first
            // two entries of the encoder input) holds in the pelvis's heading frame. (A prompt
            // with a turn rate moves along a heading of its own, not the target.)
            let width = env.sim().encoder_input_size();
            let dirs: Vec<Option<[f32; 2]>> = (0..n)
                .map(|i| {
                    let r = Quat::from_array(env.sim().body_states()[i * bodies].rotation);
                    let obs = &env.sim().encoder_inputs()[i * width..];
                    let d = Quat::from_rotation_z(heading_of(r)) * Vec3::new(obs[0], obs[1], 0.0);
                    (d.length() > 1e-6).then(|| {
                        let d = d.normalize();
                        [d.x, d.y]
                    })
                })
                .collect();
            if step == 0 {
                for i in 0..n {
                    // The pelvis's forward axis (x) against the asked direction.
                    let f =
                        Quat::from_array(env.sim().body_states()[i * bodies].rotation) * Vec3::X;
                    if let Some(d) = dirs[i] {
                        turn[i] = (f.x * d[0] + f.y * d[1])
                            .clamp(-1.0, 1.0)
                            .acos()
                            .to_degrees();
                    }
                }
            }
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
                    if fell[i] {
                        fall_times.push((step + 1) as f32 * CONTROL_DT);
                    }
                    continue;
                }
                if step as f32 * CONTROL_DT >= 1.0 {
                    if let Some(d) = dirs[i] {
                        let p = env.sim().body_states()[i * bodies].position;
                        let dx = [p[0] - before[i][0], p[1] - before[i][1]];
                        along[i].0 += ((dx[0] * d[0] + dx[1] * d[1]) / CONTROL_DT) as f64;
                        along[i].1 += 1;
                    }
                }
            }
        }
        let mean = |keep: &dyn Fn(usize) -> bool| {
            let (sum, count) = (0..n)
                .filter(|i| keep(*i))
                .fold((0f64, 0usize), |(s, c), i| (s + along[i].0, c + along[i].1));
            match count {
                0 => "-".to_string(),
                c => format!("{:.2}", sum / c as f64),
            }
        };
        let falls = fell.iter().filter(|f| **f).count();
        let by_turn = |wide: bool| {
            let ids: Vec<usize> = (0..n).filter(|i| (turn[*i] > 90.0) == wide).collect();
            let f = ids.iter().filter(|i| fell[**i]).count();
            format!("{f}/{}", ids.len())
        };
        let span = fall_times
            .iter()
            .fold(None, |r: Option<(f32, f32)>, t| {
                Some(r.map_or((*t, *t), |(a, b)| (a.min(*t), b.max(*t))))
            })
            .map_or("-".to_string(), |(a, b)| format!("{a:.1}-{b:.1}"));
        println!(
            "| {v:.1} | {} | {} | {:.0}% ({falls}/{n}) | {span} | {} / {} |",
            mean(&|_| true),
            mean(&|i| !fell[i]),
            100.0 * falls as f64 / n as f64,
            by_turn(false),
            by_turn(true),
        );
    }
    Ok(())
}
