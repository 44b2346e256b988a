//! The training checkpoint that lets `train --resume` continue a killed run with no lost update.
//!
//! One safetensors file (written atomically: temporary file + rename) holding, bit for bit:
//!
//! - `actor.{i}`: the actor's trainable variables in optimiser order (the task encoder; every BFM
//!   weight too with `--method fine-tune`; the MLP with `--method from-scratch`), and `actor.m.{i}`, `actor.v.{i}`
//!   their Adam moments;
//! - `critic.{i}`, `critic.m.{i}`, `critic.v.{i}`: the critic and its Adam moments;
//! - `critic_norm.{mean,var,count}` and `value_norm.{mean,var,count}`: the running statistics,
//!   stored as f64 exactly as they are kept, and `encoder_norm.{mean,var,count}`, the task
//!   encoder input's, where the policy keeps them (`train --encoder-norm running`);
//!
//! and in the metadata key `tasktokens.train_checkpoint` a JSON object with the update and step
//! counts, both Adam step counts, the PPO generator state, the PPO settings, the actor's
//! scheduled learning rate and whatever the caller adds (`extra`: `train` writes its
//! [`crate::run_record::RunRecord`]: method, task, BFM hash, ...).
//!
//! The simulator's state is not checkpointed: on resume the environments start fresh episodes.

use std::collections::HashMap;
use std::path::Path;

use anyhow::{bail, Context, Result};
use candle_core::{DType, Device, Tensor, Var};
use safetensors::tensor::{Dtype, TensorView};
use safetensors::SafeTensors;
use serde::{Deserialize, Serialize};

use crate::ppo::normalizer::RunningMeanStd;
use crate::ppo::{Policy, Ppo, PpoConfig};

/// Metadata key of the checkpoint's JSON description.
pub const META_KEY: &str = "tasktokens.train_checkpoint";
/// Version of the checkpoint layout.
pub const CHECKPOINT_VERSION: u32 = 1;

/// What a checkpoint records besides tensors.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CheckpointMeta {
    /// Layout version ([`CHECKPOINT_VERSION`]).
    pub version: u32,
    /// Updates done.
    pub updates: u64,
    /// Environment steps done.
    pub env_steps: u64,
    /// Adam step count of the actor optimiser.
    pub actor_adam_t: u64,
    /// Adam step count of the critic optimiser.
    pub critic_adam_t: u64,
    /// State of the PPO generator (decimal string: exact for every u64 in any JSON reader).
    pub rng_state: String,
    /// The PPO settings of the run.
    pub config: PpoConfig,
    /// The actor's learning rate where the adaptive schedule left it (absent in checkpoints
    /// written before the schedule existed: the configured rate); a resume goes on from it
    /// only with the schedule on and the same configured rate ([`restore_bytes`]).
    #[serde(default)]
    pub actor_lr: Option<f64>,
    /// Caller's description (mode, task, BFM hash, ...).
    pub extra: serde_json::Value,
}

enum Data {
    F32(Vec<f32>),
    F64(Vec<f64>),
}

struct Entry {
    name: String,
    shape: Vec<usize>,
    data: Data,
}

fn tensor_entry(name: String, t: &Tensor) -> Result<Entry> {
    Ok(Entry {
        name,
        shape: t.dims().to_vec(),
        data: Data::F32(t.flatten_all()?.to_vec1::<f32>()?),
    })
}

fn norm_entries(out: &mut Vec<Entry>, prefix: &str, n: &RunningMeanStd) {
    out.push(Entry {
        name: format!("{prefix}.mean"),
        shape: vec![n.mean.len()],
        data: Data::F64(n.mean.clone()),
    });
    out.push(Entry {
        name: format!("{prefix}.var"),
        shape: vec![n.var.len()],
        data: Data::F64(n.var.clone()),
    });
    out.push(Entry {
        name: format!("{prefix}.count"),
        shape: vec![],
        data: Data::F64(vec![n.count]),
    });
}

