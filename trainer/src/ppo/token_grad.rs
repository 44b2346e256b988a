//! The frozen BFM after its token embeddings, as a function of the task token, with a
//! hand-written backward pass to that token.
//!
//! Task Tokens needs, per PPO minibatch, the action mean of the frozen model and the gradient of
//! the loss with respect to the one task token (the encoder's output). Candle's autograd gets
//! there through a general graph: every op allocates, records and replays. This pass knows the
//! model: it computes the parts that never change during a learning phase once ([`Prepared`]:
//! the embedded observation tokens, the first layer's projections of them, the decoder's
//! contribution of the self observation), keeps only what the backward pass reads, computes only
//! the state row in the last layer, and computes input gradients only (no weight is trained).
//! [`TokenGradModel::forward`] and [`TokenGradModel::backward`] agree with candle's autograd on
//! the same model (tests in `ppo::tests`).

use anyhow::{bail, Result};
use rayon::prelude::*;
use tasktokens_model::BfmContext;
use tasktokens_runtime::config::{BfmConfig, OutputActivation};
use tasktokens_runtime::format::{scoped, Weights};
use tasktokens_runtime::BfmFile;

use super::dense::{gemm_nn, gemm_nt};

/// Samples per parallel work item.
const CHUNK: usize = 32;

/// A linear layer `y = x W^T + b`, `W` row-major `[out, in]` (PyTorch layout).
struct Linear {
    w: Vec<f32>,
    b: Vec<f32>,
    inputs: usize,
    outputs: usize,
}

impl Linear {
    fn load(weights: &Weights, prefix: &str) -> Result<Self> {
        let w = weights.values(&format!("{prefix}.weight"))?.to_vec();
        let b = weights.values(&format!("{prefix}.bias"))?.to_vec();
        let outputs = b.len();
        if outputs == 0 || w.len() % outputs != 0 {
            bail!(
                "`{prefix}`: weight of {} values for {outputs} outputs",
                w.len()
            );
        }
        Ok(Linear {
            inputs: w.len() / outputs,
            w,
            b,
            outputs,
        })
    }

    /// `y[m, out] = x[m, in] W^T + b`.
    #[inline(always)]
    fn forward(&self, x: &[f32], m: usize) -> Vec<f32> {
        let mut y = bias_rows(&self.b, m);
        gemm_nt(
            m,
            self.inputs,
            self.outputs,
            x,
            self.inputs,
            &self.w,
            self.inputs,
            &mut y,
            self.outputs,
            true,
        );
        y
    }

    /// `gx[m, in] = gy[m, out] W`.
    #[inline(always)]
    fn backward(&self, gy: &[f32], m: usize) -> Vec<f32> {
        let mut gx = vec![0.0; m * self.inputs];
        gemm_nn(
            m,
            self.outputs,
            self.inputs,
            gy,
            self.outputs,
            &self.w,
            self.inputs,
            &mut gx,
            self.inputs,
            false,
        );
        gx
    }
}

#[inline(always)]
fn bias_rows(b: &[f32], m: usize) -> Vec<f32> {
    let mut y = Vec::with_capacity(m * b.len());
    for _ in 0..m {
        y.extend_from_slice(b);
    }
    y
}

/// A ReLU MLP (no activation after the last layer), as `model::layers::Mlp`.
struct Mlp {
    layers: Vec<Linear>,
}

impl Mlp {
    fn load(weights: &Weights, prefix: &str, layers: usize) -> Result<Self> {
        let layers = (0..layers)
            .map(|i| Linear::load(weights, &scoped(prefix, &format!("mlp.{i}"))))
            .collect::<Result<_>>()?;
        Ok(Mlp { layers })
    }

    /// Every layer's output (hidden ones after the ReLU); the last is the MLP's output.
    #[inline(always)]
    fn forward(&self, x: &[f32], m: usize) -> Vec<Vec<f32>> {
        let mut outs: Vec<Vec<f32>> = Vec::with_capacity(self.layers.len());
        for (i, l) in self.layers.iter().enumerate() {
            let mut y = l.forward(outs.last().map_or(x, |v| v.as_slice()), m);
            if i + 1 < self.layers.len() {
                relu(&mut y);
            }
            outs.push(y);
        }
        outs
    }

    /// The gradient at the first layer's pre-activation from the gradient `g` at the output,
    /// given the outputs of [`Mlp::forward`].
    #[inline(always)]
    fn backward_from(&self, outs: &[Vec<f32>], mut g: Vec<f32>, m: usize) -> Vec<f32> {
        for i in (1..self.layers.len()).rev() {
            g = self.layers[i].backward(&g, m);
            relu_backward(&mut g, &outs[i - 1]);
        }
        g
    }
}

#[inline(always)]
fn relu(x: &mut [f32]) {
    for v in x {
        *v = v.max(0.0);
    }
}

/// Zeroes `g` where the ReLU's output `y` is zero.
#[inline(always)]
fn relu_backward(g: &mut [f32], y: &[f32]) {
    for (g, y) in g.iter_mut().zip(y) {
        if *y <= 0.0 {
            *g = 0.0;
        }
    }
}

/// LayerNorm over rows of `d` values; keeps the normalised values and inverse deviations.
struct LayerNorm {
    gamma: Vec<f32>,
    beta: Vec<f32>,
    eps: f32,
}

impl LayerNorm {
    fn load(weights: &Weights, prefix: &str, eps: f64) -> Result<Self> {
        Ok(LayerNorm {
            gamma: weights.values(&format!("{prefix}.weight"))?.to_vec(),
            beta: weights.values(&format!("{prefix}.bias"))?.to_vec(),
            eps: eps as f32,
        })
    }

    /// Normalises `u` in place to the layer's output; returns (normalised, 1/std per row).
    #[inline(always)]
    fn forward(&self, u: &mut [f32]) -> (Vec<f32>, Vec<f32>) {
        let d = self.gamma.len();
        let mut normed = vec![0.0; u.len()];
        let mut rstd = Vec::with_capacity(u.len() / d);
        for (row, nrow) in u.chunks_exact_mut(d).zip(normed.chunks_exact_mut(d)) {
            let mean = row.iter().sum::<f32>() / d as f32;
            let var = row.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / d as f32;
            let r = 1.0 / (var + self.eps).sqrt();
            for j in 0..d {
                nrow[j] = (row[j] - mean) * r;
                row[j] = nrow[j] * self.gamma[j] + self.beta[j];
            }
            rstd.push(r);
        }
        (normed, rstd)
    }

    /// The input gradient from the output gradient `g` (in place).
    #[inline(always)]
    fn backward(&self, g: &mut [f32], normed: &[f32], rstd: &[f32]) {
        let d = self.gamma.len();
        for ((grow, nrow), r) in g.chunks_exact_mut(d).zip(normed.chunks_exact(d)).zip(rstd) {
            let (mut mean_g, mut mean_gn) = (0.0f32, 0.0f32);
            for j in 0..d {
                let gn = grow[j] * self.gamma[j];
                grow[j] = gn;
                mean_g += gn;
                mean_gn += gn * nrow[j];
            }
            mean_g /= d as f32;
            mean_gn /= d as f32;
            for j in 0..d {
                grow[j] = r * (grow[j] - mean_g - nrow[j] * mean_gn);
            }
        }
    }
}

