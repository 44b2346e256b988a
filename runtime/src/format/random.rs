//! Freshly initialised weights: PyTorch's default `Linear` initialisation (uniform in
//! `±1/sqrt(fan_in)` for weights and biases), identity normalisation statistics and LayerNorm.
//! Used for new task encoders before training, and for test and benchmark models.

use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

use super::weights::{Expected, Weight, Weights};
use super::{expected_bfm_tensors, expected_encoder_tensors, BfmFile, TaskEncoderFile};
use crate::config::{BfmConfig, PoseInput, TaskEncoderConfig};
use crate::error::Result;

fn init(expected: &[Expected], seed: u64) -> Weights {
    let mut rng = StdRng::seed_from_u64(seed);
    let mut w = Weights::new();
    for e in expected {
        if !e.float {
            w.insert(&e.name, Weight::count(1));
            continue;
        }
        let n: usize = e.shape.iter().product();
        let values = if e.name.ends_with("norm.var")
            || (e.name.contains(".norm") && e.name.ends_with(".weight"))
        {
            vec![1.0; n]
        } else if e.name.ends_with("norm.mean")
            || (e.name.contains(".norm") && e.name.ends_with(".bias"))
        {
            vec![0.0; n]
        } else {
            // Linear weight [out, in] or bias [out]: PyTorch bounds both by 1/sqrt(in).
            let fan_in = if e.shape.len() == 2 {
                e.shape[1]
            } else {
                expected
                    .iter()
                    .find(|o| o.name == e.name.replace(".bias", ".weight"))
                    .map_or(n, |o| o.shape[1])
            };
            let bound = 1.0 / (fan_in as f32).sqrt();
            (0..n).map(|_| rng.random_range(-bound..bound)).collect()
        };
        w.insert(&e.name, Weight::f32(e.shape.clone(), values));
    }
    w
}

impl BfmFile {
    /// A BFM with freshly initialised weights (for tests, benchmarks and pretraining).
    pub fn random(config: BfmConfig, seed: u64) -> Result<Self> {
        config.validate()?;
        let w = init(&expected_bfm_tensors(&config), seed);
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
        let w = init(&expected_encoder_tensors(&config), seed);
        TaskEncoderFile::new(config, w)
    }
}
