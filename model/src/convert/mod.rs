//! Conversion of a ProtoMotions MaskedMimic v1 actor state dict (from a PyTorch checkpoint or a
//! safetensors dump) into this project's BFM file, and of a Task Tokens actor's `inversion_obs`
//! encoder into a task-encoder file.
//!
//! The model's sizes are read off the tensor shapes ([`infer_config`]); what shapes cannot tell
//! (the attention heads) comes from the run's ProtoMotions `config.yaml`
//! ([`ProtoMotionsConfig`]) or the command line ([`Hints`]).

mod infer;
mod names;
mod protomotions_config;

pub use infer::{infer_config, Hints};
pub use names::{v1_input_name, v1_prefix};
pub use protomotions_config::{ProtoMotionsConfig, TransformerSettings};

use std::path::Path;

use candle_core::{DType, Tensor};

use crate::error::{Error, Result};
use tasktokens_runtime::config::{BfmConfig, TaskEncoderConfig, TokenKind};
use tasktokens_runtime::format::schema::{self, Module};
use tasktokens_runtime::format::{read_safetensors, BfmFile, TaskEncoderFile, Weight, Weights};

/// The result of a conversion.
#[derive(Debug)]
pub struct Converted {
    /// The frozen BFM.
    pub bfm: BfmFile,
    /// The Task Tokens encoder, when the checkpoint holds an `inversion_obs` model.
    pub task_encoder: Option<TaskEncoderFile>,
    /// Checkpoint tensors that were not used (e.g. the posterior, the critic, a positional table).
    pub unused: Vec<String>,
}

/// Reads a checkpoint's actor state dict: a PyTorch pickle (`.pt`/`.pth`, the actor under
/// `state_dict["actor"]`, `["actor"]` or at the top level) or a safetensors dump.
pub fn read_state_dict(path: &Path) -> Result<Weights> {
    let io_path = path.display().to_string();
    let bytes = std::fs::read(path).map_err(|source| tasktokens_runtime::Error::Io {
        path: io_path.clone(),
        source,
    })?;
    if bytes.starts_with(b"PK") {
        let mut last_err = None;
        for key in [Some("actor"), Some("state_dict.actor"), None] {
            match candle_core::pickle::read_all_with_key(path, key) {
                Ok(list) if !list.is_empty() => return weights_from_candle(list),
                Ok(_) => {}
                Err(e) => last_err = Some(e),
            }
        }
        return Err(Error::metadata(format!(
            "{io_path}: no actor state dict found in the PyTorch checkpoint{}",
            last_err.map(|e| format!(" ({e})")).unwrap_or_default()
        )));
    }
    Ok(read_safetensors(&bytes)?.1)
}

fn weights_from_candle(list: Vec<(String, Tensor)>) -> Result<Weights> {
    let mut w = Weights::new();
    for (name, t) in list {
        let shape = t.dims().to_vec();
        let weight = match t.dtype() {
            DType::I64 | DType::U32 | DType::U8 => Weight {
                shape,
                data: tasktokens_runtime::format::WeightData::I64(
                    t.to_dtype(DType::I64)?.flatten_all()?.to_vec1()?,
                ),
            },
            _ => Weight::f32(shape, t.to_dtype(DType::F32)?.flatten_all()?.to_vec1()?),
        };
        w.insert(name, weight);
    }
    Ok(w)
}

struct Mapper<'a> {
    src: &'a Weights,
    used: std::collections::BTreeSet<String>,
}

impl Mapper<'_> {
    fn take(&mut self, name: &str) -> Result<Weight> {
        let w = self
            .src
            .get(name)
            .ok_or_else(|| names::missing(name, self.src))?;
        self.used.insert(name.to_string());
        Ok(w.clone())
    }

    fn take_count(&mut self, name: &str) -> Result<Weight> {
        let w = self.take(name)?;
        let n = match &w.data {
            tasktokens_runtime::format::WeightData::I64(v) => v.first().copied(),
            tasktokens_runtime::format::WeightData::Float { values, .. } => {
                values.first().map(|v| v.round() as i64)
            }
        };
        Ok(Weight::count(
            n.ok_or_else(|| Error::tensor(name, "is empty"))?,
        ))
    }

    /// Copies `src.running_obs_norm.*` to `dst`'s running statistics.
    fn norm(&mut self, out: &mut Weights, src: &str, dst: Module) -> Result<()> {
        let stats = dst.stats();
        for (s, name) in [("mean", stats.mean), ("var", stats.var)] {
            out.insert(name, self.take(&format!("{src}.running_obs_norm.{s}"))?);
        }
        out.insert(
            stats.count,
            self.take_count(&format!("{src}.running_obs_norm.count"))?,
        );
        Ok(())
    }

    /// Copies `layers` Linear layers `src.{2 i}` (PyTorch Sequential with activations between) to
    /// layer `i` of `dst`'s MLP.
    fn mlp(&mut self, out: &mut Weights, src: &str, dst: Module, layers: usize) -> Result<()> {
        for i in 0..layers {
            let names = dst.mlp_layer(i);
            out.insert(
                names.weight(),
                self.take(&format!("{src}.{}.weight", 2 * i))?,
            );
            out.insert(names.bias(), self.take(&format!("{src}.{}.bias", 2 * i))?);
        }
        Ok(())
    }

    /// Number of Linear layers at `src.{0, 2, 4, ...}`.
    fn count_layers(&self, src: &str) -> usize {
        (0..)
            .take_while(|i| self.src.get(&format!("{src}.{}.weight", 2 * i)).is_some())
            .count()
    }
}