struct EncoderLayer {
    in_proj: Linear,
    out_proj: Linear,
    ff0: Linear,
    ff1: Linear,
    norm1: LayerNorm,
    norm2: LayerNorm,
}

impl EncoderLayer {
    /// Rows of the packed input projection: queries 0, keys 1, values 2; `head`'s share.
    #[inline(always)]
    fn proj_rows(&self, which: usize, head: usize, hd: usize) -> &[f32] {
        let d = self.in_proj.inputs;
        &self.in_proj.w[(which * d + head * hd) * d..]
    }

    /// Attention of the state row only over the rows `x` (`[n * t, d]`), with the keys and
    /// values folded into the query side: the scores are `(W_k,h^T q_h) . x_j` (the key bias
    /// adds the same to every score and cancels in the softmax) and the output is
    /// `W_v,h (sum_j a_hj x_j) + b_v,h`, about `4 d^2 + 2 T d` multiply-adds per sample instead
    /// of the `2 T d^2` of projecting every row. Returns the attention output `[n, d]`, the
    /// folded queries `[n, heads, d]` and the attention weights `[n, heads, t]`.
    #[inline(always)]
    fn state_row_attention(
        &self,
        x: &[f32],
        bias: &[f32],
        (n, t, heads): (usize, usize, usize),
    ) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
        let d = self.in_proj.inputs;
        let hd = d / heads;
        let scale = 1.0 / (hd as f32).sqrt();
        let b = &self.in_proj.b;
        let mut q = bias_rows(&b[..d], n);
        gemm_nt(n, d, d, x, t * d, &self.in_proj.w, d, &mut q, d, true);
        let mut qk = vec![0.0; n * heads * d];
        for head in 0..heads {
            let w_k = self.proj_rows(1, head, hd);
            gemm_nn(
                n,
                hd,
                d,
                &q[head * hd..],
                d,
                w_k,
                d,
                &mut qk[head * d..],
                heads * d,
                false,
            );
        }
        let mut attn = vec![0.0; n * heads * t];
        let mut mixed = vec![0.0; n * heads * d];
        for s in 0..n {
            let z = &x[s * t * d..][..t * d];
            for head in 0..heads {
                let at = (s * heads + head) * t;
                let a = &mut attn[at..at + t];
                let qk = &qk[(s * heads + head) * d..][..d];
                for (j, a) in a.iter_mut().enumerate() {
                    *a = scale * dot(qk, &z[j * d..][..d]) + bias[s * t + j];
                }
                softmax(a);
                let m = &mut mixed[(s * heads + head) * d..][..d];
                for (j, a) in a.iter().enumerate() {
                    axpy(*a, &z[j * d..][..d], m);
                }
            }
        }
        let mut y = bias_rows(&b[2 * d..], n);
        for head in 0..heads {
            let w_v = self.proj_rows(2, head, hd);
            gemm_nt(
                n,
                d,
                hd,
                &mixed[head * d..],
                heads * d,
                w_v,
                d,
                &mut y[head * hd..],
                d,
                true,
            );
        }
        (y, qk, attn)
    }

    /// The gradient at the rows `x` of [`EncoderLayer::state_row_attention`] from the gradient
    /// `g_y` at its output and `g_res` at the state row's residual path.
    #[allow(clippy::too_many_arguments)]
    #[inline(always)]
    fn state_row_attention_backward(
        &self,
        x: &[f32],
        qk: &[f32],
        attn: &[f32],
        g_y: &[f32],
        g_res: &[f32],
        (n, t, heads): (usize, usize, usize),
    ) -> Vec<f32> {
        let d = self.in_proj.inputs;
        let hd = d / heads;
        let scale = 1.0 / (hd as f32).sqrt();
        let mut g_mixed = vec![0.0; n * heads * d];
        for head in 0..heads {
            let w_v = self.proj_rows(2, head, hd);
            let g = &mut g_mixed[head * d..];
            gemm_nn(n, hd, d, &g_y[head * hd..], d, w_v, d, g, heads * d, false);
        }
        let mut g_x = vec![0.0; n * t * d];
        let mut g_qk = vec![0.0; n * heads * d];
        let mut g_a = vec![0.0; t];
        for s in 0..n {
            let z = &x[s * t * d..][..t * d];
            let g_z = &mut g_x[s * t * d..][..t * d];
            for head in 0..heads {
                let row = s * heads + head;
                let a = &attn[row * t..][..t];
                let g_m = &g_mixed[row * d..][..d];
                let mut dotsum = 0.0;
                for j in 0..t {
                    g_a[j] = dot(g_m, &z[j * d..][..d]);
                    dotsum += a[j] * g_a[j];
                }
                let qk = &qk[row * d..][..d];
                let g_qk = &mut g_qk[row * d..][..d];
                for j in 0..t {
                    let g_s = a[j] * (g_a[j] - dotsum) * scale;
                    let g_zj = &mut g_z[j * d..][..d];
                    axpy(a[j], g_m, g_zj);
                    axpy(g_s, qk, g_zj);
                    axpy(g_s, &z[j * d..][..d], g_qk);
                }
            }
        }
        let mut g_q = vec![0.0; n * d];
        for head in 0..heads {
            let w_k = self.proj_rows(1, head, hd);
            gemm_nt(
                n,
                d,
                hd,
                &g_qk[head * d..],
                heads * d,
                w_k,
                d,
                &mut g_q[head * hd..],
                d,
                false,
            );
        }
        gemm_nn(n, d, d, &g_q, d, &self.in_proj.w, d, &mut g_x, t * d, true);
        for s in 0..n {
            axpy(1.0, &g_res[s * d..][..d], &mut g_x[s * t * d..][..d]);
        }
        g_x
    }
}

/// What the first layer's attention keeps for the backward pass
/// ([`TokenGradModel::first_layer_attention`]).
struct FirstLayerTape {
    /// Every row's projections `[n * T, 3d]` (the task rows' own).
    qkv: Vec<f32>,
    /// The constant mixed values of every row `[n * T, d]`.
    mix: Vec<f32>,
    /// Weights on the task row `[n, rows, heads]`.
    weights: Vec<f32>,
    /// The task row's attention weights `[n, heads, T]` (empty when it is not a query row).
    task_attn: Vec<f32>,
}

