//! Randomly initialised model files for tests and benchmarks (no trained weights are needed to
//! measure latency or to compare implementations).
//!
//! The initialisation follows `tools/reference/bfm_reference.py`: Kaiming-uniform Linear weights,
//! small biases, LayerNorm weights near 1 and running statistics near the identity, so that
//! activations stay O(1) through the deep MLPs and the comparison tolerances are meaningful.

use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, StandardNormal};

use crate::config::{BfmConfig, TaskEncoderConfig, TokenKind};
use crate::error::Result;
use crate::format::{scoped, token_prefix, BfmFile, TaskEncoderFile, Weight, Weights};

struct Init {
    rng: StdRng,
}

impl Init {
    fn uniform(&mut self, n: usize, bound: f32) -> Vec<f32> {
        (0..n)
            .map(|_| self.rng.random_range(-bound..bound))
            .collect()
    }

    fn normal(&mut self, n: usize, mean: f32, std: f32) -> Vec<f32> {
        (0..n)
            .map(|_| {
                let z: f32 = StandardNormal.sample(&mut self.rng);
                mean + std * z
            })
            .collect()
    }

    fn linear(&mut self, w: &mut Weights, name: &str, out: usize, input: usize, gain: f32) {
        let bound = (6.0 / input as f32).sqrt();
        let values = self
            .uniform(out * input, bound)
            .into_iter()
            .map(|v| v * gain)
            .collect();
        w.insert(
            format!("{name}.weight"),
            Weight::f32(vec![out, input], values),
        );
        w.insert(
            format!("{name}.bias"),
            Weight::f32(vec![out], self.uniform(out, 0.2)),
        );
    }

    fn mlp(
        &mut self,
        w: &mut Weights,
        prefix: &str,
        input: usize,
        widths: &[usize],
        last_gain: f32,
    ) {
        let mut fan_in = input;
        for (i, &n) in widths.iter().enumerate() {
            let gain = if i + 1 == widths.len() {
                last_gain
            } else {
                1.0
            };
            self.linear(w, &scoped(prefix, &format!("mlp.{i}")), n, fan_in, gain);
            fan_in = n;
        }
    }

    fn norm(&mut self, w: &mut Weights, prefix: &str, size: usize) {
        w.insert(
            scoped(prefix, "norm.mean"),
            Weight::f32(vec![size], self.normal(size, 0.0, 0.3)),
        );
        let var = (0..size)
            .map(|_| 0.5 + 1.5 * self.rng.random::<f32>())
            .collect();
        w.insert(scoped(prefix, "norm.var"), Weight::f32(vec![size], var));
        w.insert(
            scoped(prefix, "norm.count"),
            Weight::count(self.rng.random_range(1000..1_000_000_000)),
        );
    }
}

/// A BFM file with `config` and random weights drawn from `seed`.
pub fn random_bfm(config: BfmConfig, seed: u64) -> Result<BfmFile> {
    let mut init = Init {
        rng: StdRng::seed_from_u64(seed),
    };
    let mut w = Weights::new();
    for t in config.tokens.iter().filter(|t| t.kind != TokenKind::Task) {
        let p = token_prefix(t.kind);
        if t.normalized {
            init.norm(&mut w, &p, t.input_size);
        }
        init.mlp(&mut w, &p, t.input_size, &t.widths, 1.0);
    }
    let tr = &config.transformer;
    let d = tr.d_model;
    for l in 0..tr.layers {
        let p = format!("trunk.layers.{l}");
        let b = (3.0 / d as f32).sqrt();
        w.insert(
            format!("{p}.self_attn.in_proj.weight"),
            Weight::f32(vec![3 * d, d], init.uniform(3 * d * d, b)),
        );
        w.insert(
            format!("{p}.self_attn.in_proj.bias"),
            Weight::f32(vec![3 * d], init.uniform(3 * d, 0.2)),
        );
        init.linear(&mut w, &format!("{p}.self_attn.out_proj"), d, d, 1.0);
        init.linear(&mut w, &format!("{p}.ff.0"), tr.feed_forward, d, 1.0);
        init.linear(&mut w, &format!("{p}.ff.1"), d, tr.feed_forward, 1.0);
        for n in ["norm1", "norm2"] {
            w.insert(
                format!("{p}.{n}.weight"),
                Weight::f32(vec![d], init.normal(d, 1.0, 0.2)),
            );
            w.insert(
                format!("{p}.{n}.bias"),
                Weight::f32(vec![d], init.normal(d, 0.0, 0.2)),
            );
        }
    }
    init.mlp(&mut w, "prior", d, &config.prior_widths, 1.0);
    init.mlp(
        &mut w,
        "latent_embed",
        config.latent_size(),
        &config.latent_embed_widths,
        1.0,
    );
    init.norm(&mut w, "decoder", config.self_obs_size());
    let mut dec = config.decoder_widths.clone();
    dec.push(config.action_size);
    init.mlp(&mut w, "decoder", config.decoder_input_size(), &dec, 0.5);
    BfmFile::new(config, w)
}

