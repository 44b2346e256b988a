//! How well a tracking expert (`pretrain expert --track`) follows each clip: per clip, episodes
//! from the clip's beginning at a random heading, played as recorded (no time warp, no mirror),
//! deterministic actions, each ending when a body
//! drifts more than 0.5 m from its reference, when a clip that does not loop ends, or after
//! `max(clip length, 5 s)`. Prints per clip the share of episodes that tracked to the end, the
//! mean time tracked, the mean body position error and the mean largest drift, as a Markdown
//! table.
//!
//! ```sh
//! cargo run --release -p tasktokens-trainer --example track_eval -- runs/track/checkpoint.safetensors [EPISODES] [CLIPS]
//! ```
//!
//! EPISODES defaults to 256 per clip. CLIPS (comma separated bundled clip names or
//! `*.motion.safetensors` files) defaults to the motion files the expert trained on, else to the
//! default Track task's ([`DEFAULT_TRACK_CLIPS`]).

use std::path::PathBuf;
use std::sync::Arc;

use anyhow::{bail, Context, Result};
use tasktokens_runtime::config::BfmConfig;
use tasktokens_trainer::checkpoint;
use tasktokens_trainer::motion::{bundled, MotionClip};
use tasktokens_trainer::ppo::{Policy, VecEnv as _};
use tasktokens_trainer::sim::tasks::{
    TaskKind, Track, TrackConfig, CONTROL_DT, DEFAULT_TRACK_CLIPS,
};
use tasktokens_trainer::sim::vec_env::VecEnvConfig;
use tasktokens_trainer::sim_env::SimTaskEnv;
use tasktokens_trainer::train::{mlp_policy, mlp_widths_of};

fn main() -> Result<()> {
    let mut args = std::env::args().skip(1);
    let Some(path) = args.next().map(PathBuf::from) else {
        bail!("usage: track_eval CHECKPOINT [EPISODES] [CLIPS]");
    };
    let episodes: usize = match args.next() {
        Some(e) => e.parse().with_context(|| format!("EPISODES `{e}`"))?,
        None => 256,
    };
    let meta = checkpoint::read_meta(&path).with_context(|| format!("{}", path.display()))?;
    // The clips: as given (bundled names or motion files), else the ones the expert trained on.
    let clips = args
        .next()
        .unwrap_or_else(|| match meta.extra.get("motions") {
            Some(serde_json::Value::Array(files)) => files
                .iter()
                .filter_map(|f| f.as_str())
                .collect::<Vec<_>>()
                .join(","),
            _ => DEFAULT_TRACK_CLIPS
                .iter()
                .map(|(n, _)| *n)
                .collect::<Vec<_>>()
                .join(","),
        });
    if meta.extra["task"].as_str().and_then(TaskKind::parse) != Some(TaskKind::Track) {
        bail!(
            "{} is not a tracking expert ({})",
            path.display(),
            meta.extra
        );
    }
    let config = BfmConfig::compact_smpl();
    println!(
        "{} (update {}), {episodes} episodes per clip from the clip's start, random headings",
        path.display(),
        meta.updates
    );
    println!("| clip | episode length (s) | tracked to the end | mean time tracked (s) | mean body error (cm) | mean largest drift (cm) |");
    println!("|---|---|---|---|---|---|");
    for name in clips.split(',') {
        let clip = Arc::new(if name.ends_with(".safetensors") {
            MotionClip::load(name)?
        } else {
            bundled(name)?
        });
        let seconds = if clip.looping {
            clip.duration().max(5.0)
        } else {
            clip.duration()
        };
        let steps = (seconds / CONTROL_DT).ceil() as usize;
        let track = TrackConfig {
            clips: vec![clip.clone()],
            clip_weights: Vec::new(),
            random_start: false,
            time_warp: [1.0, 1.0],
            ..TrackConfig::default()
        };
        let (mut done, mut tracked, mut error, mut drift) = (0usize, 0usize, 0f64, 0f64);
        let mut tracked_steps = 0usize;
        // One episode per environment (the first), in batches of at most 64: environments
        // whose episodes fail early would otherwise contribute more episodes.
        let mut batch = 0;
        while done < episodes {
            let n = (episodes - done).min(64);
            let cfg = VecEnvConfig {
                num_envs: n,
                task: TaskKind::Track,
                seed: 11 + batch,
                max_episode_steps: steps,
                early_termination: true,
                pose_input: Default::default(),
                sim: Default::default(),
            };
            batch += 1;
            let mut env =
                SimTaskEnv::with_tasks(cfg, &config, &|_| Box::new(Track::new(track.clone())))?;
            let spec = env.obs_spec();
            let policy = mlp_policy(
                &spec,
                &mlp_widths_of(&meta)?,
                env.action_size(),
                config.action_log_sigma,
                0,
            )?;
            checkpoint::load_actor(&policy.trainable(), &path)?;
            let mut ended = vec![false; n];
            while ended.iter().any(|e| !e) {
                let obs = env.observe()?;
                let fields = spec.tensors(&obs)?;
                let mu: Vec<f32> = policy.mean(&fields)?.flatten_all()?.to_vec1()?;
                env.step(&mu)?;
                for (i, end) in env.sim().episode_ends().iter().enumerate() {
                    let Some(end) = end.as_ref().filter(|_| !ended[i]) else {
                        continue;
                    };
                    ended[i] = true;
                    done += 1;
                    tracked += end.success as usize;
                    tracked_steps += end.length;
                    let metric = |k: &str| {
                        end.metrics
                            .iter()
                            .find(|(m, _)| *m == k)
                            .map_or(0.0, |(_, v)| *v as f64)
                    };
                    error += metric("mean_body_error_m");
                    drift += metric("max_drift_m");
                }
            }
        }
        let d = done as f64;
        println!(
            "| {name} | {seconds:.2} | {:.1}% ({tracked}/{done}) | {:.2} | {:.1} | {:.1} |",
            100.0 * tracked as f64 / d,
            tracked_steps as f64 * CONTROL_DT as f64 / d,
            100.0 * error / d,
            100.0 * drift / d
        );
    }
    Ok(())
}