/// What a layer's attention keeps for the backward pass.
enum AttentionTape {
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
struct LayerTape {
    attention: AttentionTape,
    norm1: (Vec<f32>, Vec<f32>),
    /// Feed-forward hidden layer after the ReLU `[n * rows, ff]`.
    hidden: Vec<f32>,
    norm2: (Vec<f32>, Vec<f32>),
}

/// What [`TokenGradModel::backward`] needs from a forward pass over one chunk of samples.
struct ChunkTape {
    n: usize,
    layers: Vec<LayerTape>,
    prior: Vec<Vec<f32>>,
    latent_embed: Vec<Vec<f32>>,
    decoder: Vec<Vec<f32>>,
}

/// The forward state of a minibatch, for [`TokenGradModel::backward`].
pub struct Tape {
    chunks: Vec<ChunkTape>,
}

/// The constant part of a batch of samples under the frozen model: the observation tokens, their
/// first-layer projections and attention over each other, and the decoder's contribution of the
/// inputs other than the latent. Batches put together with [`Prepared::concat`] stay where they
/// are (a rollout's steps are not copied again).
pub struct Prepared {
    rows: usize,
    parts: Vec<PreparedPart>,
    /// First row of each part.
    starts: Vec<usize>,
}

/// One batch of [`Prepared`] samples, as [`TokenGradModel::prepare`] made it.
struct PreparedPart {
    tokens: Vec<f32>,
    bias: Vec<f32>,
    qkv0: Vec<f32>,
    /// Per row and head, the first layer's attention over the other rows than the task row:
    /// the mixed values `[rows, T, d]` (heads side by side) and the log-sum-exp of the scores
    /// `[rows, T, heads]` (the task row's own entries are unused).
    mix0: Vec<f32>,
    lse0: Vec<f32>,
    decoder0: Vec<f32>,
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
    fn locate(&self, r: usize) -> (&PreparedPart, usize) {
        let i = self.starts.partition_point(|s| *s <= r) - 1;
        (&self.parts[i], r - self.starts[i])
    }
}

/// The frozen BFM from its embedded tokens to the action mean, differentiable by hand with
/// respect to the task token.
pub struct TokenGradModel {
    tokens: usize,
    task_row: usize,
    d: usize,
    heads: usize,
    layers: Vec<EncoderLayer>,
    prior: Mlp,
    latent_embed: Mlp,
    decoder: Mlp,
    /// Width of the decoder's inputs before the latent embedding.
    decoder_context: usize,
    tanh: bool,
    actions: usize,
}

impl TokenGradModel {
    /// The model of `file`, for sequences of `tokens` rows with the task token at `task_row`.
    pub fn new(file: &BfmFile, tokens: usize, task_row: usize) -> Result<Self> {
        let c: &BfmConfig = &file.config;
        let w = &file.weights;
        let t = &c.transformer;
        if t.layers == 0 || !t.d_model.is_multiple_of(t.heads) {
            bail!(
                "unsupported transformer: {} layers, {} heads",
                t.layers,
                t.heads
            );
        }
        if task_row == 0 || task_row >= tokens {
            bail!("the task token must follow the state token (row {task_row} of {tokens})");
        }
        let layers = (0..t.layers)
            .map(|l| {
                let p = format!("trunk.layers.{l}");
                Ok(EncoderLayer {
                    in_proj: Linear::load(w, &format!("{p}.self_attn.in_proj"))?,
                    out_proj: Linear::load(w, &format!("{p}.self_attn.out_proj"))?,
                    ff0: Linear::load(w, &format!("{p}.ff.0"))?,
                    ff1: Linear::load(w, &format!("{p}.ff.1"))?,
                    norm1: LayerNorm::load(w, &format!("{p}.norm1"), t.layer_norm_eps)?,
                    norm2: LayerNorm::load(w, &format!("{p}.norm2"), t.layer_norm_eps)?,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        if c.prior_widths.is_empty() || c.latent_embed_widths.is_empty() {
            bail!("the prior and the latent embedding need at least one layer each");
        }
        let decoder = Mlp::load(w, "decoder", c.decoder_widths.len() + 1)?;
        let latent_embed = Mlp::load(w, "latent_embed", c.latent_embed_widths.len())?;
        let le = latent_embed.layers.last().map_or(0, |l| l.outputs);
        let decoder_context = decoder.layers[0].inputs.checked_sub(le).ok_or_else(|| {
            anyhow::anyhow!("decoder.mlp.0 takes fewer inputs than the latent embedding")
        })?;
        Ok(TokenGradModel {
            tokens,
            task_row,
            d: t.d_model,
            heads: t.heads,
            layers,
            prior: Mlp::load(w, "prior", c.prior_widths.len())?,
            latent_embed,
            decoder_context,
            tanh: c.output_activation == OutputActivation::Tanh,
            actions: c.action_size,
            decoder,
        })
    }

    /// Size of the task token.
    pub fn token_size(&self) -> usize {
        self.d
    }

    /// Action size.
    pub fn action_size(&self) -> usize {
        self.actions
    }

    /// The constant part of `context` (from `Bfm::context` with any task token in its row).
    pub fn prepare(&self, context: &BfmContext) -> Result<Prepared> {
        let (rows, t, d) = context.tokens.dims3()?;
        if t != self.tokens || d != self.d || context.task_row != Some(self.task_row) {
            bail!(
                "context of {t} tokens of {d} (task row {:?}) for a model of {} tokens of {} (task row {})",
                context.task_row,
                self.tokens,
                self.d,
                self.task_row
            );
        }
        let tokens: Vec<f32> = context.tokens.flatten_all()?.to_vec1()?;
        let bias: Vec<f32> = match &context.bias {
            Some(b) => b.flatten_all()?.to_vec1()?,
            None => vec![0.0; rows * t],
        };
        let dec_in: Vec<f32> = context.decoder_input.flatten_all()?.to_vec1()?;
        if dec_in.len() != rows * self.decoder_context {
            bail!(
                "decoder context of {} values per row, the decoder takes {}",
                dec_in.len() / rows.max(1),
                self.decoder_context
            );
        }
        let l0 = &self.layers[0];
        let mut qkv0 = vec![0.0; rows * t * 3 * d];
        qkv0.par_chunks_mut(CHUNK * t * 3 * d)
            .zip(tokens.par_chunks(CHUNK * t * d))
            .for_each(|(q, x)| q.copy_from_slice(&l0.in_proj.forward(x, x.len() / d)));
        let mut mix0 = vec![0.0; rows * t * d];
        let mut lse0 = vec![0.0; rows * t * self.heads];
        mix0.par_chunks_mut(t * d)
            .zip(lse0.par_chunks_mut(t * self.heads))
            .zip(qkv0.par_chunks(t * 3 * d).zip(bias.par_chunks(t)))
            .for_each(|((mix, lse), (qkv, b))| self.first_layer_constants(qkv, b, mix, lse));
        let dec0 = &self.decoder.layers[0];
        let width = dec0.outputs;
        let mut decoder0 = vec![0.0; rows * width];
        decoder0
            .par_chunks_mut(CHUNK * width)
            .zip(dec_in.par_chunks(CHUNK * self.decoder_context))
            .for_each(|(y, x)| {
                let m = y.len() / width;
                y.copy_from_slice(&bias_rows(&dec0.b, m));
                gemm_nt(
                    m,
                    self.decoder_context,
                    width,
                    x,
                    self.decoder_context,
                    &dec0.w,
                    dec0.inputs,
                    y,
                    width,
                    true,
                );
            });
        let part = PreparedPart {
            tokens,
            bias,
            qkv0,
            mix0,
            lse0,
            decoder0,
        };
        Ok(Prepared {
            rows,
            parts: vec![part],
            starts: vec![0],
        })
    }

    /// Action means `[rows.len(), actions]` for the samples `rows` of `prepared` with task tokens
    /// `token` (`[rows.len(), d]`), and the tape for [`TokenGradModel::backward`].
    pub fn forward(
        &self,
        prepared: &Prepared,
        rows: &[u32],
        token: &[f32],
    ) -> Result<(Vec<f32>, Tape)> {
        if token.len() != rows.len() * self.d {
            bail!(
                "{} task-token values for {} rows of {}",
                token.len(),
                rows.len(),
                self.d
            );
        }
        if let Some(r) = rows.iter().find(|r| **r as usize >= prepared.rows) {
            bail!("row {r} of a prepared batch of {}", prepared.rows);
        }
        let results: Vec<(Vec<f32>, ChunkTape)> = rows
            .par_chunks(CHUNK)
            .zip(token.par_chunks(CHUNK * self.d))
            .map(|(r, tok)| self.forward_chunk(prepared, r, tok))
            .collect();
        let mut mu = Vec::with_capacity(rows.len() * self.actions);
        let mut chunks = Vec::with_capacity(results.len());
        for (m, c) in results {
            mu.extend(m);
            chunks.push(c);
        }
        Ok((mu, Tape { chunks }))
    }

    /// The gradient of a loss with respect to the task tokens from its gradient `grad_mu` with
    /// respect to the action means of [`TokenGradModel::forward`] (same rows, same order).
    pub fn backward(&self, tape: &Tape, grad_mu: &[f32]) -> Result<Vec<f32>> {
        let rows: usize = tape.chunks.iter().map(|c| c.n).sum();
        if grad_mu.len() != rows * self.actions {
            bail!("{} action gradients for {rows} rows", grad_mu.len());
        }
        let parts: Vec<Vec<f32>> = tape
            .chunks
            .par_iter()
            .zip(grad_mu.par_chunks(CHUNK * self.actions))
            .map(|(c, g)| self.backward_chunk(c, g))
            .collect();
        Ok(parts.concat())
    }

    /// One sample's first-layer attention of every row over the rows other than the task row,
    /// which do not change while PPO learns: mixed values `mix` (`[T, d]`) and log-sum-exp of
    /// the scores `lse` (`[T, heads]`), from the sample's projections `qkv` (`[T, 3d]`).
    fn first_layer_constants(&self, qkv: &[f32], bias: &[f32], mix: &mut [f32], lse: &mut [f32]) {
        let (t, d, h) = (self.tokens, self.d, self.heads);
        let hd = d / h;
        let scale = 1.0 / (hd as f32).sqrt();
        let mut a = vec![0.0; t];
        for i in (0..t).filter(|i| *i != self.task_row) {
            for head in 0..h {
                let q = &qkv[i * 3 * d + head * hd..][..hd];
                let mut max = f32::NEG_INFINITY;
                for j in (0..t).filter(|j| *j != self.task_row) {
                    let k = &qkv[j * 3 * d + d + head * hd..][..hd];
                    a[j] = scale * dot(q, k) + bias[j];
                    max = max.max(a[j]);
                }
                let m = &mut mix[i * d + head * hd..][..hd];
                if max == f32::NEG_INFINITY {
                    lse[i * h + head] = f32::NEG_INFINITY;
                    continue;
                }
                let mut sum = 0.0;
                for j in (0..t).filter(|j| *j != self.task_row) {
                    let e = (a[j] - max).exp();
                    sum += e;
                    axpy(e, &qkv[j * 3 * d + 2 * d + head * hd..][..hd], m);
                }
                for v in m.iter_mut() {
                    *v /= sum;
                }
                lse[i * h + head] = max + sum.ln();
            }
        }
    }

    /// The first layer's attention outputs of the first `q_rows` rows of each sample, where
    /// only the task row differs from [`Prepared`]: a row other than the task row mixes its
    /// constant part `mix` and the task row's value with the weight `sigmoid(s - lse)` of the
    /// task row's score `s`; the task row attends over all rows. From every row's projections
    /// `qkv` (`[n * T, 3d]`, the task rows' own); returns the outputs `[n * q_rows, d]`, the
    /// weights on the task row `[n, q_rows, heads]` and the task row's weights `[n, heads, T]`
    /// (empty when `q_rows` leaves the task row out).
    #[allow(clippy::too_many_arguments)]
    #[inline(always)]
    fn first_layer_attention(
        &self,
        qkv: &[f32],
        mix: &[f32],
        lse: &[f32],
        bias: &[f32],
        n: usize,
        q_rows: usize,
    ) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
        let (t, d, h, tr) = (self.tokens, self.d, self.heads, self.task_row);
        let hd = d / h;
        let scale = 1.0 / (hd as f32).sqrt();
        let mut y = vec![0.0; n * q_rows * d];
        let mut weights = vec![0.0; n * q_rows * h];
        let task_rows = if tr < q_rows { n * h * t } else { 0 };
        let mut task_attn = vec![0.0; task_rows];
        for s in 0..n {
            let base = s * t * 3 * d;
            for head in 0..h {
                let k_task = &qkv[base + tr * 3 * d + d + head * hd..][..hd];
                let v_task = &qkv[base + tr * 3 * d + 2 * d + head * hd..][..hd];
                for i in (0..q_rows).filter(|i| *i != tr) {
                    let q = &qkv[base + i * 3 * d + head * hd..][..hd];
                    let z = scale * dot(q, k_task) + bias[s * t + tr] - lse[(s * t + i) * h + head];
                    let w = 1.0 / (1.0 + (-z).exp());
                    weights[(s * q_rows + i) * h + head] = w;
                    let c = &mix[(s * t + i) * d + head * hd..][..hd];
                    let yi = &mut y[(s * q_rows + i) * d + head * hd..][..hd];
                    for ((y, c), v) in yi.iter_mut().zip(c).zip(v_task) {
                        *y = c + w * (v - c);
                    }
                }
                if task_rows > 0 {
                    let sample = &qkv[base..base + t * 3 * d];
                    let a = &mut task_attn[(s * h + head) * t..][..t];
                    let yi = &mut y[(s * q_rows + tr) * d + head * hd..][..hd];
                    self.attend(sample, &bias[s * t..(s + 1) * t], tr, head, a, yi);
                }
            }
        }
        (y, weights, task_attn)
    }

    /// The gradient at the task rows' projections (`[n, 3d]`) from the gradient `g_y` at the
    /// outputs of [`TokenGradModel::first_layer_attention`].
    #[inline(always)]
    fn first_layer_attention_backward(
        &self,
        tape: &FirstLayerTape,
        g_y: &[f32],
        n: usize,
        q_rows: usize,
    ) -> Vec<f32> {
        let (t, d, h, tr) = (self.tokens, self.d, self.heads, self.task_row);
        let hd = d / h;
        let scale = 1.0 / (hd as f32).sqrt();
        let qkv = &tape.qkv;
        let mut g_task = vec![0.0; n * 3 * d];
        let mut g_a = vec![0.0; t];
        for s in 0..n {
            let base = s * t * 3 * d;
            for head in 0..h {
                let v_task = &qkv[base + tr * 3 * d + 2 * d + head * hd..][..hd];
                let (g_q, g_kv) = g_task[s * 3 * d..][..3 * d].split_at_mut(d);
                let (g_k, g_v) = g_kv.split_at_mut(d);
                let g_q = &mut g_q[head * hd..][..hd];
                let g_k = &mut g_k[head * hd..][..hd];
                let g_v = &mut g_v[head * hd..][..hd];
                for i in (0..q_rows).filter(|i| *i != tr) {
                    let w = tape.weights[(s * q_rows + i) * h + head];
                    let gy = &g_y[(s * q_rows + i) * d + head * hd..][..hd];
                    let c = &tape.mix[(s * t + i) * d + head * hd..][..hd];
                    let g_w: f32 = gy
                        .iter()
                        .zip(v_task)
                        .zip(c)
                        .map(|((g, v), c)| g * (v - c))
                        .sum();
                    axpy(w, gy, g_v);
                    let g_z = g_w * w * (1.0 - w) * scale;
                    axpy(g_z, &qkv[base + i * 3 * d + head * hd..][..hd], g_k);
                }
                if !tape.task_attn.is_empty() {
                    let a = &tape.task_attn[(s * h + head) * t..][..t];
                    let gy = &g_y[(s * q_rows + tr) * d + head * hd..][..hd];
                    let mut dotsum = 0.0;
                    for j in 0..t {
                        g_a[j] = dot(gy, &qkv[base + j * 3 * d + 2 * d + head * hd..][..hd]);
                        dotsum += a[j] * g_a[j];
                    }
                    let q = &qkv[base + tr * 3 * d + head * hd..][..hd];
                    for j in 0..t {
                        let g_s = a[j] * (g_a[j] - dotsum) * scale;
                        axpy(g_s, &qkv[base + j * 3 * d + d + head * hd..][..hd], g_q);
                        if j == tr {
                            axpy(g_s, q, g_k);
                            axpy(a[j], gy, g_v);
                        }
                    }
                }
            }
        }
        g_task
    }

    /// Attention of the first `q_rows` rows of each sample over all of its rows, from every
    /// row's projections `qkv` (`[n * T, 3d]`): the outputs `[n * q_rows, d]` and the weights
    /// `[n, heads, q_rows, T]`.
    #[inline(always)]
    fn projected_attention(
        &self,
        qkv: &[f32],
        bias: &[f32],
        n: usize,
        q_rows: usize,
    ) -> (Vec<f32>, Vec<f32>) {
        let (t, d, h) = (self.tokens, self.d, self.heads);
        let hd = d / h;
        let mut attn = vec![0.0; n * h * q_rows * t];
        let mut y = vec![0.0; n * q_rows * d];
        for s in 0..n {
            let sample = &qkv[s * t * 3 * d..(s + 1) * t * 3 * d];
            for head in 0..h {
                for i in 0..q_rows {
                    let a = &mut attn[((s * h + head) * q_rows + i) * t..][..t];
                    let yi = &mut y[(s * q_rows + i) * d + head * hd..][..hd];
                    self.attend(sample, &bias[s * t..(s + 1) * t], i, head, a, yi);
                }
            }
        }
        (y, attn)
    }

    /// Row `i`'s attention in `head` over one sample's rows, from the sample's projections
    /// `qkv` (`[T, 3d]`) and attention bias (`[T]`): the weights into `a` (`[T]`) and the
    /// weighted values added to `y` (`[hd]`).
    #[inline(always)]
    fn attend(
        &self,
        qkv: &[f32],
        bias: &[f32],
        i: usize,
        head: usize,
        a: &mut [f32],
        y: &mut [f32],
    ) {
        let d = self.d;
        let hd = d / self.heads;
        let scale = 1.0 / (hd as f32).sqrt();
        let q = &qkv[i * 3 * d + head * hd..][..hd];
        for (j, a) in a.iter_mut().enumerate() {
            *a = scale * dot(q, &qkv[j * 3 * d + d + head * hd..][..hd]) + bias[j];
        }
        softmax(a);
        for (j, a) in a.iter().enumerate() {
            axpy(*a, &qkv[j * 3 * d + 2 * d + head * hd..][..hd], y);
        }
    }

    fn forward_chunk(&self, p: &Prepared, rows: &[u32], token: &[f32]) -> (Vec<f32>, ChunkTape) {
        #[cfg(target_arch = "x86_64")]
        if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
            // SAFETY: the CPU has the features the function is compiled for.
            return unsafe { self.forward_chunk_avx2(p, rows, token) };
        }
        self.forward_chunk_body(p, rows, token)
    }

    /// [`TokenGradModel::forward_chunk`] compiled for AVX2 (the helpers it inlines too).
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn forward_chunk_avx2(
        &self,
        p: &Prepared,
        rows: &[u32],
        token: &[f32],
    ) -> (Vec<f32>, ChunkTape) {
        self.forward_chunk_body(p, rows, token)
    }

    #[inline(always)]
    fn forward_chunk_body(
        &self,
        p: &Prepared,
        rows: &[u32],
        token: &[f32],
    ) -> (Vec<f32>, ChunkTape) {
        let (n, t, d, h) = (rows.len(), self.tokens, self.d, self.heads);
        let mut bias = Vec::with_capacity(n * t);
        let mut x = Vec::with_capacity(n * t * d);
        let mut qkv = Vec::with_capacity(n * t * 3 * d);
        let mut mix = Vec::with_capacity(n * t * d);
        let mut lse = Vec::with_capacity(n * t * h);
        for (s, &r) in rows.iter().enumerate() {
            let (p, r) = p.locate(r as usize);
            bias.extend_from_slice(&p.bias[r * t..(r + 1) * t]);
            x.extend_from_slice(&p.tokens[r * t * d..(r + 1) * t * d]);
            let tr = (s * t + self.task_row) * d;
            x[tr..tr + d].copy_from_slice(&token[s * d..(s + 1) * d]);
            qkv.extend_from_slice(&p.qkv0[r * t * 3 * d..(r + 1) * t * 3 * d]);
            mix.extend_from_slice(&p.mix0[r * t * d..(r + 1) * t * d]);
            lse.extend_from_slice(&p.lse0[r * t * h..(r + 1) * t * h]);
        }
        // The task rows' projections in the first layer.
        let l0 = &self.layers[0];
        let task_qkv = l0.in_proj.forward(token, n);
        for s in 0..n {
            let at = (s * t + self.task_row) * 3 * d;
            qkv[at..at + 3 * d].copy_from_slice(&task_qkv[s * 3 * d..(s + 1) * 3 * d]);
        }
        let last = self.layers.len() - 1;
        let mut tapes = Vec::with_capacity(self.layers.len());
        for (l, layer) in self.layers.iter().enumerate() {
            // Only the state row leaves the last layer.
            let q_rows = if l == last { 1 } else { t };
            let (y, mut attention) = if l == last && l > 0 {
                let (y, qk, attn) = layer.state_row_attention(&x, &bias, (n, t, h));
                let input = Vec::new(); // the layer's input, moved in below
                (y, AttentionTape::StateRow { input, qk, attn })
            } else if l == 0 {
                let (y, weights, task_attn) =
                    self.first_layer_attention(&qkv, &mix, &lse, &bias, n, q_rows);
                let tape = FirstLayerTape {
                    qkv: std::mem::take(&mut qkv),
                    mix: std::mem::take(&mut mix),
                    weights,
                    task_attn,
                };
                (y, AttentionTape::First(tape))
            } else {
                qkv = layer.in_proj.forward(&x, n * t);
                let (y, attn) = self.projected_attention(&qkv, &bias, n, q_rows);
                let qkv = std::mem::take(&mut qkv);
                (y, AttentionTape::Projected { qkv, attn })
            };
            let mut u = layer.out_proj.forward(&y, n * q_rows);
            for s in 0..n {
                for i in 0..q_rows {
                    let src = &x[(s * t + i) * d..][..d];
                    for (u, x) in u[(s * q_rows + i) * d..][..d].iter_mut().zip(src) {
                        *u += x;
                    }
                }
            }
            let norm1 = layer.norm1.forward(&mut u);
            let mut hidden = layer.ff0.forward(&u, n * q_rows);
            relu(&mut hidden);
            let mut z = layer.ff1.forward(&hidden, n * q_rows);
            for (z, u) in z.iter_mut().zip(&u) {
                *z += u;
            }
            let norm2 = layer.norm2.forward(&mut z);
            let input = std::mem::replace(&mut x, z);
            if let AttentionTape::StateRow { input: kept, .. } = &mut attention {
                *kept = input;
            }
            tapes.push(LayerTape {
                attention,
                norm1,
                hidden,
                norm2,
            });
        }
        // `x` is now the state row per sample `[n, d]`.
        let prior = self.prior.forward(&x, n);
        let latent_embed = self
            .latent_embed
            .forward(prior.last().expect("prior has layers"), n);
        let le = latent_embed.last().expect("latent embedding has layers");
        let dec0 = &self.decoder.layers[0];
        let width = dec0.outputs;
        let mut first = Vec::with_capacity(n * width);
        for &r in rows {
            let (p, r) = p.locate(r as usize);
            first.extend_from_slice(&p.decoder0[r * width..(r + 1) * width]);
        }
        let le_size = dec0.inputs - self.decoder_context;
        gemm_nt(
            n,
            le_size,
            width,
            le,
            le_size,
            &dec0.w[self.decoder_context..],
            dec0.inputs,
            &mut first,
            width,
            true,
        );
        let mut decoder = Vec::with_capacity(self.decoder.layers.len());
        if self.decoder.layers.len() > 1 {
            relu(&mut first);
        }
        decoder.push(first);
        for (i, l) in self.decoder.layers.iter().enumerate().skip(1) {
            let mut y = l.forward(decoder.last().expect("first layer"), n);
            if i + 1 < self.decoder.layers.len() {
                relu(&mut y);
            }
            decoder.push(y);
        }
        let mut mu = decoder.last().expect("decoder output").clone();
        if self.tanh {
            for v in &mut mu {
                *v = v.tanh();
            }
        }
        (
            mu,
            ChunkTape {
                n,
                layers: tapes,
                prior,
                latent_embed,
                decoder,
            },
        )
    }

    fn backward_chunk(&self, tape: &ChunkTape, grad_mu: &[f32]) -> Vec<f32> {
        #[cfg(target_arch = "x86_64")]
        if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
            // SAFETY: the CPU has the features the function is compiled for.
            return unsafe { self.backward_chunk_avx2(tape, grad_mu) };
        }
        self.backward_chunk_body(tape, grad_mu)
    }

    /// [`TokenGradModel::backward_chunk`] compiled for AVX2 (the helpers it inlines too).
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn backward_chunk_avx2(&self, tape: &ChunkTape, grad_mu: &[f32]) -> Vec<f32> {
        self.backward_chunk_body(tape, grad_mu)
    }

    #[inline(always)]
    fn backward_chunk_body(&self, tape: &ChunkTape, grad_mu: &[f32]) -> Vec<f32> {
        let (n, t, d) = (tape.n, self.tokens, self.d);
        let (h, hd) = (self.heads, d / self.heads);
        let scale = 1.0 / (hd as f32).sqrt();
        let mut g = grad_mu.to_vec();
        if self.tanh {
            let raw = tape.decoder.last().expect("decoder output");
            for (g, r) in g.iter_mut().zip(raw) {
                let th = r.tanh();
                *g *= 1.0 - th * th;
            }
        }
        // Decoder down to its first layer's pre-activation, then to the latent embedding.
        let g = self.decoder.backward_from(&tape.decoder, g, n);
        let dec0 = &self.decoder.layers[0];
        let le_size = dec0.inputs - self.decoder_context;
        let mut g_le = vec![0.0; n * le_size];
        gemm_nn(
            n,
            dec0.outputs,
            le_size,
            &g,
            dec0.outputs,
            &dec0.w[self.decoder_context..],
            dec0.inputs,
            &mut g_le,
            le_size,
            false,
        );
        let g_latent = self.mlp_input_grad(&self.latent_embed, &tape.latent_embed, g_le, n);
        let mut g_x = self.mlp_input_grad(&self.prior, &tape.prior, g_latent, n);
        // Transformer layers, last to first; `g_x` is the gradient at the layer's output rows.
        let last = self.layers.len() - 1;
        for l in (0..self.layers.len()).rev() {
            let layer = &self.layers[l];
            let lt = &tape.layers[l];
            let q_rows = if l == last { 1 } else { t };
            layer.norm2.backward(&mut g_x, &lt.norm2.0, &lt.norm2.1);
            let mut g_hidden = layer.ff1.backward(&g_x, n * q_rows);
            relu_backward(&mut g_hidden, &lt.hidden);
            gemm_nn(
                n * q_rows,
                layer.ff0.outputs,
                d,
                &g_hidden,
                layer.ff0.outputs,
                &layer.ff0.w,
                d,
                &mut g_x,
                d,
                true,
            );
            layer.norm1.backward(&mut g_x, &lt.norm1.0, &lt.norm1.1);
            // `g_x` is now the gradient at the attention's residual input (the query rows) and
            // at the attention output.
            let g_y = layer.out_proj.backward(&g_x, n * q_rows);
            let (qkv, attn) = match &lt.attention {
                AttentionTape::StateRow { input, qk, attn } => {
                    g_x =
                        layer.state_row_attention_backward(input, qk, attn, &g_y, &g_x, (n, t, h));
                    continue;
                }
                AttentionTape::First(first) => {
                    // Only the task rows' input gradient is wanted: residual (when the task row
                    // is a query row) plus the projections.
                    let g_task = self.first_layer_attention_backward(first, &g_y, n, q_rows);
                    let mut g_token = vec![0.0; n * d];
                    if self.task_row < q_rows {
                        for s in 0..n {
                            let at = (s * q_rows + self.task_row) * d;
                            g_token[s * d..(s + 1) * d].copy_from_slice(&g_x[at..at + d]);
                        }
                    }
                    let w = &layer.in_proj.w;
                    gemm_nn(n, 3 * d, d, &g_task, 3 * d, w, d, &mut g_token, d, true);
                    return g_token;
                }
                AttentionTape::Projected { qkv, attn } => (qkv, attn),
            };
            let mut g_qkv = vec![0.0; n * t * 3 * d];
            let mut ga = vec![0.0; t];
            for s in 0..n {
                let base = s * t * 3 * d;
                for head in 0..h {
                    for i in 0..q_rows {
                        let a = &attn[((s * h + head) * q_rows + i) * t..][..t];
                        let gy = &g_y[(s * q_rows + i) * d + head * hd..][..hd];
                        let mut dotsum = 0.0;
                        for j in 0..t {
                            let v = &qkv[base + j * 3 * d + 2 * d + head * hd..][..hd];
                            ga[j] = dot(gy, v);
                            dotsum += ga[j] * a[j];
                        }
                        let q = &qkv[base + i * 3 * d + head * hd..][..hd];
                        for j in 0..t {
                            let gs = a[j] * (ga[j] - dotsum) * scale;
                            let k = &qkv[base + j * 3 * d + d + head * hd..][..hd];
                            axpy(gs, k, &mut g_qkv[base + i * 3 * d + head * hd..][..hd]);
                            axpy(gs, q, &mut g_qkv[base + j * 3 * d + d + head * hd..][..hd]);
                            axpy(
                                a[j],
                                gy,
                                &mut g_qkv[base + j * 3 * d + 2 * d + head * hd..][..hd],
                            );
                        }
                    }
                }
            }
            let mut g_in = layer.in_proj.backward(&g_qkv, n * t);
            for s in 0..n {
                for i in 0..q_rows {
                    let src = &g_x[(s * q_rows + i) * d..][..d];
                    for (g, v) in g_in[(s * t + i) * d..][..d].iter_mut().zip(src) {
                        *g += v;
                    }
                }
            }
            g_x = g_in;
        }
        unreachable!("the first layer returns")
    }

    #[inline(always)]
    fn mlp_input_grad(&self, mlp: &Mlp, outs: &[Vec<f32>], g: Vec<f32>, n: usize) -> Vec<f32> {
        let g = mlp.backward_from(outs, g, n);
        mlp.layers[0].backward(&g, n)
    }
}

/// Softmax of the scores `a` in place (minus their maximum first).
#[inline(always)]
fn softmax(a: &mut [f32]) {
    let max = a.iter().fold(f32::NEG_INFINITY, |m, v| m.max(*v));
    let mut sum = 0.0;
    for v in a.iter_mut() {
        *v = (*v - max).exp();
        sum += *v;
    }
    for v in a.iter_mut() {
        *v /= sum;
    }
}

/// Dot product with eight independent accumulators (a plain f32 sum is not vectorised: its
/// order is fixed).
#[inline(always)]
fn dot(a: &[f32], b: &[f32]) -> f32 {
    let n = a.len().min(b.len());
    let mut acc = [0f32; 8];
    let (ac, bc) = (a[..n].chunks_exact(8), b[..n].chunks_exact(8));
    let tail: f32 = ac
        .remainder()
        .iter()
        .zip(bc.remainder())
        .map(|(x, y)| x * y)
        .sum();
    for (x, y) in ac.zip(bc) {
        for k in 0..8 {
            acc[k] += x[k] * y[k];
        }
    }
    acc.iter().sum::<f32>() + tail
}

#[inline(always)]
fn axpy(alpha: f32, x: &[f32], y: &mut [f32]) {
    for (y, x) in y.iter_mut().zip(x) {
        *y += alpha * x;
    }
}

#[cfg(test)]
mod tests {
    use candle_core::{Device, Tensor, Var};
    use tasktokens_model::{Bfm, BfmInputs};
    use tasktokens_runtime::config::{BfmConfig, OutputActivation, TokenKind};
    use tasktokens_runtime::format::Weight;
    use tasktokens_runtime::BfmFile;

