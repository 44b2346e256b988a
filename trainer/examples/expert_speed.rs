//! How fast a pretraining expert walks: runs an MLP expert checkpoint (`pretrain expert`) with
//! deterministic actions on its Goals task for 300 steps in 32 environments and prints, over the
//! steps after the first second, the mean root speed along walking goals against their mean
//! goal speed, the mean velocity error, and the mean speed under standing goals. An optional
//! second argument runs with the virtual assistant at that strength (`train --assist`), to see
//! what an expert trained with it does while still helped.
//!
//! ```sh
//! cargo run --release -p tasktokens-trainer --example expert_speed -- runs/expert/checkpoint.safetensors [ASSIST]
//! ```

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use tasktokens_runtime::config::BfmConfig;
use tasktokens_trainer::checkpoint;
use tasktokens_trainer::ppo::{Policy, VecEnv as _};
use tasktokens_trainer::sim::tasks::TaskKind;
use tasktokens_trainer::sim::vec_env::VecEnvConfig;
use tasktokens_trainer::sim_env::{SimTaskEnv, TASK_OBS};
use tasktokens_trainer::train::load_mlp_actor;

/// Offset of the root's heading-frame linear velocity in the self observation (HUMANOID.md §3:
/// height 1, positions 69, rotations 144).
const ROOT_VELOCITY: usize = 1 + 69 + 144;

fn main() -> Result<()> {
    let Some(path) = std::env::args().nth(1).map(PathBuf::from) else {
        bail!("usage: expert_speed CHECKPOINT (a `pretrain expert` checkpoint.safetensors)");
    };
    let meta = checkpoint::read_meta(&path).with_context(|| format!("{}", path.display()))?;
    let record = tasktokens_trainer::run_record::RunRecord::of_checkpoint(&meta)?;
    let task = TaskKind::parse(&record.task)
        .filter(|t| matches!(t, TaskKind::Goals | TaskKind::GoalsGait))
        .with_context(|| format!("{} is not a Goals expert ({})", path.display(), meta.extra))?;
    let assist: f32 = match std::env::args().nth(2) {
        Some(a) => a
            .parse()
            .with_context(|| format!("ASSIST `{a}` is not a number"))?,
        None => 0.0,
    };
    let config = BfmConfig::compact_smpl();
    let n = 32;
    let cfg = VecEnvConfig {
        num_envs: n,
        task,
        seed: 7,
        max_episode_steps: 300,
        early_termination: true,
        pose_input: Default::default(),
        sim: tasktokens_trainer::sim::SimConfig {
            assist,
            ..Default::default()
        },
        ..VecEnvConfig::default()
    };
    let mut env = SimTaskEnv::new(cfg, &config)?;
    let spec = env.obs_spec();
    let policy = load_mlp_actor(
        &spec,
        &meta,
        path.as_ref(),
        env.action_size(),
        config.action_log_sigma,
    )?;
    let (so, to) = (
        spec.index("self_obs").unwrap(),
        spec.index(TASK_OBS).unwrap(),
    );
    let (ss, ts) = (spec.fields[so].1, spec.fields[to].1);
    let (mut walking, mut along, mut goal, mut error) = (0usize, 0f64, 0f64, 0f64);
    let (mut standing, mut stand_speed, mut ends) = (0usize, 0f64, 0usize);
    for t in 0..300 {
        let obs = env.observe()?;
        let fields = spec.tensors(&obs)?;
        let mu: Vec<f32> = policy.mean(&fields)?.flatten_all()?.to_vec1()?;
        if t >= 30 {
            for i in 0..n {
                let s = &obs[so][i * ss..(i + 1) * ss];
                // Task observation: walking direction (heading frame, 2), speed, ...
                let g = &obs[to][i * ts..(i + 1) * ts];
                let v = [s[ROOT_VELOCITY], s[ROOT_VELOCITY + 1]];
                if g[2] > 0.0 {
                    walking += 1;
                    along += (v[0] * g[0] + v[1] * g[1]) as f64;
                    goal += g[2] as f64;
                    error += (v[0] - g[0] * g[2]).hypot(v[1] - g[1] * g[2]) as f64;
                } else {
                    standing += 1;
                    stand_speed += v[0].hypot(v[1]) as f64;
                }
            }
        }
        ends += env.step(&mu)?.dones.iter().filter(|d| **d).count();
    }
    let w = walking.max(1) as f64;
    println!(
        "{} (update {}, assist {assist}): walking goals: speed along the goal {:.3} m/s (goal {:.3}), velocity error {:.3} m/s over {walking} steps; standing goals: speed {:.3} m/s over {standing} steps; episodes ended before step 300: {}",
        path.display(),
        meta.updates,
        along / w,
        goal / w,
        error / w,
        stand_speed / standing.max(1) as f64,
        ends.saturating_sub(n)
    );
    Ok(())
}