/// A task encoder for `bfm` called `task` with `input_size` inputs, hidden `widths` (the output
/// layer to `d_model` is appended) and random weights drawn from `seed`.
pub fn random_task_encoder(
    bfm: &BfmFile,
    task: &str,
    input_size: usize,
    hidden: &[usize],
    seed: u64,
) -> Result<TaskEncoderFile> {
    let mut init = Init {
        rng: StdRng::seed_from_u64(seed),
    };
    let mut widths = hidden.to_vec();
    widths.push(bfm.config.transformer.d_model);
    let mut w = Weights::new();
    init.norm(&mut w, "", input_size);
    init.mlp(&mut w, "", input_size, &widths, 1.0);
    let config = TaskEncoderConfig {
        task: task.to_string(),
        input_size,
        pose_input: Default::default(),
        widths,
        obs_clamp: None,
        norm_eps: 1e-5,
        bfm_hash: bfm.content_hash().to_string(),
        provenance: Default::default(),
    };
    TaskEncoderFile::new(config, w)
}

/// `n` standard-normal values drawn from `seed` (random inputs for tests and benchmarks).
pub fn random_values(n: usize, seed: u64) -> Vec<f32> {
    let mut init = Init {
        rng: StdRng::seed_from_u64(seed),
    };
    init.normal(n, 0.0, 1.0)
}

/// Owned random inputs of a batch in which every character has the same visibility: all history
/// tokens, the first `visible_targets` target-pose tokens, no text or object token, and (when
/// given) the same task. Masked groups are still present, with their visibility all zero, as a
/// runtime that runs the full sequence gets them. Used by the benchmarks and the comparison tool.
#[derive(Clone, Debug)]
pub struct RandomBatch {
    /// Number of characters.
    pub batch: usize,
    /// `[B, self_obs_size]`.
    pub self_obs: Vec<f32>,
    /// Every group but `state` and `task`, in sequence order: kind, `[B, count, input]` values,
    /// and `[B, count]` visibility for maskable groups.
    pub groups: Vec<(TokenKind, Vec<f32>, Option<Vec<u8>>)>,
    /// Per character, its task (`None` everywhere when built without a task).
    pub tasks: Vec<Option<usize>>,
    /// `[B, task_input_stride]` task-encoder inputs.
    pub task_inputs: Vec<f32>,
    /// Task input size.
    pub task_input_stride: usize,
}

impl RandomBatch {
    /// `batch` characters of `config`; `task` is `(index, input size)` of the task every
    /// character runs.
    pub fn new(
        config: &BfmConfig,
        batch: usize,
        visible_targets: usize,
        task: Option<(usize, usize)>,
        seed: u64,
    ) -> Self {
        let mut seed = seed;
        let mut next = |n: usize| {
            seed = seed.wrapping_add(0x9e37_79b9);
            random_values(n, seed)
        };
        let mut groups = Vec::new();
        for spec in &config.tokens {
            if matches!(spec.kind, TokenKind::State | TokenKind::Task) {
                continue;
            }
            let values = next(batch * spec.count * spec.input_size);
            let visible = spec.maskable.then(|| {
                (0..batch * spec.count)
                    .map(|i| {
                        let t = i % spec.count;
                        match spec.kind {
                            TokenKind::History => 1,
                            TokenKind::TargetPose => (t < visible_targets) as u8,
                            _ => 0,
                        }
                    })
                    .collect()
            });
            groups.push((spec.kind, values, visible));
        }
        let stride = task.map_or(1, |t| t.1);
        RandomBatch {
            batch,
            self_obs: next(batch * config.self_obs_size()),
            groups,
            tasks: vec![task.map(|t| t.0); batch],
            task_inputs: next(batch * stride),
            task_input_stride: stride,
        }
    }

    /// The first `n` characters as a batch of their own.
    pub fn first_rows(&self, config: &BfmConfig, n: usize) -> RandomBatch {
        let n = n.min(self.batch);
        let groups = self
            .groups
            .iter()
            .map(|(kind, values, visible)| {
                let spec = config.token(*kind).expect("group of this config");
                (
                    *kind,
                    values[..n * spec.count * spec.input_size].to_vec(),
                    visible.as_ref().map(|v| v[..n * spec.count].to_vec()),
                )
            })
            .collect();
        RandomBatch {
            batch: n,
            self_obs: self.self_obs[..n * config.self_obs_size()].to_vec(),
            groups,
            tasks: self.tasks[..n].to_vec(),
            task_inputs: self.task_inputs[..n * self.task_input_stride].to_vec(),
            task_input_stride: self.task_input_stride,
        }
    }

    /// Borrowed group inputs (build once, outside the hot loop).
    pub fn groups(&self) -> Vec<crate::engine::GroupInput<'_>> {
        self.groups
            .iter()
            .map(|(kind, values, visible)| crate::engine::GroupInput {
                kind: *kind,
                values,
                visible: visible.as_deref(),
            })
            .collect()
    }

    /// The step input over `groups` (from [`RandomBatch::groups`]).
    pub fn input<'a>(
        &'a self,
        groups: &'a [crate::engine::GroupInput<'a>],
    ) -> crate::engine::StepInput<'a> {
        crate::engine::StepInput {
            batch: self.batch,
            self_obs: &self.self_obs,
            groups,
            tasks: &self.tasks,
            task_inputs: &self.task_inputs,
            task_input_stride: self.task_input_stride,
        }
    }

    /// Visible tokens of one character (they all have the same).
    pub fn visible_tokens(&self, config: &BfmConfig) -> usize {
        let b = self.batch.max(1);
        let groups: usize = self
            .groups
            .iter()
            .map(|(kind, _, vis)| match vis {
                Some(v) => v.iter().filter(|x| **x != 0).count() / b,
                None => config.token(*kind).map_or(0, |t| t.count),
            })
            .sum();
        1 + groups + self.tasks.first().copied().flatten().is_some() as usize
    }
}