    use super::TokenGradModel;
    use crate::ppo::rng::SplitMix;

    fn normal(rng: &mut SplitMix, n: usize, scale: f32) -> Vec<f32> {
        (0..n).map(|_| rng.normal() * scale).collect()
    }

    /// A random model whose layer norms and normalisers are not the identity.
    fn model(layers: usize, tanh: bool, seed: u64) -> BfmFile {
        let mut c = BfmConfig::compact_smpl();
        c.transformer.layers = layers;
        if tanh {
            c.output_activation = OutputActivation::Tanh;
        }
        let mut f = BfmFile::random(c.clone(), seed).unwrap();
        let mut rng = SplitMix::new(seed + 1);
        let names: Vec<(String, Vec<usize>)> = f
            .weights
            .iter()
            .filter(|(n, w)| n.contains("norm") && w.values().is_some())
            .map(|(n, w)| (n.to_string(), w.shape.clone()))
            .collect();
        for (name, shape) in names {
            let n: usize = shape.iter().product();
            let v: Vec<f32> = (0..n)
                .map(|_| match () {
                    _ if name.ends_with("var") || name.ends_with("weight") => rng.uniform(0.5, 1.5),
                    _ => rng.uniform(-0.3, 0.3),
                })
                .collect();
            f.weights.insert(name, Weight::f32(shape, v));
        }
        BfmFile::new(c, f.weights).unwrap()
    }

