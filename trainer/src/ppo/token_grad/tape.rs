//! What a forward pass keeps for the backward pass, and the constant part of a batch
//! ([`Prepared`]).

use super::*;

/// What the first layer's attention keeps for the backward pass
/// ([`TokenGradModel::first_layer_attention`]).
pub(super) struct FirstLayerTape {
    /// Every row's projections `[n * T, 3d]` (the task rows' own).
    pub(super) qkv: Vec<f32>,
    /// The constant mixed values of every row `[n * T, d]`.
    pub(super) mix: Vec<f32>,
    /// Weights on the task row `[n, rows, heads]`.
    pub(super) weights: Vec<f32>,
    /// The task row's attention weights `[n, heads, T]` (empty when it is not a query row).
    pub(super) task_attn: Vec<f32>,
}

/// What a layer's attention keeps for the backward pass.
pub(super) enum AttentionTape {
    /// The first layer, where only the task row changes.
    First(FirstLayerTape),
    /// A middle layer: every row's queries, keys and values `[n * T, 3d]` and the weights
    /// `[n, heads, T, T]`.
    Projected { qkv: Vec<f32>, attn: Vec<f32> },
    /// The last layer's state-row attention ([`EncoderLayer::state_row_attention`]): its input
    /// rows `[n * T, d]`, folded queries `[n, heads, d]` and weights `[n, heads, T]`.
    StateRow {
        input: Vec<f32>,
        qk: Vec<f32>,
        attn: Vec<f32>,
    },
}

/// What one transformer layer keeps for the backward pass. In the last layer only the state
/// row leaves the attention (`rows` = 1 per sample).
pub(super) struct LayerTape {
    pub(super) attention: AttentionTape,
    pub(super) norm1: (Vec<f32>, Vec<f32>),
    /// Feed-forward hidden layer after the ReLU `[n * rows, ff]`.
    pub(super) hidden: Vec<f32>,
    pub(super) norm2: (Vec<f32>, Vec<f32>),
}

/// What [`TokenGradModel::backward`] needs from a forward pass over one chunk of samples.
pub(super) struct ChunkTape {
    pub(super) n: usize,
    pub(super) layers: Vec<LayerTape>,
    pub(super) prior: Vec<Vec<f32>>,
    pub(super) latent_embed: Vec<Vec<f32>>,
    pub(super) decoder: Vec<Vec<f32>>,
}

/// The forward state of a minibatch, for [`TokenGradModel::backward`].
pub struct Tape {
    pub(super) chunks: Vec<ChunkTape>,
}

/// The constant part of a batch of samples under the frozen model: the observation tokens, their
/// first-layer projections and attention over each other, and the decoder's contribution of the
/// inputs other than the latent. Batches put together with [`Prepared::concat`] stay where they
/// are (a rollout's steps are not copied again).
pub struct Prepared {
    pub(super) rows: usize,
    pub(super) parts: Vec<PreparedPart>,
    /// First row of each part.
    pub(super) starts: Vec<usize>,
}

/// One batch of [`Prepared`] samples, as [`TokenGradModel::prepare`] made it.
pub(super) struct PreparedPart {
    pub(super) tokens: Vec<f32>,
    pub(super) bias: Vec<f32>,
    pub(super) qkv0: Vec<f32>,
    /// Per row and head, the first layer's attention over the other rows than the task row:
    /// the mixed values `[rows, T, d]` (heads side by side) and the log-sum-exp of the scores
    /// `[rows, T, heads]` (the task row's own entries are unused).
    pub(super) mix0: Vec<f32>,
    pub(super) lse0: Vec<f32>,
    pub(super) decoder0: Vec<f32>,
}

impl Prepared {
    /// The samples of `parts` in order (e.g. a rollout's steps), all from one model.
    pub fn concat(parts: Vec<Prepared>) -> Result<Prepared> {
        let mut all = Prepared {
            rows: 0,
            parts: Vec::new(),
            starts: Vec::new(),
        };
        let per_row = |p: &PreparedPart, rows: usize| {
            let r = rows.max(1);
            [p.tokens.len() / r, p.qkv0.len() / r, p.decoder0.len() / r]
        };
        let mut shape = None;
        for p in parts {
            for (i, part) in p.parts.into_iter().enumerate() {
                let end = p.starts.get(i + 1).copied().unwrap_or(p.rows);
                let rows = end - p.starts[i];
                if rows == 0 {
                    continue;
                }
                let s = per_row(&part, rows);
                if *shape.get_or_insert(s) != s {
                    bail!("prepared batches of different models");
                }
                all.starts.push(all.rows);
                all.rows += rows;
                all.parts.push(part);
            }
        }
        if all.parts.is_empty() {
            bail!("no prepared samples to concatenate");
        }
        Ok(all)
    }

    /// Number of samples.
    pub fn rows(&self) -> usize {
        self.rows
    }

    /// The part holding sample `r` and the sample's row in it.
    pub(super) fn locate(&self, r: usize) -> (&PreparedPart, usize) {
        let i = self.starts.partition_point(|s| *s <= r) - 1;
        (&self.parts[i], r - self.starts[i])
    }
}