/// The checkpoint of `ppo` as safetensors bytes.
pub fn to_bytes<P: Policy>(ppo: &Ppo<P>, extra: serde_json::Value) -> Result<Vec<u8>> {
    let mut entries = Vec::new();
    for (prefix, opt) in [("actor", &ppo.actor_opt), ("critic", &ppo.critic_opt)] {
        for (i, var) in opt.vars().iter().enumerate() {
            entries.push(tensor_entry(format!("{prefix}.{i}"), var.as_tensor())?);
            entries.push(tensor_entry(format!("{prefix}.m.{i}"), &opt.m[i])?);
            entries.push(tensor_entry(format!("{prefix}.v.{i}"), &opt.v[i])?);
        }
    }
    norm_entries(&mut entries, "critic_norm", &ppo.critic_norm);
    norm_entries(&mut entries, "value_norm", &ppo.value_norm);
    if let Some(stats) = ppo.policy.input_stats() {
        norm_entries(&mut entries, "encoder_norm", stats);
    }
    let meta = CheckpointMeta {
        version: CHECKPOINT_VERSION,
        updates: ppo.updates,
        env_steps: ppo.env_steps,
        actor_adam_t: ppo.actor_opt.t,
        critic_adam_t: ppo.critic_opt.t,
        rng_state: ppo.rng.state.to_string(),
        config: ppo.config.clone(),
        actor_lr: Some(ppo.actor_lr),
        extra,
    };
    let bytes: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> = entries
        .into_iter()
        .map(|e| match e.data {
            Data::F32(v) => (
                e.name,
                Dtype::F32,
                e.shape,
                v.iter().flat_map(|x| x.to_le_bytes()).collect(),
            ),
            Data::F64(v) => (
                e.name,
                Dtype::F64,
                e.shape,
                v.iter().flat_map(|x| x.to_le_bytes()).collect(),
            ),
        })
        .collect();
    let views = bytes
        .iter()
        .map(|(n, d, s, b)| Ok((n.clone(), TensorView::new(*d, s.clone(), b)?)))
        .collect::<Result<Vec<_>>>()?;
    let metadata = HashMap::from([(META_KEY.to_string(), serde_json::to_string(&meta)?)]);
    Ok(safetensors::serialize(views, Some(metadata))?)
}

/// Writes the checkpoint of `ppo` to `path` atomically.
pub fn save<P: Policy>(ppo: &Ppo<P>, path: &Path, extra: serde_json::Value) -> Result<()> {
    let bytes = to_bytes(ppo, extra)?;
    tasktokens_runtime::format::write_atomically(path, &bytes)
        .with_context(|| format!("writing the training checkpoint {}", path.display()))?;
    Ok(())
}

/// Reads only the description of the checkpoint at `path`.
pub fn read_meta(path: &Path) -> Result<CheckpointMeta> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    meta_of(&bytes).with_context(|| format!("in {}", path.display()))
}

fn meta_of(bytes: &[u8]) -> Result<CheckpointMeta> {
    let (_, header) = SafeTensors::read_metadata(bytes)?;
    let Some(json) = header.metadata().as_ref().and_then(|m| m.get(META_KEY)) else {
        bail!("not a tasktokens training checkpoint (no `{META_KEY}` metadata)");
    };
    let meta: CheckpointMeta = serde_json::from_str(json)?;
    if meta.version != CHECKPOINT_VERSION {
        bail!(
            "training checkpoint version {} (this trainer reads {CHECKPOINT_VERSION})",
            meta.version
        );
    }
    Ok(meta)
}

