//! Freshly initialised files: one walk over the tensor schema ([`super::schema`]), with two ways
//! of drawing the values ([`Init`]).

use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, StandardNormal};

use super::schema::{self, Role, TensorSpec};
use super::weights::{Weight, Weights};
use super::{BfmFile, TaskEncoderFile};
use crate::config::{BfmConfig, PoseInput, TaskEncoderConfig};
use crate::error::Result;

/// How fresh weights are drawn.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Init {
    /// What training starts from: PyTorch's default `Linear` initialisation (uniform in
    /// `±1/sqrt(fan_in)` for weights and biases), identity statistics and LayerNorm.
    Fresh,
    /// Varied values for tests and benchmarks, as `tools/reference/bfm_reference.py`:
    /// Kaiming-uniform weights, small biases, LayerNorm weights near 1 and statistics near the
    /// identity, so that activations stay O(1) through the deep MLPs and comparisons between
    /// implementations are meaningful (no trained weights are needed to measure latency).
    Varied,
}

struct Draw {
    rng: StdRng,
}

impl Draw {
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

    fn fresh(&mut self, spec: &TensorSpec, n: usize) -> Vec<f32> {
        match spec.role {
            Role::StatsVar | Role::LayerNormWeight => vec![1.0; n],
            Role::StatsMean | Role::LayerNormBias => vec![0.0; n],
            Role::LinearWeight { fan_in, .. } | Role::LinearBias { fan_in } => {
                self.uniform(n, 1.0 / (fan_in as f32).sqrt())
            }
            Role::AttentionInWeight => self.uniform(n, 1.0 / (spec.shape[1] as f32).sqrt()),
            Role::AttentionInBias => self.uniform(n, 1.0 / ((n / 3) as f32).sqrt()),
            Role::StatsCount => unreachable!("a count holds no floats"),
        }
    }

    fn varied(&mut self, spec: &TensorSpec, n: usize) -> Vec<f32> {
        match spec.role {
            Role::StatsMean => self.normal(n, 0.0, 0.3),
            Role::StatsVar => (0..n)
                .map(|_| 0.5 + 1.5 * self.rng.random::<f32>())
                .collect(),
            Role::LinearWeight {
                fan_in,
                action_output,
            } => {
                let gain = if action_output { 0.5 } else { 1.0 };
                let bound = (6.0 / fan_in as f32).sqrt();
                self.uniform(n, bound)
                    .into_iter()
                    .map(|v| v * gain)
                    .collect()
            }
            Role::LinearBias { .. } | Role::AttentionInBias => self.uniform(n, 0.2),
            Role::AttentionInWeight => self.uniform(n, (3.0 / spec.shape[1] as f32).sqrt()),
            Role::LayerNormWeight => self.normal(n, 1.0, 0.2),
            Role::LayerNormBias => self.normal(n, 0.0, 0.2),
            Role::StatsCount => unreachable!("a count holds no floats"),
        }
    }
}

fn draw(specs: &[TensorSpec], seed: u64, init: Init) -> Weights {
    let mut d = Draw {
        rng: StdRng::seed_from_u64(seed),
    };
    let mut w = Weights::new();
    for spec in specs {
        if !spec.is_float() {
            let count = match init {
                Init::Fresh => 1,
                Init::Varied => d.rng.random_range(1000..1_000_000_000),
            };
            w.insert(&spec.name, Weight::count(count));
            continue;
        }
        let n: usize = spec.shape.iter().product();
        let values = match init {
            Init::Fresh => d.fresh(spec, n),
            Init::Varied => d.varied(spec, n),
        };
        w.insert(&spec.name, Weight::f32(spec.shape.clone(), values));
    }
    w
}

/// `n` standard-normal values drawn from `seed` (`engine::random::random_values`).
pub(crate) fn random_values(n: usize, seed: u64) -> Vec<f32> {
    Draw {
        rng: StdRng::seed_from_u64(seed),
    }
    .normal(n, 0.0, 1.0)
}

impl BfmFile {
    /// A BFM with freshly initialised weights ([`Init::Fresh`]: for pretraining and for
    /// pipeline checks).
    pub fn random(config: BfmConfig, seed: u64) -> Result<Self> {
        Self::random_with(config, seed, Init::Fresh)
    }

    /// A BFM whose weights are drawn from `seed` as `init` says.
    pub fn random_with(config: BfmConfig, seed: u64, init: Init) -> Result<Self> {
        config.validate()?;
        let w = draw(&schema::bfm_tensors(&config), seed, init);
        BfmFile::new(config, w)
    }
}

impl TaskEncoderFile {
    /// A freshly initialised task encoder for `bfm`: `input_size` inputs (ending with the
    /// paper's 6 root and head coordinates), hidden `widths`, and a last layer to the BFM's
    /// `d_model`.
    pub fn random(
        bfm: &BfmFile,
        task: &str,
        input_size: usize,
        hidden: &[usize],
        seed: u64,
    ) -> Result<Self> {
        Self::random_with_pose(bfm, task, PoseInput::default(), input_size, hidden, seed)
    }

    /// [`Self::random`] with another current-pose part `pose_input`.
    pub fn random_with_pose(
        bfm: &BfmFile,
        task: &str,
        pose_input: PoseInput,
        input_size: usize,
        hidden: &[usize],
        seed: u64,
    ) -> Result<Self> {
        Self::random_with(bfm, task, pose_input, input_size, hidden, seed, Init::Fresh)
    }

    /// A task encoder for `bfm` with current-pose part `pose_input`, `input_size` inputs in
    /// all, hidden `widths` (the layer to `d_model` is appended), drawn from `seed` as `init`
    /// says.
    pub fn random_with(
        bfm: &BfmFile,
        task: &str,
        pose_input: PoseInput,
        input_size: usize,
        hidden: &[usize],
        seed: u64,
        init: Init,
    ) -> Result<Self> {
        let mut widths = hidden.to_vec();
        widths.push(bfm.config.transformer.d_model);
        let config = TaskEncoderConfig {
            task: task.to_string(),
            input_size,
            pose_input,
            widths,
            obs_clamp: bfm.config.obs_clamp,
            norm_eps: bfm.config.norm_eps,
            bfm_hash: bfm.content_hash().to_string(),
            provenance: Default::default(),
        };
        let w = draw(&schema::encoder_tensors(&config), seed, init);
        TaskEncoderFile::new(config, w)
    }
}
