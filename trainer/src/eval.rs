//! The `eval` command: success rate, mean return and mean episode length of a policy over N
//! seeded episodes of 300 steps with deterministic actions (the action means), and the paper's
//! out-of-distribution sweeps (Figure 4: success as ground friction and gravity are scaled).
//!
//! Policies: a trained task encoder through the frozen BFM (`--encoder`), the frozen BFM with no
//! task token fed the task's joint-conditioning prompt through its target-pose tokens
//! (`--prompt-only`, the "J.C. only" row), or a from-scratch MLP restored from a training
//! checkpoint (`--mlp-checkpoint`). With `--encoder`, `--prompt` also feeds the prompt (an encoder
//! trained with `train --prompt`, the "+ J.C." rows).

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use serde::Serialize;
use tasktokens_runtime::config::BfmConfig;
use tasktokens_runtime::{BfmFile, TaskEncoderFile};

use crate::checkpoint;
use crate::ppo::{FrozenBfmPolicy, ObsSpec, Policy, TaskTokensPolicy, VecEnv as _};
use crate::sim::tasks::TaskKind;
use crate::sim::vec_env::VecEnvConfig;
use crate::sim::SimConfig;
use crate::sim_env::SimTaskEnv;

/// Arguments of `tasktokens eval`.
#[derive(clap::Args, Clone, Debug)]
pub struct EvalArgs {
    /// Task: direction, steering, reach, strike or long_jump (the paper's Figure 4 is steering).
    #[arg(long, default_value = "direction")]
    pub task: String,
    /// The frozen BFM file. Without it, `--random-bfm` must be given.
    #[arg(long)]
    pub bfm: Option<PathBuf>,
    /// Use a freshly initialised compact SMPL BFM (seeded with `--bfm-seed`; pipeline checks only).
    #[arg(long)]
    pub random_bfm: bool,
    /// Seed of the random BFM (`train --random-bfm` uses its `--seed`).
    #[arg(long, default_value_t = 0)]
    pub bfm_seed: u64,
    /// The trained task encoder (runtime task-encoder format, e.g. `runs/train/encoder.safetensors`).
    #[arg(long)]
    pub encoder: Option<PathBuf>,
    /// With `--encoder`: the fine-tune baseline, every BFM weight (and the encoder) restored from
    /// this `train --finetune` checkpoint.
    #[arg(long)]
    pub finetune_checkpoint: Option<PathBuf>,
    /// No task encoder: the frozen BFM with the task's joint-conditioning prompt (the "J.C. only"
    /// baseline).
    #[arg(long)]
    pub prompt_only: bool,
    /// A text embedding for the text token (see `train --text-embedding`).
    #[arg(long)]
    pub text_embedding: Option<PathBuf>,
    /// No task encoder and no prompt: the frozen BFM on its own (every optional token masked).
    /// "ended early %" is then the share of episodes in which the character did not stay up.
    #[arg(long)]
    pub empty_prompt: bool,
    /// With `--encoder`: also feed the task's joint-conditioning prompt to the BFM (for encoders
    /// trained with `train --prompt`).
    #[arg(long)]
    pub prompt: bool,
    /// A from-scratch MLP policy restored from this training checkpoint.
    #[arg(long)]
    pub mlp_checkpoint: Option<PathBuf>,
    /// Episodes per setting.
    #[arg(long, default_value_t = 64)]
    pub episodes: usize,
    /// Environments simulated together (episodes run in rounds of this many).
    #[arg(long, default_value_t = 32)]
    pub num_envs: usize,
    /// Steps per episode (TASKS.md: 300 in evaluation).
    #[arg(long, default_value_t = 300)]
    pub episode_steps: usize,
    /// Seed of the episodes (round `r` seeds its environments with `seed + r`).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Ground-friction scales to sweep (comma separated), gravity unchanged.
    #[arg(long, value_delimiter = ',')]
    pub friction_scale: Vec<f32>,
    /// Gravity scales to sweep (comma separated), friction unchanged.
    #[arg(long, value_delimiter = ',')]
    pub gravity_scale: Vec<f32>,
    /// Also write every result as JSON to this file.
    #[arg(long)]
    pub json: Option<PathBuf>,
}

