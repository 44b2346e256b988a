//! Does a frozen BFM listen to a task token? Drives 32 Direction environments for 60 steps with
//! the BFM and Direction's joint-conditioning prompt, then, on the states reached, compares the
//! BFM's action means under several inputs with its means under an empty prompt: the prompt
//! itself; the mean of its visible embedded tokens given as the task token; task tokens from
//! freshly initialised encoders (the paper's start of a Task Tokens run, `train --token-start
//! random`) at 1x, 3x and 10x their natural size; and the same plus that mean (`--token-start
//! prompt`). Each line prints the root-mean-square change of the action means in units of the
//! policy's action sigma. A BFM whose actions move far less under a task token than under a
//! prompt gives a Task Tokens encoder little to push on at the start.
//!
//! ```sh
//! cargo run --release -p tasktokens-trainer --example token_response -- models/bfm.safetensors
//! ```

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use candle_core::{Device, Tensor};
use tasktokens_model::{Bfm, BfmInputs, TaskEncoder};
use tasktokens_runtime::config::TokenKind;
use tasktokens_runtime::format::{BfmFile, TaskEncoderFile};
use tasktokens_trainer::ppo::policy::{mean_prompt_token, BfmFields};
use tasktokens_trainer::ppo::VecEnv as _;
use tasktokens_trainer::sim::tasks::TaskKind;
use tasktokens_trainer::sim::vec_env::VecEnvConfig;
use tasktokens_trainer::sim_env::SimTaskEnv;

fn main() -> Result<()> {
    let Some(path) = std::env::args().nth(1).map(PathBuf::from) else {
        bail!("usage: token_response BFM (a bfm.safetensors)");
    };
    let file = BfmFile::load(&path)?;
    let config = file.config.clone();
    let n = 32;
    let cfg = VecEnvConfig {
        num_envs: n,
        task: TaskKind::Direction,
        seed: 3,
        max_episode_steps: 300,
        ..Default::default()
    };
    let mut env = SimTaskEnv::new(cfg, &config)?.with_prompt(true)?;
    let spec = env.obs_spec();
    let bfm = Bfm::new(&file, &Device::Cpu, false)?;
    // Every token group the environment observes, with the prompt or without it (fully masked).
    let prompted = BfmFields::new(&spec, &file)?;
    let plain = prompted.without(TokenKind::TargetPose);
    let inputs = |obs: &[Vec<f32>], prompt: bool, token: Option<Tensor>| -> Result<BfmInputs> {
        let fields = if prompt { &prompted } else { &plain };
        fields.inputs(&config, &spec.tensors(obs)?, token)
    };
    for _ in 0..60 {
        let obs = env.observe()?;
        let mu: Vec<f32> = bfm
            .forward(&inputs(&obs, true, None)?)?
            .mu
            .flatten_all()?
            .to_vec1()?;
        env.step(&mu)?;
    }
    let obs = env.observe()?;
    let empty = bfm.forward(&inputs(&obs, false, None)?)?.mu;
    let sigma = (config.action_log_sigma as f64).exp();
    let rms = |mu: &Tensor| -> Result<f64> {
        let d = (mu - &empty)?.sqr()?.mean_all()?.to_scalar::<f32>()? as f64;
        Ok(d.sqrt() / sigma)
    };
    let with_prompt = bfm.forward(&inputs(&obs, true, None)?)?.mu;
    println!(
        "{}: RMS change of the action means against an empty prompt, in action sigmas ({sigma:.3})",
        path.display()
    );
    println!("  Direction prompt: {:.3}", rms(&with_prompt)?);
    let norm = |t: &Tensor| -> Result<f64> {
        Ok(t.sqr()?
            .sum_keepdim(2)?
            .sqrt()?
            .mean_all()?
            .to_scalar::<f32>()? as f64)
    };
    // Where `train --token-start prompt` starts a task token.
    let d = config.transformer.d_model;
    let anchor = mean_prompt_token(&file, &spec, &obs)?.context("no visible prompt token")?;
    let anchor = Tensor::from_vec(anchor, (1, 1, d), &Device::Cpu)?.repeat((n, 1, 1))?;
    println!(
        "  the mean visible prompt token as the task token (norm {:.2}): {:.3}",
        norm(&anchor)?,
        rms(&bfm.forward(&inputs(&obs, false, Some(anchor.clone()))?)?.mu)?
    );
    let task_input = &spec.tensors(&obs)?[spec.index("task_input").context("no task input")?];
    for scale in [1.0, 3.0, 10.0] {
        let (mut norms, mut alone, mut anchored) = (0.0, Vec::new(), Vec::new());
        for seed in 0..4 {
            let enc = TaskEncoderFile::random(&file, "direction", 9, &[256, 256], seed)?;
            let encoder = TaskEncoder::new(&enc, &Device::Cpu, false)?;
            let token = (encoder.forward(task_input)? * scale)?;
            norms += norm(&token)? / 4.0;
            let with = |t: Tensor| -> Result<f64> {
                rms(&bfm.forward(&inputs(&obs, false, Some(t))?)?.mu)
            };
            alone.push(with(token.clone())?);
            anchored.push(with((token + &anchor)?)?);
        }
        let show = |v: &[f64]| {
            let list: Vec<String> = v.iter().map(|c| format!("{c:.3}")).collect();
            format!(
                "{:.3} (4 encoders: {})",
                v.iter().sum::<f64>() / 4.0,
                list.join(", ")
            )
        };
        println!(
            "  fresh encoder's token x{scale} (norm {norms:.2}): {}; plus the mean prompt token: {}",
            show(&alone),
            show(&anchored)
        );
    }
    Ok(())
}