    /// Random inputs for `b` rows with a prompt partly masked, the task token given separately.
    fn inputs(c: &BfmConfig, b: usize, rng: &mut SplitMix) -> (BfmInputs, Vec<f32>) {
        let dev = Device::Cpu;
        let t = |v: Vec<f32>, shape: &[usize]| Tensor::from_vec(v, shape, &dev).unwrap();
        let mut inputs = BfmInputs::new(t(
            normal(rng, b * c.self_obs_size(), 1.0),
            &[b, c.self_obs_size()],
        ));
        for kind in [
            TokenKind::History,
            TokenKind::TargetPose,
            TokenKind::Terrain,
        ] {
            let s = c.token(kind).unwrap();
            let values = t(
                normal(rng, b * s.count * s.input_size, 1.0),
                &[b, s.count, s.input_size],
            );
            let visible = s.maskable.then(|| {
                let v: Vec<f32> = (0..b * s.count)
                    .map(|_| (rng.uniform(0.0, 1.0) < 0.6) as u8 as f32)
                    .collect();
                t(v, &[b, s.count])
            });
            inputs = inputs.with(kind, values, visible);
        }
        let token = normal(rng, b * c.transformer.d_model, 1.0);
        (inputs, token)
    }

    fn max_diff(a: &[f32], b: &[f32]) -> f32 {
        assert_eq!(a.len(), b.len());
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f32::max)
    }

