//! Random inputs for tests and benchmarks (the weights come from
//! [`BfmFile::random_with`](crate::BfmFile::random_with) with [`Init::Varied`](crate::format::Init::Varied)).

use crate::config::{BfmConfig, PoseInput, TokenKind};
use crate::error::Result;
use crate::format::{BfmFile, Init, TaskEncoderFile};

/// `n` standard-normal values drawn from `seed` (random inputs for tests and benchmarks).
pub fn random_values(n: usize, seed: u64) -> Vec<f32> {
    crate::format::random_values(n, seed)
}

/// A BFM with `config` and [`Init::Varied`] weights drawn from `seed`.
pub fn random_bfm(config: BfmConfig, seed: u64) -> Result<BfmFile> {
    BfmFile::random_with(config, seed, Init::Varied)
}

/// A task encoder for `bfm` called `task` with `input_size` inputs, hidden `widths` (the output
/// layer to `d_model` is appended) and [`Init::Varied`] weights drawn from `seed`; its input
/// clamp and normalisation epsilon are the BFM's.
pub fn random_task_encoder(
    bfm: &BfmFile,
    task: &str,
    input_size: usize,
    hidden: &[usize],
    seed: u64,
) -> Result<TaskEncoderFile> {
    let pose = PoseInput::default();
    TaskEncoderFile::random_with(bfm, task, pose, input_size, hidden, seed, Init::Varied)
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