/// What an evaluation measured.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct EvalResult {
    /// Episodes run.
    pub episodes: usize,
    /// Fraction of episodes the task judged successful.
    pub success_rate: f64,
    /// Mean undiscounted return.
    pub mean_return: f64,
    /// Mean length in control steps.
    pub mean_length: f64,
    /// Fraction of episodes that ended early (fall or task termination).
    pub terminated_rate: f64,
}

/// One row of a sweep.
#[derive(Clone, Debug, Serialize)]
pub struct SweepRow {
    /// `friction` or `gravity`.
    pub parameter: String,
    /// Scale of the default value.
    pub scale: f32,
    /// The result at that scale.
    pub result: EvalResult,
}

/// Settings of [`evaluate`].
#[derive(Clone, Debug)]
pub struct EvalOptions {
    /// The task.
    pub task: TaskKind,
    /// Episodes to run.
    pub episodes: usize,
    /// Environments per round.
    pub num_envs: usize,
    /// Steps per episode.
    pub episode_steps: usize,
    /// Seed.
    pub seed: u64,
    /// Simulation settings (friction, gravity).
    pub sim: SimConfig,
    /// Observe the task's joint-conditioning prompt (`target_pose` fields).
    pub prompt: bool,
    /// A text embedding for the text token (see `train --text-embedding`).
    pub text: Option<Vec<f32>>,
}

fn env_config(o: &EvalOptions, n: usize, round: u64) -> VecEnvConfig {
    VecEnvConfig {
        num_envs: n,
        task: o.task,
        seed: o.seed.wrapping_add(round),
        max_episode_steps: o.episode_steps,
        sim: o.sim.clone(),
    }
}

/// The observation layout the simulator gives `config`'s model on `task` (with the prompt fields
/// when `prompt`).
pub fn obs_spec(
    task: TaskKind,
    config: &BfmConfig,
    prompt: bool,
    text: Option<Vec<f32>>,
) -> Result<(ObsSpec, usize)> {
    let env = SimTaskEnv::new(
        VecEnvConfig {
            num_envs: 1,
            task,
            ..VecEnvConfig::default()
        },
        config,
    )?
    .with_prompt(prompt)?
    .with_text(text)?;
    Ok((env.obs_spec(), env.action_size()))
}

/// Runs `o.episodes` episodes of `policy` with deterministic actions; each environment's first
/// episode counts (the paper's "1024 envs x 1 episode").
pub fn evaluate(policy: &dyn Policy, config: &BfmConfig, o: &EvalOptions) -> Result<EvalResult> {
    if o.episodes == 0 || o.num_envs == 0 {
        bail!("--episodes and --num-envs must be positive");
    }
    let (mut succ, mut ret, mut len, mut term, mut count) = (0usize, 0f64, 0f64, 0usize, 0usize);
    let mut round = 0u64;
    while count < o.episodes {
        let n = o.num_envs.min(o.episodes - count);
        let mut env = SimTaskEnv::new(env_config(o, n, round), config)?
            .with_prompt(o.prompt)?
            .with_text(o.text.clone())?;
        let spec = env.obs_spec();
        let mut recorded = vec![false; n];
        let mut left = n;
        while left > 0 {
            let obs = env.observe()?;
            let fields = spec.tensors(&obs)?;
            let mu: Vec<f32> = policy.mean(&fields)?.flatten_all()?.to_vec1()?;
            env.step(&mu)?;
            for (i, end) in env.sim().episode_ends().iter().enumerate() {
                if let (Some(e), false) = (end, recorded[i]) {
                    recorded[i] = true;
                    left -= 1;
                    succ += e.success as usize;
                    term += e.terminated as usize;
                    ret += e.episode_return as f64;
                    len += e.length as f64;
                }
            }
        }
        count += n;
        round += 1;
    }
    let c = count as f64;
    Ok(EvalResult {
        episodes: count,
        success_rate: succ as f64 / c,
        mean_return: ret / c,
        mean_length: len / c,
        terminated_rate: term as f64 / c,
    })
}

fn print_table(parameter: &str, rows: &[SweepRow]) {
    println!();
    println!(
        "| {parameter} scale | episodes | success % | mean return | mean length | ended early % |"
    );
    println!("|---|---|---|---|---|---|");
    for r in rows {
        println!(
            "| {:.2} | {} | {:.1} | {:.2} | {:.1} | {:.1} |",
            r.scale,
            r.result.episodes,
            100.0 * r.result.success_rate,
            r.result.mean_return,
            r.result.mean_length,
            100.0 * r.result.terminated_rate
        );
    }
}