    /// Means and task-token gradients of `loss = sum(mu * weights)` agree with candle's autograd
    /// for a random subset of the rows in a shuffled order.
    fn agrees_with_autograd(layers: usize, tanh: bool) {
        let file = model(layers, tanh, 7 + layers as u64);
        let c = &file.config;
        let d = c.transformer.d_model;
        let bfm = Bfm::new(&file, &Device::Cpu, false).unwrap();
        let mut rng = SplitMix::new(3);
        let b = 45;
        let (inputs, token) = inputs(c, b, &mut rng);
        let var = Var::from_vec(token.clone(), (b, 1, d), &Device::Cpu).unwrap();
        let full = inputs
            .clone()
            .with(TokenKind::Task, var.as_tensor().clone(), None);
        let mu = bfm.forward(&full).unwrap().mu;
        let a = c.action_size;
        let weights = normal(&mut rng, b * a, 1.0);
        let w = Tensor::from_vec(weights.clone(), (b, a), &Device::Cpu).unwrap();
        let grads = (&mu * &w).unwrap().sum_all().unwrap().backward().unwrap();
        let want_grad: Vec<f32> = grads
            .get(&var)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let want_mu: Vec<f32> = mu.flatten_all().unwrap().to_vec1().unwrap();

        let placeholder = Tensor::zeros((b, 1, d), candle_core::DType::F32, &Device::Cpu).unwrap();
        let ctx = bfm
            .context(&inputs.with(TokenKind::Task, placeholder, None))
            .unwrap();
        let (_, t, _) = ctx.tokens.dims3().unwrap();
        let m = TokenGradModel::new(&file, t, ctx.task_row.unwrap()).unwrap();
        let prepared = m.prepare(&ctx).unwrap();
        let rows: Vec<u32> = (0..40u32).map(|i| (i * 17 + 5) % b as u32).collect();
        let pick = |v: &[f32], n: usize| -> Vec<f32> {
            rows.iter()
                .flat_map(|r| v[*r as usize * n..][..n].to_vec())
                .collect()
        };
        let (got_mu, tape) = m.forward(&prepared, &rows, &pick(&token, d)).unwrap();
        let got_grad = m.backward(&tape, &pick(&weights, a)).unwrap();
        let dm = max_diff(&got_mu, &pick(&want_mu, a));
        let want_g = pick(&want_grad, d);
        let scale = want_g.iter().fold(0.0f32, |m, v| m.max(v.abs()));
        let dg = max_diff(&got_grad, &want_g);
        assert!(dm < 1e-4, "{layers} layers: action means differ by {dm}");
        eprintln!("{layers} layers: mean diff {dm:.2e}, gradient diff {dg:.2e} of max {scale:.2e}");
        assert!(scale > 1e-5, "gradient vanishes ({scale})");
        assert!(
            dg < 1e-3 * scale,
            "{layers} layers: token gradients differ by {dg} (max {scale})"
        );
    }