/// The F32 tensor `name` of `st`, which must have `shape`: a tensor missing, of another type
/// or of another shape is an error that names it.
pub(crate) fn f32_tensor(st: &SafeTensors, name: &str, shape: &[usize]) -> Result<Tensor> {
    let v = st
        .tensor(name)
        .with_context(|| format!("tensor `{name}`"))?;
    if v.dtype() != Dtype::F32 || v.shape() != shape {
        bail!(
            "tensor `{name}` is {:?} {:?} but this run needs F32 {shape:?} (different settings?)",
            v.dtype(),
            v.shape()
        );
    }
    let values: Vec<f32> = v
        .data()
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect();
    Ok(Tensor::from_vec(values, shape, &Device::Cpu)?)
}

struct Reader<'a>(SafeTensors<'a>);

impl Reader<'_> {
    fn f32(&self, name: &str, shape: &[usize]) -> Result<Tensor> {
        f32_tensor(&self.0, name, shape)
    }

    fn f64(&self, name: &str) -> Result<Vec<f64>> {
        let v = self
            .0
            .tensor(name)
            .with_context(|| format!("tensor `{name}`"))?;
        if v.dtype() != Dtype::F64 {
            bail!("tensor `{name}` is {:?}, expected F64", v.dtype());
        }
        Ok(v.data()
            .chunks_exact(8)
            .map(|b| f64::from_le_bytes(b.try_into().expect("8 bytes")))
            .collect())
    }

    fn norm(&self, prefix: &str, size: usize) -> Result<RunningMeanStd> {
        let mean = self.f64(&format!("{prefix}.mean"))?;
        let var = self.f64(&format!("{prefix}.var"))?;
        let count = self.f64(&format!("{prefix}.count"))?;
        if mean.len() != size || var.len() != size || count.len() != 1 {
            bail!(
                "`{prefix}` has {} features but this run has {size}",
                mean.len()
            );
        }
        Ok(RunningMeanStd {
            mean,
            var,
            count: count[0],
        })
    }

    /// Number of variables stored as `prefix.0`, `prefix.1`, ...
    fn count(&self, prefix: &str) -> usize {
        self.0
            .names()
            .iter()
            .filter(|n| {
                n.strip_prefix(prefix)
                    .and_then(|r| r.strip_prefix('.'))
                    .is_some_and(|r| r.parse::<usize>().is_ok())
            })
            .count()
    }

    fn vars(&self, prefix: &str, vars: &[Var]) -> Result<Vec<(Tensor, Tensor, Tensor)>> {
        let stored = self.count(prefix);
        if stored != vars.len() {
            bail!(
                "the checkpoint has {stored} {prefix} tensors but this run trains {} (different mode or settings?)",
                vars.len()
            );
        }
        vars.iter()
            .enumerate()
            .map(|(i, var)| {
                let s = var.dims();
                Ok((
                    self.f32(&format!("{prefix}.{i}"), s)?,
                    self.f32(&format!("{prefix}.m.{i}"), s)?,
                    self.f32(&format!("{prefix}.v.{i}"), s)?,
                ))
            })
            .collect()
    }
}