/// Runs `tasktokens eval`.
pub fn run(args: EvalArgs) -> Result<()> {
    let Some(task) = TaskKind::parse(&args.task) else {
        bail!(
            "unknown task `{}` (direction, steering, reach, strike, long_jump, or goals for pretraining)",
            args.task
        )
    };
    let chosen = args.encoder.is_some() as u8
        + args.prompt_only as u8
        + args.empty_prompt as u8
        + args.mlp_checkpoint.is_some() as u8;
    if chosen != 1 {
        bail!(
            "give exactly one of --encoder PATH, --prompt-only, --empty-prompt or --mlp-checkpoint PATH"
        );
    }
    if args.finetune_checkpoint.is_some() && args.encoder.is_none() {
        bail!("--finetune-checkpoint needs the run's --encoder too");
    }
    let bfm = match (&args.bfm, args.random_bfm) {
        (Some(p), false) => BfmFile::load(p)?,
        (None, true) => BfmFile::random(BfmConfig::compact_smpl(), args.bfm_seed)?,
        (Some(_), true) => bail!("give either --bfm or --random-bfm, not both"),
        // `train --from-scratch` without a BFM uses this configuration for the observations.
        (None, false) if args.mlp_checkpoint.is_some() => {
            BfmFile::random(BfmConfig::compact_smpl(), 0)?
        }
        (None, false) => bail!("--bfm PATH is required (or --random-bfm for a pipeline check)"),
    };
    if args.prompt && args.encoder.is_none() {
        bail!("--prompt goes with --encoder (--prompt-only always feeds the prompt)");
    }
    let prompt = args.prompt || args.prompt_only;
    let text = args
        .text_embedding
        .as_deref()
        .map(crate::sim_env::read_text_embedding)
        .transpose()?;
    let (spec, action_size) = obs_spec(task, &bfm.config, prompt, text.clone())?;
    let policy: Box<dyn Policy> = if let Some(p) = &args.encoder {
        let enc = TaskEncoderFile::load(p)
            .with_context(|| format!("loading the task encoder {}", p.display()))?;
        if let Some(trained) = enc
            .config
            .provenance
            .get("prompt")
            .and_then(|v| v.as_bool())
        {
            if trained != args.prompt {
                println!(
                    "note: {} was trained {} the prompt but is evaluated {} it",
                    p.display(),
                    if trained { "with" } else { "without" },
                    if args.prompt { "with" } else { "without" }
                );
            }
        }
        if TaskKind::parse(&enc.config.task) != Some(task) {
            bail!(
                "{} is an encoder for task `{}`, not `{}`",
                p.display(),
                enc.config.task,
                args.task
            );
        }
        let finetune = args.finetune_checkpoint.is_some();
        let policy = TaskTokensPolicy::new(&bfm, &enc, &spec, finetune)?;
        if let Some(c) = &args.finetune_checkpoint {
            let meta = checkpoint::load_actor(&policy.trainable(), c)?;
            if meta.extra["mode"] != "fine-tune" || meta.extra["bfm_hash"] != bfm.content_hash() {
                bail!(
                    "{} is not a fine-tune checkpoint of this BFM ({})",
                    c.display(),
                    meta.extra
                );
            }
            println!(
                "fine-tuned BFM from {} (update {})",
                c.display(),
                meta.updates
            );
        }
        Box::new(policy)
    } else if let Some(p) = &args.mlp_checkpoint {
        let widths = crate::train::mlp_widths_of(&checkpoint::read_meta(p)?)?;
        let policy =
            crate::train::mlp_policy(&spec, &widths, action_size, bfm.config.action_log_sigma, 0)?;
        let meta = checkpoint::load_actor(&policy.trainable(), p)?;
        println!("MLP policy from {} (update {})", p.display(), meta.updates);
        Box::new(policy)
    } else {
        Box::new(FrozenBfmPolicy::new(&bfm, &spec)?)
    };
    let base = SimConfig::default();
    let opts = |sim: SimConfig| EvalOptions {
        task,
        episodes: args.episodes,
        num_envs: args.num_envs,
        episode_steps: args.episode_steps,
        seed: args.seed,
        sim,
        prompt,
        text: text.clone(),
    };
    println!(
        "task {} ({} episodes of {} steps, seed {}, deterministic actions{})",
        args.task,
        args.episodes,
        args.episode_steps,
        args.seed,
        if prompt { ", with the prompt" } else { "" }
    );
    let mut rows = Vec::new();
    if args.friction_scale.is_empty() && args.gravity_scale.is_empty() {
        let r = evaluate(policy.as_ref(), &bfm.config, &opts(base.clone()))?;
        println!(
            "success {:.1}%  mean return {:.3}  mean length {:.1}  ended early {:.1}%",
            100.0 * r.success_rate,
            r.mean_return,
            r.mean_length,
            100.0 * r.terminated_rate
        );
        rows.push(SweepRow {
            parameter: "none".into(),
            scale: 1.0,
            result: r,
        });
    }
    for (parameter, scales) in [
        ("friction", &args.friction_scale),
        ("gravity", &args.gravity_scale),
    ] {
        if scales.is_empty() {
            continue;
        }
        let mut table = Vec::new();
        for &s in scales {
            let mut sim = base.clone();
            if parameter == "friction" {
                sim.ground_friction = base.ground_friction * s;
            } else {
                sim.gravity = base.gravity.map(|g| g * s);
            }
            let result = evaluate(policy.as_ref(), &bfm.config, &opts(sim))?;
            println!(
                "{parameter} x{s:.2}: success {:.1}%",
                100.0 * result.success_rate
            );
            table.push(SweepRow {
                parameter: parameter.into(),
                scale: s,
                result,
            });
        }
        print_table(parameter, &table);
        rows.extend(table);
    }
    if let Some(p) = &args.json {
        tasktokens_runtime::format::write_atomically(p, &serde_json::to_vec_pretty(&rows)?)?;
        println!("wrote {}", p.display());
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::train::{checkpoint_path, TrainArgs};
    use clap::Parser;

    #[derive(Parser)]
    struct Cli<T: clap::Args> {
        #[command(flatten)]
        args: T,
    }

    fn parse<T: clap::Args>(args: &[&str]) -> T {
        Cli::<T>::parse_from(std::iter::once("t").chain(args.iter().copied())).args
    }

    /// `train` of a toy Task Tokens encoder through a random BFM on `task` into `out` for
    /// `updates` updates, plus `extra` flags.
    fn toy_train(task: &str, out: &std::path::Path, updates: &str, extra: &[&str]) -> Result<()> {
        let o = out.to_str().unwrap();
        let mut a = vec![
            "--random-bfm",
            "--task",
            task,
            "--num-envs",
            "2",
            "--horizon",
            "2",
            "--minibatch",
            "4",
            "--epochs",
            "1",
            "--encoder-widths",
            "8",
            "--critic-widths",
            "8",
            "--updates",
            updates,
            "--out",
            o,
        ];
        a.extend_from_slice(extra);
        crate::train::run(parse::<TrainArgs>(&a))
    }

    #[test]
    fn train_resume_then_evaluate_the_encoder() {
        let dir = std::env::temp_dir().join(format!("tt-train-eval-{}", std::process::id()));
        let out = dir.to_str().unwrap();
        let train = |updates: &str, resume: bool| {
            let mut a = vec![
                "--random-bfm",
                "--task",
                "steering",
                "--num-envs",
                "2",
                "--horizon",
                "3",
                "--minibatch",
                "6",
                "--epochs",
                "1",
                "--encoder-widths",
                "16",
                "--critic-widths",
                "16",
                "--updates",
                updates,
                "--out",
                out,
            ];
            if resume {
                a.push("--resume");
            }
            crate::train::run(parse::<TrainArgs>(&a)).unwrap();
        };
        train("1", false);
        // A log line of an update that was never checkpointed (killed in between) is dropped.
        let log = dir.join("log.jsonl");
        let mut text = std::fs::read_to_string(&log).unwrap();
        text.push_str(&text.replace("\"update\":1", "\"update\":2"));
        std::fs::write(&log, text).unwrap();
        train("3", true);
        let meta = checkpoint::read_meta(&checkpoint_path(&dir)).unwrap();
        assert_eq!((meta.updates, meta.env_steps), (3, 3 * 3 * 2));
        let updates: Vec<u64> = std::fs::read_to_string(&log)
            .unwrap()
            .lines()
            .map(|l| {
                serde_json::from_str::<crate::ppo::UpdateStats>(l)
                    .unwrap()
                    .update
            })
            .collect();
        assert_eq!(updates, [1, 2, 3]);
        // Resuming a finished run does nothing.
        train("3", true);

        let enc = dir.join("encoder.safetensors");
        let json = dir.join("eval.json");
        run(parse::<EvalArgs>(&[
            "--random-bfm",
            "--task",
            "steering",
            "--encoder",
            enc.to_str().unwrap(),
            "--episodes",
            "3",
            "--num-envs",
            "2",
            "--episode-steps",
            "8",
            "--friction-scale",
            "0.4,1",
            "--json",
            json.to_str().unwrap(),
        ]))
        .unwrap();
        let rows: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
        assert_eq!(rows.as_array().unwrap().len(), 2);
        assert_eq!(rows[0]["result"]["episodes"], 3);
        assert_eq!(rows[0]["result"]["mean_length"], 8.0);
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn a_prompt_start_shifts_only_the_encoders_last_bias() {
        let dir = std::env::temp_dir().join(format!("tt-token-start-{}", std::process::id()));
        let train = |start: &str, out: &std::path::Path, resume: bool| {
            let (updates, flags) = if resume {
                (
                    "2",
                    vec!["--actor-lr", "0", "--token-start", start, "--resume"],
                )
            } else {
                ("1", vec!["--actor-lr", "0", "--token-start", start])
            };
            toy_train("reach", out, updates, &flags)
        };
        let encoder = |start: &str| {
            let out = dir.join(start);
            train(start, &out, false).unwrap();
            TaskEncoderFile::load(out.join("encoder.safetensors")).unwrap()
        };
        let (random, prompt) = (encoder("random"), encoder("prompt"));
        // A run resumes only with the start it was begun with.
        let e = train("random", &dir.join("prompt"), true).unwrap_err();
        assert!(format!("{e:#}").contains("different run"), "{e:#}");
        train("prompt", &dir.join("prompt"), true).unwrap();
        assert_eq!(prompt.config.provenance["token_start"], "prompt");
        let last = format!("mlp.{}.bias", random.config.widths.len() - 1);
        let mut shift = 0f32;
        for (name, w) in random.weights.iter() {
            let Some(a) = w.values() else { continue }; // a count, not a float tensor
            let b = prompt.weights.values(name).unwrap();
            if name == last {
                shift = a
                    .iter()
                    .zip(b)
                    .map(|(x, y)| (x - y) * (x - y))
                    .sum::<f32>()
                    .sqrt();
            } else {
                assert_eq!(a, b, "{name} differs");
            }
        }
        assert!(shift > 0.1, "the last bias moved by {shift}");
        std::fs::remove_dir_all(&dir).ok();
    }

    /// `--token-start imitate` fits the whole encoder towards the prompt's actions (the mean
    /// squared difference falls over the rounds), records what it spent, resumes only as
    /// itself, and refuses the runs where there is no prompt to replace.
    #[test]
    fn an_imitating_start_fits_the_token_to_the_prompt() {
        let dir = std::env::temp_dir().join(format!("tt-imitate-{}", std::process::id()));
        let (imitate, prompt) = (dir.join("imitate"), dir.join("prompt"));
        let flags = [
            "--actor-lr",
            "0",
            "--token-start",
            "imitate",
            "--imitate-rounds",
            "3",
            "--imitate-epochs",
            "8",
            "--imitate-lr",
            "1e-2",
        ];
        toy_train("direction", &imitate, "1", &flags).unwrap();
        toy_train("direction", &prompt, "1", &["--actor-lr", "0"]).unwrap();
        let log = std::fs::read_to_string(imitate.join("imitate.jsonl")).unwrap();
        let rounds: Vec<serde_json::Value> = log
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect();
        assert_eq!(rounds.len(), 3, "{log}");
        assert_eq!(
            (rounds[0]["actor"].as_str(), rounds[1]["actor"].as_str()),
            (Some("prompt"), Some("token"))
        );
        // One minibatch per round here, so a round's first-epoch difference is measured on
        // its fresh states before any step on them: held out.
        let (first, later) = (
            rounds[0]["mse_first"].as_f64().unwrap(),
            rounds[2]["mse_first"].as_f64().unwrap(),
        );
        assert!(
            later < 0.5 * first,
            "mean squared difference on fresh states {first} -> {later}"
        );
        assert_eq!(
            rounds[2]["env_steps"],
            3 * 2 * 2,
            "3 rounds x 2 steps x 2 envs"
        );
        let load =
            |d: &std::path::Path| TaskEncoderFile::load(d.join("encoder.safetensors")).unwrap();
        let (fitted, anchored) = (load(&imitate), load(&prompt));
        let p = &fitted.config.provenance;
        assert_eq!(p["token_start"], "imitate");
        assert_eq!(p["imitate"]["env_steps"], 3 * 2 * 2);
        assert_eq!(p["imitate"]["rounds"], 3);
        // It starts at the prompt start (same seed) and then moves every layer of the MLP.
        for (name, w) in anchored.weights.iter() {
            let (Some(a), true) = (w.values(), name.starts_with("mlp.")) else {
                continue;
            };
            assert_ne!(
                a,
                fitted.weights.values(name).unwrap(),
                "{name} did not move"
            );
        }
        let resumed = |start: &str| {
            toy_train(
                "direction",
                &imitate,
                "2",
                &["--actor-lr", "0", "--token-start", start, "--resume"],
            )
        };
        let e = resumed("prompt").unwrap_err();
        assert!(
            format!("{e:#}").contains("differ: imitate, token_start"),
            "{e:#}"
        );
        // A resume continues from the checkpoint (no second imitation) and keeps the record.
        toy_train(
            "direction",
            &imitate,
            "2",
            &[&flags[..], &["--resume"]].concat(),
        )
        .unwrap();
        assert_eq!(
            std::fs::read_to_string(imitate.join("imitate.jsonl")).unwrap(),
            log
        );
        assert_eq!(
            load(&imitate).config.provenance["imitate"]["env_steps"],
            3 * 2 * 2
        );
        let e =
            toy_train("direction", &dir.join("z"), "1", &["--imitate-rounds", "3"]).unwrap_err();
        assert!(
            format!("{e:#}").contains("give --token-start imitate"),
            "{e:#}"
        );
        let e = toy_train(
            "direction",
            &dir.join("x"),
            "1",
            &[&flags[..], &["--prompt"]].concat(),
        )
        .unwrap_err();
        assert!(
            format!("{e:#}").contains("not with --from-scratch, --prompt"),
            "{e:#}"
        );
        let e = toy_train("long_jump", &dir.join("y"), "1", &flags).unwrap_err();
        assert!(
            format!("{e:#}").contains("no joint-conditioning prompt to imitate"),
            "{e:#}"
        );
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn train_and_evaluate_with_the_prompt() {
        let dir = std::env::temp_dir().join(format!("tt-train-prompt-{}", std::process::id()));
        toy_train("direction", &dir, "1", &["--prompt"]).unwrap();
        let meta = checkpoint::read_meta(&checkpoint_path(&dir)).unwrap();
        assert_eq!(meta.extra["prompt"], true);
        let enc = dir.join("encoder.safetensors");
        let eval = |extra: &[&str]| {
            let mut a = vec![
                "--random-bfm",
                "--task",
                "direction",
                "--episodes",
                "2",
                "--num-envs",
                "2",
                "--episode-steps",
                "3",
            ];
            a.extend_from_slice(extra);
            run(parse::<EvalArgs>(&a))
        };
        eval(&["--encoder", enc.to_str().unwrap(), "--prompt"]).unwrap();
        eval(&["--prompt-only"]).unwrap();
        assert!(eval(&["--prompt-only", "--prompt"]).is_err());
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn evaluation_is_seeded() {
        let bfm = BfmFile::random(BfmConfig::compact_smpl(), 1).unwrap();
        let (spec, _) = obs_spec(TaskKind::Direction, &bfm.config, true, None).unwrap();
        let policy = FrozenBfmPolicy::new(&bfm, &spec).unwrap();
        let o = EvalOptions {
            task: TaskKind::Direction,
            episodes: 2,
            num_envs: 2,
            episode_steps: 6,
            seed: 4,
            sim: SimConfig::default(),
            prompt: true,
            text: None,
        };
        let a = evaluate(&policy, &bfm.config, &o).unwrap();
        let b = evaluate(&policy, &bfm.config, &o).unwrap();
        assert_eq!(a, b);
        assert_eq!(a.episodes, 2);
    }
}