    #[test]
    fn hand_written_pass_agrees_with_autograd_two_layers() {
        agrees_with_autograd(2, false);
    }

    #[test]
    fn hand_written_pass_agrees_with_autograd_one_layer_tanh() {
        agrees_with_autograd(1, true);
    }

    #[test]
    fn hand_written_pass_agrees_with_autograd_three_layers() {
        agrees_with_autograd(3, false);
    }

    /// Batches prepared apart and put together give the means and gradients of one batch.
    #[test]
    fn concatenated_batches_act_as_one() {
        let file = model(2, false, 5);
        let c = &file.config;
        let d = c.transformer.d_model;
        let bfm = Bfm::new(&file, &Device::Cpu, false).unwrap();
        let mut rng = SplitMix::new(11);
        let b = 30;
        let (inputs, token) = inputs(c, b, &mut rng);
        let placeholder = Tensor::zeros((b, 1, d), candle_core::DType::F32, &Device::Cpu).unwrap();
        let ctx = bfm
            .context(&inputs.with(TokenKind::Task, placeholder, None))
            .unwrap();
        let (_, t, _) = ctx.tokens.dims3().unwrap();
        let m = TokenGradModel::new(&file, t, ctx.task_row.unwrap()).unwrap();
        let part = |start: usize, len: usize| {
            let narrow = |x: &Tensor| x.narrow(0, start, len).unwrap();
            let sub = tasktokens_model::BfmContext {
                tokens: narrow(&ctx.tokens),
                bias: ctx.bias.as_ref().map(narrow),
                decoder_input: narrow(&ctx.decoder_input),
                task_row: ctx.task_row,
            };
            m.prepare(&sub).unwrap()
        };
        let whole = m.prepare(&ctx).unwrap();
        let joined = super::Prepared::concat(vec![part(0, 7), part(7, 0), part(7, 23)]).unwrap();
        assert_eq!(joined.rows(), b);
        let rows: Vec<u32> = (0..b as u32).rev().collect();
        let tok: Vec<f32> = rows
            .iter()
            .flat_map(|r| token[*r as usize * d..][..d].to_vec())
            .collect();
        let (mu_a, tape_a) = m.forward(&whole, &rows, &tok).unwrap();
        let (mu_b, tape_b) = m.forward(&joined, &rows, &tok).unwrap();
        assert_eq!(mu_a, mu_b);
        let g = normal(&mut rng, mu_a.len(), 1.0);
        assert_eq!(
            m.backward(&tape_a, &g).unwrap(),
            m.backward(&tape_b, &g).unwrap()
        );
        let err = m
            .forward(&joined, &[30], &tok[..d])
            .err()
            .unwrap()
            .to_string();
        assert!(err.contains("row 30 of a prepared batch of 30"), "{err}");
    }

    #[test]
    fn mismatched_context_is_refused_with_the_shapes() {
        let file = model(2, false, 1);
        let err = TokenGradModel::new(&file, 18, 0).err().unwrap().to_string();
        assert!(
            err.contains("task token must follow the state token"),
            "{err}"
        );
    }
}