/// Restores `ppo` from checkpoint bytes: every trainable variable, both optimisers, both
/// normalisers, the generator and the counts. The PPO settings of `ppo` are kept (the caller
/// may compare them with the returned description); the actor's learning rate goes on from
/// where the adaptive schedule left it only while `ppo` runs the schedule at the checkpoint's
/// configured rate, and is `ppo`'s configured rate otherwise. Nothing is changed when
/// validation fails.
pub fn restore_bytes<P: Policy>(ppo: &mut Ppo<P>, bytes: &[u8]) -> Result<CheckpointMeta> {
    let meta = meta_of(bytes)?;
    let r = Reader(SafeTensors::deserialize(bytes)?);
    let actor = r.vars("actor", ppo.actor_opt.vars())?;
    let critic = r.vars("critic", ppo.critic_opt.vars())?;
    let critic_norm = r.norm("critic_norm", ppo.critic_norm.size())?;
    let value_norm = r.norm("value_norm", ppo.value_norm.size())?;
    let encoder_norm = match ppo.policy.input_stats() {
        Some(s) => Some(r.norm("encoder_norm", s.size())?),
        None => None,
    };
    let rng_state: u64 = meta
        .rng_state
        .parse()
        .context("the checkpoint's rng_state")?;
    for (opt, loaded, t) in [
        (&mut ppo.actor_opt, actor, meta.actor_adam_t),
        (&mut ppo.critic_opt, critic, meta.critic_adam_t),
    ] {
        for (i, (w, m, v)) in loaded.into_iter().enumerate() {
            opt.vars()[i].set(&w)?;
            opt.m[i] = m;
            opt.v[i] = v;
        }
        opt.t = t;
    }
    ppo.critic_norm = critic_norm;
    ppo.value_norm = value_norm;
    if let Some(stats) = encoder_norm {
        ppo.policy.set_input_stats(stats)?;
    }
    ppo.rng.state = rng_state;
    ppo.updates = meta.updates;
    ppo.env_steps = meta.env_steps;
    ppo.actor_lr = match meta.actor_lr {
        Some(lr)
            if ppo.config.kl_target.is_some() && meta.config.actor_lr == ppo.config.actor_lr =>
        {
            lr
        }
        _ => ppo.config.actor_lr,
    };
    Ok(meta)
}

/// Restores `ppo` from the checkpoint at `path` (see [`restore_bytes`]).
pub fn load<P: Policy>(ppo: &mut Ppo<P>, path: &Path) -> Result<CheckpointMeta> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    restore_bytes(ppo, &bytes).with_context(|| format!("restoring from {}", path.display()))
}

/// Starts `vars` (an MLP's weights and biases, first layer `[in, out]`) from another run's actor,
/// where this MLP may have more inputs: the stored first-layer rows fill the first rows and the
/// extra rows (inputs the other run did not have, appended at the end) start at zero, so that
/// the new MLP computes what the stored one did. Every other tensor must match exactly.
pub fn load_actor_grown(vars: &[Var], path: &Path) -> Result<CheckpointMeta> {
    read_actor(vars, path, true)
}

/// Loads only the actor's trainable variables (e.g. a from-scratch MLP for evaluation) into `vars`.
pub fn load_actor(vars: &[Var], path: &Path) -> Result<CheckpointMeta> {
    read_actor(vars, path, false)
}

/// Reads the actor of the checkpoint at `path` into `vars`; with `grow`, the first layer may
/// have fewer input rows than `vars[0]` (see [`load_actor_grown`]).
fn read_actor(vars: &[Var], path: &Path, grow: bool) -> Result<CheckpointMeta> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let meta = meta_of(&bytes)?;
    let r = Reader(SafeTensors::deserialize(&bytes)?);
    let stored = r.count("actor");
    if stored != vars.len() {
        bail!(
            "{}: {stored} actor tensors, but this MLP has {} (different widths?)",
            path.display(),
            vars.len()
        );
    }
    for (i, var) in vars.iter().enumerate() {
        let name = format!("actor.{i}");
        let shape =
            r.0.tensor(&name)
                .with_context(|| format!("{}: tensor `{name}`", path.display()))?
                .shape()
                .to_vec();
        let want = var.dims();
        let t = r.f32(&name, &shape)?;
        if shape == want {
            var.set(&t)?;
        } else if grow && i == 0 && shape.len() == 2 && shape[1] == want[1] && shape[0] < want[0] {
            let zeros = Tensor::zeros((want[0] - shape[0], want[1]), DType::F32, &Device::Cpu)?;
            var.set(&Tensor::cat(&[&t, &zeros], 0)?)?;
        } else {
            let hint = if grow {
                " (only the first layer may gain input rows)"
            } else {
                ""
            };
            bail!(
                "{}: tensor `{name}` is {shape:?}, this MLP's is {want:?}{hint}",
                path.display()
            );
        }
    }
    Ok(meta)
}
