//! The `train` command: PPO of a task encoder through the frozen BFM on a simulator task (or the
//! fine-tune and from-scratch baselines), with a JSON-lines log and the encoder saved after every
//! update in the runtime's task-encoder format.

use std::io::Write;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use tasktokens_runtime::config::BfmConfig;
use tasktokens_runtime::{BfmFile, TaskEncoderFile};

use crate::ppo::{MlpPolicy, Policy, Ppo, PpoConfig, TaskTokensPolicy, UpdateStats, VecEnv as _};
use crate::sim::tasks::TaskKind;
use crate::sim::vec_env::VecEnvConfig;
use crate::sim_env::SimTaskEnv;

/// Arguments of `tasktokens train`.
#[derive(clap::Args, Clone, Debug)]
pub struct TrainArgs {
    /// Task: direction, steering, reach, strike or long_jump.
    #[arg(long, default_value = "direction")]
    pub task: String,
    /// The frozen BFM file. Without it, `--random-bfm` must be given.
    #[arg(long)]
    pub bfm: Option<PathBuf>,
    /// Use a freshly initialised compact SMPL BFM (pipeline and throughput checks only: an
    /// untrained BFM cannot walk).
    #[arg(long)]
    pub random_bfm: bool,
    /// Train every BFM weight too (the fine-tune baseline).
    #[arg(long)]
    pub finetune: bool,
    /// Train an MLP policy on [self observation, task input] with no BFM (the from-scratch baseline).
    #[arg(long)]
    pub from_scratch: bool,
    /// Task encoder hidden widths (the last layer to d_model is added).
    #[arg(long, value_delimiter = ',', default_value = "512,512,512")]
    pub encoder_widths: Vec<usize>,
    /// Parallel simulated environments (public: 1024).
    #[arg(long, default_value_t = 64)]
    pub num_envs: usize,
    /// Number of PPO updates.
    #[arg(long, default_value_t = 20)]
    pub updates: u64,
    /// Episode length in control steps (TASKS.md: 1000 in training).
    #[arg(long, default_value_t = 1000)]
    pub episode_steps: usize,
    /// Output folder: `encoder.safetensors` and `log.jsonl`.
    #[arg(long, default_value = "runs/train")]
    pub out: PathBuf,
    /// PPO settings.
    #[command(flatten)]
    pub ppo: PpoConfig,
}

fn log_line(log: &mut std::fs::File, s: &UpdateStats) -> Result<()> {
    writeln!(log, "{}", serde_json::to_string(s)?)?;
    Ok(())
}

fn run_loop<P: Policy>(
    ppo: &mut Ppo<P>,
    env: &mut SimTaskEnv,
    args: &TrainArgs,
    mut after_update: impl FnMut(&Ppo<P>) -> Result<()>,
) -> Result<()> {
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let log_path = args.out.join("log.jsonl");
    let mut log = std::fs::File::create(&log_path)
        .with_context(|| format!("creating {}", log_path.display()))?;
    let start = Instant::now();
    let (mut sim_s, mut learn_s) = (0.0, 0.0);
    for _ in 0..args.updates {
        let s = ppo.iteration(env)?;
        sim_s += s.rollout_seconds;
        learn_s += s.learn_seconds;
        log_line(&mut log, &s)?;
        after_update(ppo)?;
        println!(
            "update {:4}  steps {:8}  {:6.0} steps/s  reward {:.4}  episodes {:4}  success {:.2}  kl {:.4}  clip {:.3}  ev {:.2}",
            s.update,
            s.env_steps,
            s.env_steps as f64 / start.elapsed().as_secs_f64(),
            s.mean_reward,
            s.episodes,
            s.success_rate,
            s.approx_kl,
            s.clip_fraction,
            s.explained_variance
        );
    }
    let total = start.elapsed().as_secs_f64();
    println!(
        "done: {} env steps in {total:.1} s; rollout (simulation + policy forward) {sim_s:.1} s, learning {learn_s:.1} s ({:.0}% of wall time)",
        ppo.env_steps,
        100.0 * learn_s / total
    );
    Ok(())
}

/// Runs `tasktokens train`.
pub fn run(args: TrainArgs) -> Result<()> {
    let Some(task) = TaskKind::parse(&args.task) else {
        bail!(
            "unknown task `{}` (direction, steering, reach, strike, long_jump)",
            args.task
        )
    };
    let bfm = match (&args.bfm, args.random_bfm) {
        (Some(p), false) => BfmFile::load(p)?,
        (None, true) => BfmFile::random(BfmConfig::compact_smpl(), args.ppo.seed)?,
        (Some(_), true) => bail!("give either --bfm or --random-bfm, not both"),
        (None, false) if args.from_scratch => BfmFile::random(BfmConfig::compact_smpl(), 0)?,
        (None, false) => bail!("--bfm PATH is required (or --random-bfm for a pipeline check)"),
    };
    let env_cfg = VecEnvConfig {
        num_envs: args.num_envs,
        task,
        seed: args.ppo.seed,
        max_episode_steps: args.episode_steps,
        ..VecEnvConfig::default()
    };
    let mut env = SimTaskEnv::new(env_cfg, &bfm.config)?;
    let spec = env.obs_spec();
    let input = spec.fields[spec.index("task_input").expect("always provided")].1;
    println!(
        "task {} ({} envs, encoder input {input}), {} mode",
        args.task,
        args.num_envs,
        if args.from_scratch {
            "from-scratch"
        } else if args.finetune {
            "fine-tune"
        } else {
            "task-tokens"
        }
    );
    if args.from_scratch {
        let policy = MlpPolicy::new(
            &spec,
            &["self_obs", "task_input"],
            &[1024, 1024, 512],
            env.action_size(),
            bfm.config.action_log_sigma,
            args.ppo.seed,
        )?;
        let mut ppo = Ppo::new(policy, spec, args.ppo.clone())?;
        return run_loop(&mut ppo, &mut env, &args, |_| Ok(()));
    }
    let mut template =
        TaskEncoderFile::random(&bfm, &args.task, input, &args.encoder_widths, args.ppo.seed)?;
    template.config.provenance.insert(
        "command".into(),
        std::env::args().collect::<Vec<_>>().join(" ").into(),
    );
    let policy = TaskTokensPolicy::new(&bfm, &template, &spec, args.finetune)?;
    let trainable: usize = policy.trainable().iter().map(|v| v.elem_count()).sum();
    println!("trainable actor parameters: {trainable}");
    let mut ppo = Ppo::new(policy, spec, args.ppo.clone())?;
    let out = args.out.join("encoder.safetensors");
    run_loop(&mut ppo, &mut env, &args, |p| {
        let mut f = p.policy.encoder_file(&template)?;
        f.config
            .provenance
            .insert("updates".into(), p.updates.into());
        f.config
            .provenance
            .insert("env_steps".into(), p.env_steps.into());
        f.save(&out)?;
        Ok(())
    })
}
