//! The `convert` command: a ProtoMotions MaskedMimic v1 actor into this project's files.

use std::path::PathBuf;

use anyhow::{Context, Result};
use tasktokens_model::convert::{convert_checkpoint, read_state_dict, Hints, ProtoMotionsConfig};

/// Arguments of `tasktokens convert`.
#[derive(clap::Args, Clone, Debug)]
pub struct ConvertArgs {
    /// The checkpoint: a PyTorch pickle (actor under `actor`) or a safetensors dump of the state dict.
    pub checkpoint: PathBuf,
    /// The model's configuration as JSON (`docs/FORMAT.md`); default: read off the tensor shapes
    /// (SMPL skeleton, MaskedMimic v1 token counts), with the heads from `--heads` or the run's
    /// ProtoMotions `config.yaml`.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// The run's ProtoMotions configuration (Hydra's `config.yaml`); default: `config.yaml`
    /// beside the checkpoint, or in the folder above, when there is one.
    #[arg(long)]
    pub protomotions_config: Option<PathBuf>,
    /// Attention heads of the transformer, where no ProtoMotions configuration says it (one that
    /// does must agree).
    #[arg(long)]
    pub heads: Option<usize>,
    /// Where to write the BFM file.
    #[arg(long, default_value = "bfm.safetensors")]
    pub out: PathBuf,
    /// Where to write the task encoder, if the checkpoint holds one (`inversion_obs`).
    #[arg(long, default_value = "task_encoder.safetensors")]
    pub encoder_out: PathBuf,
    /// Task name recorded in the task encoder.
    #[arg(long, default_value = "task")]
    pub task: String,
}

/// Runs `tasktokens convert`.
pub fn run(args: ConvertArgs) -> Result<()> {
    let config = match &args.config {
        Some(p) => Some(
            serde_json::from_str(
                &std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?,
            )
            .with_context(|| format!("{} is not a BFM configuration", p.display()))?,
        ),
        None => None,
    };
    let yaml = args
        .protomotions_config
        .clone()
        .or_else(|| ProtoMotionsConfig::find_beside(&args.checkpoint));
    let protomotions = match &yaml {
        Some(p) => {
            println!("reading the ProtoMotions configuration {}", p.display());
            Some(ProtoMotionsConfig::read(p)?)
        }
        None => None,
    };
    let hints = Hints {
        heads: args.heads,
        protomotions,
    };
    let state = read_state_dict(&args.checkpoint)?;
    let conv = convert_checkpoint(&state, config, &hints, &args.task)?;
    let c = &conv.bfm.config;
    let tokens: Vec<String> = c
        .tokens
        .iter()
        .filter(|t| t.kind != tasktokens_runtime::config::TokenKind::Task)
        .map(|t| format!("{} x{} ({} inputs)", t.kind.as_str(), t.count, t.input_size))
        .collect();
    println!(
        "model: {} bodies, d_model {}, {} heads, {} layers, feed-forward {}, latent {}, \
         {} actions; tokens: {}",
        c.skeleton.num_bodies(),
        c.transformer.d_model,
        c.transformer.heads,
        c.transformer.layers,
        c.transformer.feed_forward,
        c.latent_size(),
        c.action_size,
        tokens.join(", ")
    );
    conv.bfm.save(&args.out)?;
    println!(
        "wrote {} (hash {})",
        args.out.display(),
        conv.bfm.content_hash()
    );
    if let Some(enc) = &conv.task_encoder {
        enc.save(&args.encoder_out)?;
        println!(
            "wrote {} (task `{}`, input {})",
            args.encoder_out.display(),
            enc.config.task,
            enc.config.input_size
        );
    }
    if !conv.unused.is_empty() {
        println!(
            "{} checkpoint tensors were not needed, e.g. {}",
            conv.unused.len(),
            conv.unused[0]
        );
    }
    Ok(())
}