/// Converts a v1 actor state dict with the configuration `config` when given (checked against
/// the heads in `hints`), else with the one [`infer_config`] reads off the tensors.
pub fn convert_checkpoint(
    state: &Weights,
    config: Option<BfmConfig>,
    hints: &Hints,
    task_name: &str,
) -> Result<Converted> {
    let config = match config {
        Some(c) => {
            hints.check_heads(c.transformer.heads)?;
            c
        }
        None => infer_config(state, hints)?,
    };
    convert_masked_mimic_v1(state, config, task_name)
}

/// Converts a v1 actor state dict. `config` describes the model (e.g.
/// [`BfmConfig::masked_mimic_v1`]); every tensor is checked against it, and the action log-sigma is
/// taken from the checkpoint's `logstd`. `task_name` names the task encoder, if there is one.
pub fn convert_masked_mimic_v1(
    state: &Weights,
    mut config: BfmConfig,
    task_name: &str,
) -> Result<Converted> {
    let mut m = Mapper {
        src: state,
        used: Default::default(),
    };
    let mut out = Weights::new();
    for spec in config.tokens.clone() {
        if spec.kind == TokenKind::Task {
            continue;
        }
        let (src, dst) = (v1_prefix(spec.kind), Module::Token(spec.kind));
        if spec.normalized {
            m.norm(&mut out, &src, dst)?;
        }
        m.mlp(&mut out, &format!("{src}.trunk"), dst, spec.widths.len())?;
    }
    for l in 0..config.transformer.layers {
        let src = format!("vae_prior.trunk.seqTransEncoder.layers.{l}");
        let dst = schema::trunk_layer(l);
        let pairs = [
            ("self_attn.in_proj_weight", dst.in_proj.weight()),
            ("self_attn.in_proj_bias", dst.in_proj.bias()),
            ("self_attn.out_proj.weight", dst.out_proj.weight()),
            ("self_attn.out_proj.bias", dst.out_proj.bias()),
            ("linear1.weight", dst.ff0.weight()),
            ("linear1.bias", dst.ff0.bias()),
            ("linear2.weight", dst.ff1.weight()),
            ("linear2.bias", dst.ff1.bias()),
            ("norm1.weight", dst.norm1.weight()),
            ("norm1.bias", dst.norm1.bias()),
            ("norm2.weight", dst.norm2.weight()),
            ("norm2.bias", dst.norm2.bias()),
        ];
        for (s, d) in pairs {
            out.insert(d, m.take(&format!("{src}.{s}"))?);
        }
    }
    m.mlp(
        &mut out,
        "vae_prior.output_models.mu.trunk",
        Module::Prior,
        config.prior_widths.len(),
    )?;
    m.mlp(
        &mut out,
        "mu_model.extra_input_models.vae_latent.trunk",
        Module::LatentEmbed,
        config.latent_embed_widths.len(),
    )?;
    m.norm(&mut out, "mu_model", Module::Decoder)?;
    m.mlp(
        &mut out,
        "mu_model.trunk",
        Module::Decoder,
        config.decoder_widths.len() + 1,
    )?;
    if let Ok(logstd) = m.take("logstd") {
        let v = logstd
            .values()
            .ok_or_else(|| Error::tensor("logstd", "is not a float tensor"))?;
        let first = *v
            .first()
            .ok_or_else(|| Error::tensor("logstd", "is empty"))?;
        if v.iter().any(|x| (x - first).abs() > 1e-6) {
            return Err(Error::tensor(
                "logstd",
                "differs between action dimensions; only one fixed sigma is supported",
            ));
        }
        config.action_log_sigma = first;
    }
    let bfm = BfmFile::new(config, out)?;

    let task_src = v1_prefix(TokenKind::Task);
    let layers = m.count_layers(&format!("{task_src}.trunk"));
    let task_encoder = if layers > 0 && bfm.config.token(TokenKind::Task).is_some() {
        let mut w = Weights::new();
        let enc = Module::TaskEncoder;
        m.norm(&mut w, &task_src, enc)?;
        m.mlp(&mut w, &format!("{task_src}.trunk"), enc, layers)?;
        let widths = (0..layers)
            .map(|i| {
                w.get(&enc.mlp_layer(i).bias())
                    .map(|b| b.shape[0])
                    .unwrap_or(0)
            })
            .collect();
        let input_size = w
            .get(&enc.stats().mean)
            .map(|t| t.shape.first().copied().unwrap_or(0))
            .unwrap_or(0);
        let cfg = TaskEncoderConfig {
            task: task_name.to_string(),
            input_size,
            pose_input: Default::default(),
            widths,
            obs_clamp: bfm.config.obs_clamp,
            norm_eps: bfm.config.norm_eps,
            bfm_hash: bfm.content_hash().to_string(),
            provenance: [(
                "converted_from".to_string(),
                "masked_mimic_v1 inversion_obs".into(),
            )]
            .into_iter()
            .collect(),
        };
        let enc = TaskEncoderFile::new(cfg, w)?;
        enc.check_compatible(&bfm)?;
        Some(enc)
    } else {
        None
    };
    let unused = state
        .iter()
        .map(|(n, _)| n)
        .filter(|n| !m.used.contains(*n))
        .map(String::from)
        .collect();
    Ok(Converted {
        bfm,
        task_encoder,
        unused,
    })
}
