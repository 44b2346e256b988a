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
use tasktokens_runtime::format::schema::{self, Module};
use tasktokens_runtime::format::Weights;
use tasktokens_runtime::BfmFile;

use super::dense::{axpy, dot, gemm_nn, gemm_nt, softmax};

mod attention;
mod layers;
mod tape;
#[cfg(test)]
pub(crate) mod tests;

use layers::*;
use tape::*;
pub use tape::{Prepared, Tape};

/// Samples per parallel work item.
const CHUNK: usize = 32;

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
                let names = schema::trunk_layer(l);
                Ok(EncoderLayer {
                    in_proj: load_linear(w, &names.in_proj)?,
                    out_proj: load_linear(w, &names.out_proj)?,
                    ff0: load_linear(w, &names.ff0)?,
                    ff1: load_linear(w, &names.ff1)?,
                    norm1: load_norm(w, &names.norm1, t.layer_norm_eps)?,
                    norm2: load_norm(w, &names.norm2, t.layer_norm_eps)?,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        if c.prior_widths.is_empty() || c.latent_embed_widths.is_empty() {
            bail!("the prior and the latent embedding need at least one layer each");
        }
        let decoder = Mlp::load(w, Module::Decoder, c.decoder_widths.len() + 1)?;
        let latent_embed = Mlp::load(w, Module::LatentEmbed, c.latent_embed_widths.len())?;
        let le = latent_embed.layers.last().map_or(0, |l| l.outputs);
        let decoder_context = decoder.layers[0].inputs.checked_sub(le).ok_or_else(|| {
            anyhow::anyhow!(
                "{} takes fewer inputs than the latent embedding",
                Module::Decoder.mlp_layer(0).prefix
            )
        })?;
        Ok(TokenGradModel {
            tokens,
            task_row,
            d: t.d_model,
            heads: t.heads,
            layers,
            prior: Mlp::load(w, Module::Prior, c.prior_widths.len())?,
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
            layer
                .norm2
                .backward(&mut g_x, &lt.norm2.0, &lt.norm2.1, None);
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
            layer
                .norm1
                .backward(&mut g_x, &lt.norm1.0, &lt.norm1.1, None);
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
