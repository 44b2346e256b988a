//! The whole BFM, from its observation fields to the action mean, with a hand-written backward
//! pass to every trainable weight: what distillation (`pretrain distill`) and the fine-tune
//! baseline (`train --method fine-tune`, with the task token's gradient for its encoder) train,
//! without candle's graph.
//!
//! It computes what `tasktokens_model::Bfm::forward` computes (the same token MLPs, running
//! normalisation, visibility masks, post-norm transformer layers, prior, latent embedding and
//! decoder; tests against candle's autograd in `tests`), with two shortcuts that change no
//! value: the last transformer layer computes only the state row, the one row that reaches the
//! action, and the first layer of an MLP that reads observations gets no input gradient. One
//! difference: the attention's key bias gets its exact gradient, zero, where autograd leaves
//! rounding noise. Samples go in chunks of [`CHUNK`] over rayon's threads, each thread summing
//! its chunks' gradients.

use std::collections::HashMap;

use anyhow::{bail, Context, Result};
use candle_core::backprop::GradStore;
use candle_core::{Tensor, Var};
use rayon::prelude::*;
use tasktokens_runtime::config::{OutputActivation, TokenKind};
use tasktokens_runtime::format::schema::{self, Module};
use tasktokens_runtime::BfmFile;

use super::dense::{
    add_gradients, axpy, dot, gemm_tn, mlp_forward, relu, relu_backward, softmax, LayerNorm, Linear,
};
use super::policy::BfmFields;

#[cfg(test)]
mod tests;

/// Samples per parallel work item.
pub const CHUNK: usize = 32;

/// A trainable linear layer: its weight's gradient is at `slot` of the gradient list, its
/// bias's at `slot + 1`.
struct Trained {
    lin: Linear,
    slot: usize,
}

impl AsRef<Linear> for Trained {
    fn as_ref(&self) -> &Linear {
        &self.lin
    }
}

impl Trained {
    fn forward(&self, x: &[f32], m: usize) -> Vec<f32> {
        self.lin.forward(x, m)
    }

    /// Adds the weight and bias gradients of output gradient `g` (`[m, out]`) at input `x` to
    /// `grads`; returns the input gradient where `input_grad`.
    fn backward(
        &self,
        x: &[f32],
        g: &[f32],
        m: usize,
        grads: &mut [Vec<f32>],
        input_grad: bool,
    ) -> Option<Vec<f32>> {
        let (inputs, outputs) = (self.lin.inputs, self.lin.outputs);
        gemm_tn((m, outputs, inputs), g, x, &mut grads[self.slot], true);
        let gb = &mut grads[self.slot + 1];
        for row in g.chunks_exact(outputs) {
            for (b, v) in gb.iter_mut().zip(row) {
                *b += v;
            }
        }
        input_grad.then(|| self.lin.backward(g, m))
    }
}

/// Adds an MLP's weight gradients from its output gradient `g`, given its input `x` and the
/// outputs of [`mlp_forward`]; returns its input gradient where `input_grad`.
fn mlp_backward(
    layers: &[Trained],
    x: &[f32],
    outs: &[Vec<f32>],
    mut g: Vec<f32>,
    m: usize,
    grads: &mut [Vec<f32>],
    input_grad: bool,
) -> Option<Vec<f32>> {
    for i in (0..layers.len()).rev() {
        let input = if i == 0 { x } else { &outs[i - 1] };
        let gx = layers[i].backward(input, &g, m, grads, i > 0 || input_grad);
        match gx {
            Some(mut gx) if i > 0 => {
                relu_backward(&mut gx, input);
                g = gx;
            }
            gx => return gx,
        }
    }
    unreachable!("an MLP has at least one layer")
}

/// A trainable LayerNorm: gain at `slot`, shift at `slot + 1`.
struct Norm {
    ln: LayerNorm,
    slot: usize,
}

impl Norm {
    fn forward(&self, u: &mut [f32]) -> (Vec<f32>, Vec<f32>) {
        self.ln.forward(u)
    }

    /// Adds the gain and shift gradients and turns the output gradient `g` into the input's.
    fn backward(&self, g: &mut [f32], normed: &[f32], rstd: &[f32], grads: &mut [Vec<f32>]) {
        let (gamma, beta) = grads[self.slot..].split_at_mut(1);
        let params = Some((gamma[0].as_mut_slice(), beta[0].as_mut_slice()));
        self.ln.backward(g, normed, rstd, params);
    }
}

/// Frozen running-statistics normalisation `clamp((x - mean) / sqrt(var + eps))`, as the
/// candle model and the engine compute it.
struct RunningNorm {
    mean: Vec<f32>,
    std: Vec<f32>,
    clamp: Option<f32>,
}

impl RunningNorm {
    fn load(file: &BfmFile, module: Module) -> Result<Self> {
        let stats = module.stats();
        let mean = file.weights.values(&stats.mean)?.to_vec();
        let std = file
            .weights
            .values(&stats.var)?
            .iter()
            .map(|v| (v + file.config.norm_eps).sqrt())
            .collect();
        Ok(RunningNorm {
            mean,
            std,
            clamp: file.config.obs_clamp,
        })
    }

    fn apply(&self, x: &[f32]) -> Vec<f32> {
        let n = self.mean.len();
        x.chunks_exact(n)
            .flat_map(|row| {
                row.iter()
                    .zip(&self.mean)
                    .zip(&self.std)
                    .map(|((x, m), s)| {
                        let y = (x - m) / s;
                        self.clamp.map_or(y, |c| y.clamp(-c, c))
                    })
            })
            .collect()
    }
}

/// One token group fed by the environment: where its values (and visibility) are, its rows in
/// the sequence and its embedding.
struct Group {
    count: usize,
    input_size: usize,
    field: usize,
    visible: Option<usize>,
    row: usize,
    norm: Option<RunningNorm>,
    mlp: Vec<Trained>,
}

/// One post-norm transformer layer.
struct TrunkLayer {
    in_proj: Trained,
    out_proj: Trained,
    ff0: Trained,
    ff1: Trained,
    norm1: Norm,
    norm2: Norm,
}

/// What a layer's forward pass keeps for the backward pass (`q` query rows per sample: all of
/// them, or the state row alone in the last layer).
struct LayerTape {
    input: Vec<f32>,
    qkv: Vec<f32>,
    /// Attention weights `[n, heads, q, T]`.
    attn: Vec<f32>,
    /// The heads' mixed values `[n * q, d]`.
    mixed: Vec<f32>,
    norm1: (Vec<f32>, Vec<f32>),
    after_norm1: Vec<f32>,
    hidden: Vec<f32>,
    norm2: (Vec<f32>, Vec<f32>),
}

/// The BFM with every weight trainable, differentiable by hand: built from the current values
/// of the candle model's variables ([`WeightGradModel::new`]) once per minibatch.
pub struct WeightGradModel {
    vars: Vec<Var>,
    sizes: Vec<usize>,
    self_obs: usize,
    /// The terrain field and its size per sample, where the decoder reads it.
    terrain: Option<(usize, usize)>,
    groups: Vec<Group>,
    /// The task token's row, where the model takes one ([`WeightGradModel::with_task_token`]).
    task_row: Option<usize>,
    tokens: usize,
    d: usize,
    heads: usize,
    layers: Vec<TrunkLayer>,
    prior: Vec<Trained>,
    latent_embed: Vec<Trained>,
    decoder_norm: RunningNorm,
    decoder: Vec<Trained>,
    tanh: bool,
    actions: usize,
}

/// Reads trainable tensors from variables by name, giving each its gradient slot.
struct Loader<'a> {
    by_name: HashMap<&'a str, &'a Var>,
    used: Vec<Var>,
}

impl Loader<'_> {
    fn take(&mut self, name: &str) -> Result<(Vec<f32>, usize)> {
        let var = self
            .by_name
            .remove(name)
            .with_context(|| format!("no trainable variable `{name}`"))?;
        let values = var.as_tensor().flatten_all()?.to_vec1::<f32>()?;
        self.used.push(var.clone());
        Ok((values, self.used.len() - 1))
    }

    fn linear(&mut self, names: &schema::WeightBias) -> Result<Trained> {
        let (w, slot) = self.take(&names.weight())?;
        let (b, _) = self.take(&names.bias())?;
        Ok(Trained {
            lin: Linear::new(&names.prefix, w, b)?,
            slot,
        })
    }

    fn mlp(&mut self, module: Module, layers: usize) -> Result<Vec<Trained>> {
        if layers == 0 {
            bail!("{module:?} has no layers");
        }
        (0..layers)
            .map(|i| self.linear(&module.mlp_layer(i)))
            .collect()
    }

    /// Drops `module`'s MLP variables (they get no gradient).
    fn skip(&mut self, module: Module, layers: usize) {
        for i in 0..layers {
            let names = module.mlp_layer(i);
            self.by_name.remove(names.weight().as_str());
            self.by_name.remove(names.bias().as_str());
        }
    }

    fn norm(&mut self, names: &schema::WeightBias, eps: f64) -> Result<Norm> {
        let (gamma, slot) = self.take(&names.weight())?;
        let (beta, _) = self.take(&names.bias())?;
        Ok(Norm {
            ln: LayerNorm {
                gamma,
                beta,
                eps: eps as f32,
            },
            slot,
        })
    }
}

impl WeightGradModel {
    /// The model of `file` (its configuration and normalisation statistics) at the current
    /// values of `vars` (`Bfm::vars` of a trainable candle model of the same file), fed by the
    /// observation `fields`.
    pub fn new(file: &BfmFile, vars: &[(String, Var)], fields: &BfmFields) -> Result<Self> {
        Self::build(file, vars, fields, false)
    }

    /// [`WeightGradModel::new`] with a task token (a Task Tokens encoder's output, given to
    /// [`WeightGradModel::forward_with_tape`], its gradient from
    /// [`WeightGradModel::backward`]): the fine-tune baseline.
    pub fn with_task_token(
        file: &BfmFile,
        vars: &[(String, Var)],
        fields: &BfmFields,
    ) -> Result<Self> {
        Self::build(file, vars, fields, true)
    }

    fn build(
        file: &BfmFile,
        vars: &[(String, Var)],
        fields: &BfmFields,
        with_task: bool,
    ) -> Result<Self> {
        let c = &file.config;
        let t = &c.transformer;
        if t.layers == 0 || t.heads == 0 || !t.d_model.is_multiple_of(t.heads) {
            bail!(
                "unsupported transformer: {} layers, {} heads of d_model {}",
                t.layers,
                t.heads,
                t.d_model
            );
        }
        let mut load = Loader {
            by_name: vars.iter().map(|(n, v)| (n.as_str(), v)).collect(),
            used: Vec::new(),
        };
        let mut groups = Vec::new();
        let mut terrain = None;
        let mut task_row = None;
        let mut rows = 0;
        for spec in &c.tokens {
            let (field, visible) = match spec.kind {
                TokenKind::Task => {
                    if with_task {
                        task_row = Some(rows);
                        rows += spec.count;
                    }
                    continue;
                }
                TokenKind::State => (fields.self_obs(), None),
                kind => match fields.groups().iter().find(|(k, _, _)| *k == kind) {
                    Some((_, f, v)) => (*f, *v),
                    None => {
                        // A group the fields do not feed is left out of the sequence: its
                        // weights get no gradient, as under candle's autograd.
                        load.skip(Module::Token(kind), spec.widths.len());
                        continue;
                    }
                },
            };
            if visible.is_some() && !spec.maskable {
                bail!(
                    "`{}_visible`: this token can never be masked",
                    spec.kind.as_str()
                );
            }
            if spec.kind == TokenKind::Terrain && c.decoder_uses_terrain {
                terrain = Some((field, spec.count * spec.input_size));
            }
            if groups.is_empty() && spec.kind != TokenKind::State {
                bail!("the BFM's first token group must be the state");
            }
            let module = Module::Token(spec.kind);
            groups.push(Group {
                count: spec.count,
                input_size: spec.input_size,
                field,
                visible,
                row: rows,
                norm: if spec.normalized {
                    Some(RunningNorm::load(file, module)?)
                } else {
                    None
                },
                mlp: load.mlp(module, spec.widths.len())?,
            });
            rows += spec.count;
        }
        if with_task && task_row.is_none() {
            bail!("the BFM has no task token");
        }
        let layers = (0..t.layers)
            .map(|l| {
                let names = schema::trunk_layer(l);
                Ok(TrunkLayer {
                    in_proj: load.linear(&names.in_proj)?,
                    out_proj: load.linear(&names.out_proj)?,
                    ff0: load.linear(&names.ff0)?,
                    ff1: load.linear(&names.ff1)?,
                    norm1: load.norm(&names.norm1, t.layer_norm_eps)?,
                    norm2: load.norm(&names.norm2, t.layer_norm_eps)?,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        let prior = load.mlp(Module::Prior, c.prior_widths.len())?;
        let latent_embed = load.mlp(Module::LatentEmbed, c.latent_embed_widths.len())?;
        let decoder = load.mlp(Module::Decoder, c.decoder_widths.len() + 1)?;
        if let Some(name) = load.by_name.keys().next() {
            bail!("trainable variable `{name}` is not part of the BFM's forward pass");
        }
        let sizes = load.used.iter().map(|v| v.elem_count()).collect();
        Ok(WeightGradModel {
            vars: load.used,
            sizes,
            self_obs: fields.self_obs(),
            terrain,
            groups,
            task_row,
            tokens: rows,
            d: t.d_model,
            heads: t.heads,
            layers,
            prior,
            latent_embed,
            decoder_norm: RunningNorm::load(file, Module::Decoder)?,
            decoder,
            tanh: c.output_activation == OutputActivation::Tanh,
            actions: c.action_size,
        })
    }

    fn no_task_token(&self) -> Result<()> {
        if self.task_row.is_some() {
            bail!("this model takes a task token: use forward_with_tape");
        }
        Ok(())
    }

    /// Number of samples in observation `fields` (one flat vector per field, rows of the
    /// field's size), checked against the fields this model reads.
    fn rows(&self, fields: &[Vec<f32>]) -> Result<usize> {
        let state = &self.groups[0];
        let b = fields
            .get(self.self_obs)
            .map_or(0, |f| f.len() / state.input_size);
        for g in &self.groups {
            let need = b * g.count * g.input_size;
            match fields.get(g.field) {
                Some(f) if f.len() == need => {}
                f => bail!(
                    "observation field {} holds {} values, {b} samples of {} tokens of {} need {need}",
                    g.field,
                    f.map_or(0, |f| f.len()),
                    g.count,
                    g.input_size
                ),
            }
            if let Some(v) = g.visible {
                if fields.get(v).map(|f| f.len()) != Some(b * g.count) {
                    bail!(
                        "visibility field {v} does not hold {} values per sample",
                        g.count
                    );
                }
            }
        }
        Ok(b)
    }

    /// The action means `[B, actions]` for observation `fields` (a model without a task
    /// token).
    pub fn forward(&self, fields: &[Vec<f32>]) -> Result<Vec<f32>> {
        self.no_task_token()?;
        let b = self.rows(fields)?;
        let parts: Vec<Vec<f32>> = (0..b)
            .into_par_iter()
            .step_by(CHUNK)
            .map(|s0| self.forward_chunk(fields, None, s0, CHUNK.min(b - s0)).mu)
            .collect();
        Ok(parts.concat())
    }

    /// The mean squared error between the action means for `fields` and `labels`
    /// (`[B, actions]`, averaged over every value as candle's `mean_all`) and its gradient with
    /// respect to every trainable weight, in [`WeightGradModel::grad_store`]'s order.
    pub fn mse_gradients(
        &self,
        fields: &[Vec<f32>],
        labels: &[f32],
    ) -> Result<(f64, Vec<Vec<f32>>)> {
        self.no_task_token()?;
        let b = self.rows(fields)?;
        if labels.len() != b * self.actions || b == 0 {
            bail!(
                "{} labels for {b} samples of {} actions",
                labels.len(),
                self.actions
            );
        }
        let scale = 1.0 / labels.len() as f32;
        let zero = || -> (f64, Vec<Vec<f32>>) {
            (0.0, self.sizes.iter().map(|s| vec![0.0; *s]).collect())
        };
        let (sum, grads) = (0..b)
            .into_par_iter()
            .step_by(CHUNK)
            .fold(zero, |(sum, mut grads), s0| {
                let n = CHUNK.min(b - s0);
                let tape = self.forward_chunk(fields, None, s0, n);
                let labels = &labels[s0 * self.actions..(s0 + n) * self.actions];
                let mut g_mu = vec![0.0; n * self.actions];
                let mut part = 0f64;
                for ((g, m), l) in g_mu.iter_mut().zip(&tape.mu).zip(labels) {
                    let e = m - l;
                    part += (e * e) as f64;
                    *g = 2.0 * e * scale;
                }
                self.backward_chunk(&tape, g_mu, &mut grads);
                (sum + part, grads)
            })
            .reduce(zero, |(a, mut ga), (b, gb)| {
                add_gradients(&mut ga, gb);
                (a + b, ga)
            });
        Ok((sum * scale as f64, grads))
    }

    /// The action means `[B, actions]` for observation `fields` and task tokens `task`
    /// (`[B, d]`, where the model takes them), and what [`WeightGradModel::backward`] needs.
    pub fn forward_with_tape(
        &self,
        fields: &[Vec<f32>],
        task: Option<&[f32]>,
    ) -> Result<(Vec<f32>, Tape)> {
        let b = self.rows(fields)?;
        match (self.task_row, task) {
            (Some(_), Some(t)) if t.len() == b * self.d => {}
            (None, None) => {}
            (Some(_), t) => bail!(
                "{} task-token values for {b} samples of {}",
                t.map_or(0, <[f32]>::len),
                self.d
            ),
            (None, Some(_)) => bail!("this model takes no task token"),
        }
        let chunks: Vec<ChunkTape> = (0..b)
            .into_par_iter()
            .step_by(CHUNK)
            .map(|s0| self.forward_chunk(fields, task, s0, CHUNK.min(b - s0)))
            .collect();
        let mu = chunks.iter().flat_map(|c| c.mu.iter().copied()).collect();
        Ok((mu, Tape { chunks }))
    }

    /// Every weight's gradient (in [`WeightGradModel::grad_store`]'s order) and the task
    /// tokens' (where the model takes them) of a loss whose gradient at the action means of
    /// [`WeightGradModel::forward_with_tape`] is `grad_mu` (same samples, same order).
    pub fn backward(&self, tape: &Tape, grad_mu: &[f32]) -> Result<Gradients> {
        let b: usize = tape.chunks.iter().map(|c| c.n).sum();
        if grad_mu.len() != b * self.actions {
            bail!("{} action gradients for {b} samples", grad_mu.len());
        }
        let starts: Vec<usize> = tape
            .chunks
            .iter()
            .scan(0, |s, c| {
                let at = *s;
                *s += c.n;
                Some(at)
            })
            .collect();
        type Part = (Vec<Vec<f32>>, Vec<(usize, Vec<f32>)>);
        let zero = || -> Part {
            (
                self.sizes.iter().map(|s| vec![0.0; *s]).collect(),
                Vec::new(),
            )
        };
        let (grads, mut tokens) = tape
            .chunks
            .par_iter()
            .zip(starts)
            .fold(zero, |(mut grads, mut tokens), (c, s0)| {
                let g = grad_mu[s0 * self.actions..(s0 + c.n) * self.actions].to_vec();
                if let Some(gt) = self.backward_chunk(c, g, &mut grads) {
                    tokens.push((s0, gt));
                }
                (grads, tokens)
            })
            .reduce(zero, |(mut ga, mut ta), (gb, tb)| {
                add_gradients(&mut ga, gb);
                ta.extend(tb);
                (ga, ta)
            });
        let task = self.task_row.map(|_| {
            tokens.sort_by_key(|(s0, _)| *s0);
            tokens.into_iter().flat_map(|(_, g)| g).collect()
        });
        Ok(Gradients {
            weights: grads,
            task,
        })
    }

    /// The gradients of [`WeightGradModel::mse_gradients`] keyed by the variables, for the
    /// optimiser.
    pub fn grad_store(&self, grads: Vec<Vec<f32>>) -> Result<GradStore> {
        let mut store = GradStore::default();
        for (v, g) in self.vars.iter().zip(grads) {
            store.insert(v.as_tensor(), Tensor::from_vec(g, v.shape(), v.device())?);
        }
        Ok(store)
    }

    fn forward_chunk(
        &self,
        fields: &[Vec<f32>],
        task: Option<&[f32]>,
        s0: usize,
        n: usize,
    ) -> ChunkTape {
        let (t, d, h) = (self.tokens, self.d, self.heads);
        let hd = d / h;
        let scale = 1.0 / (hd as f32).sqrt();
        // Token embeddings and the visibility bias.
        let mut x = vec![0.0; n * t * d];
        let mut bias = vec![0.0; n * t];
        let mut groups = Vec::with_capacity(self.groups.len());
        for g in &self.groups {
            let per = g.count * g.input_size;
            let raw = &fields[g.field][s0 * per..(s0 + n) * per];
            let input = match &g.norm {
                Some(norm) => norm.apply(raw),
                None => raw.to_vec(),
            };
            let outs = mlp_forward(&g.mlp, &input, n * g.count);
            let emb = outs.last().expect("token MLP has layers");
            for s in 0..n {
                for k in 0..g.count {
                    let at = (s * t + g.row + k) * d;
                    x[at..at + d].copy_from_slice(&emb[(s * g.count + k) * d..][..d]);
                }
            }
            if let Some(v) = g.visible {
                let vis = &fields[v][s0 * g.count..(s0 + n) * g.count];
                for s in 0..n {
                    for k in 0..g.count {
                        if vis[s * g.count + k] <= 0.5 {
                            bias[s * t + g.row + k] = f32::NEG_INFINITY;
                        }
                    }
                }
            }
            groups.push((input, outs));
        }
        if let (Some(row), Some(task)) = (self.task_row, task) {
            for s in 0..n {
                let at = (s * t + row) * d;
                x[at..at + d].copy_from_slice(&task[(s0 + s) * d..][..d]);
            }
        }
        // The trunk; the last layer computes the state row only.
        let last = self.layers.len() - 1;
        let mut layers = Vec::with_capacity(self.layers.len());
        for (l, layer) in self.layers.iter().enumerate() {
            let q = if l == last { 1 } else { t };
            let qkv = layer.in_proj.forward(&x, n * t);
            let mut attn = vec![0.0; n * h * q * t];
            let mut mixed = vec![0.0; n * q * d];
            for s in 0..n {
                let base = s * t * 3 * d;
                for head in 0..h {
                    for i in 0..q {
                        let a = &mut attn[((s * h + head) * q + i) * t..][..t];
                        let qi = &qkv[base + i * 3 * d + head * hd..][..hd];
                        for (j, a) in a.iter_mut().enumerate() {
                            let kj = &qkv[base + j * 3 * d + d + head * hd..][..hd];
                            *a = scale * dot(qi, kj) + bias[s * t + j];
                        }
                        softmax(a);
                        let y = &mut mixed[(s * q + i) * d + head * hd..][..hd];
                        for (j, a) in a.iter().enumerate() {
                            axpy(*a, &qkv[base + j * 3 * d + 2 * d + head * hd..][..hd], y);
                        }
                    }
                }
            }
            let mut u = layer.out_proj.forward(&mixed, n * q);
            for s in 0..n {
                for i in 0..q {
                    let src = &x[(s * t + i) * d..][..d];
                    for (u, x) in u[(s * q + i) * d..][..d].iter_mut().zip(src) {
                        *u += x;
                    }
                }
            }
            let norm1 = layer.norm1.forward(&mut u);
            let mut hidden = layer.ff0.forward(&u, n * q);
            relu(&mut hidden);
            let mut z = layer.ff1.forward(&hidden, n * q);
            for (z, u) in z.iter_mut().zip(&u) {
                *z += u;
            }
            let norm2 = layer.norm2.forward(&mut z);
            let input = std::mem::replace(&mut x, z);
            layers.push(LayerTape {
                input,
                qkv,
                attn,
                mixed,
                norm1,
                after_norm1: u,
                hidden,
                norm2,
            });
        }
        // `x` is the state row `[n, d]`: prior, latent embedding, decoder.
        let prior = mlp_forward(&self.prior, &x, n);
        let latent = prior.last().expect("prior has layers");
        let latent_embed = mlp_forward(&self.latent_embed, latent, n);
        let le = latent_embed.last().expect("latent embedding has layers");
        let self_size = self.groups[0].input_size;
        let own = self
            .decoder_norm
            .apply(&fields[self.self_obs][s0 * self_size..(s0 + n) * self_size]);
        let terrain = self
            .terrain
            .map(|(f, size)| &fields[f][s0 * size..(s0 + n) * size]);
        let width = self.decoder[0].lin.inputs;
        let le_size = le.len() / n;
        let mut decoder_input = Vec::with_capacity(n * width);
        for s in 0..n {
            decoder_input.extend_from_slice(&own[s * self_size..(s + 1) * self_size]);
            if let Some(tr) = terrain {
                let size = tr.len() / n;
                decoder_input.extend_from_slice(&tr[s * size..(s + 1) * size]);
            }
            decoder_input.extend_from_slice(&le[s * le_size..(s + 1) * le_size]);
        }
        let decoder = mlp_forward(&self.decoder, &decoder_input, n);
        let mut mu = decoder.last().expect("decoder has layers").clone();
        if self.tanh {
            for v in &mut mu {
                *v = v.tanh();
            }
        }
        ChunkTape {
            n,
            groups,
            layers,
            state: x,
            prior,
            latent_embed,
            decoder_input,
            decoder,
            mu,
        }
    }

    /// Adds the chunk's weight gradients to `grads`; returns the gradient at its task tokens
    /// (`[n, d]`) where the model takes them.
    fn backward_chunk(
        &self,
        tape: &ChunkTape,
        mut g: Vec<f32>,
        grads: &mut [Vec<f32>],
    ) -> Option<Vec<f32>> {
        let (n, t, d, h) = (tape.n, self.tokens, self.d, self.heads);
        let hd = d / h;
        let scale = 1.0 / (hd as f32).sqrt();
        if self.tanh {
            for (g, m) in g.iter_mut().zip(&tape.mu) {
                *g *= 1.0 - m * m;
            }
        }
        let width = self.decoder[0].lin.inputs;
        let g_in = mlp_backward(
            &self.decoder,
            &tape.decoder_input,
            &tape.decoder,
            g,
            n,
            grads,
            true,
        )
        .expect("input gradient asked");
        let latent_embed = tape.latent_embed.last().expect("latent embedding");
        let le_size = latent_embed.len() / n;
        let mut g_le = Vec::with_capacity(n * le_size);
        for row in g_in.chunks_exact(width) {
            g_le.extend_from_slice(&row[width - le_size..]);
        }
        let latent = tape.prior.last().expect("prior");
        let g_latent = mlp_backward(
            &self.latent_embed,
            latent,
            &tape.latent_embed,
            g_le,
            n,
            grads,
            true,
        )
        .expect("input gradient asked");
        let mut g_x = mlp_backward(
            &self.prior,
            &tape.state,
            &tape.prior,
            g_latent,
            n,
            grads,
            true,
        )
        .expect("input gradient asked");
        // The trunk, last layer first; `g_x` is the gradient at the layer's output rows.
        let last = self.layers.len() - 1;
        for l in (0..self.layers.len()).rev() {
            let (layer, lt) = (&self.layers[l], &tape.layers[l]);
            let q = if l == last { 1 } else { t };
            layer
                .norm2
                .backward(&mut g_x, &lt.norm2.0, &lt.norm2.1, grads);
            let mut g_hidden = layer
                .ff1
                .backward(&lt.hidden, &g_x, n * q, grads, true)
                .expect("input gradient asked");
            relu_backward(&mut g_hidden, &lt.hidden);
            let g_ff0 = layer
                .ff0
                .backward(&lt.after_norm1, &g_hidden, n * q, grads, true)
                .expect("input gradient asked");
            for (g, v) in g_x.iter_mut().zip(&g_ff0) {
                *g += v;
            }
            layer
                .norm1
                .backward(&mut g_x, &lt.norm1.0, &lt.norm1.1, grads);
            // `g_x` is now the gradient at the residual input (the query rows) and at the
            // attention's output.
            let g_mixed = layer
                .out_proj
                .backward(&lt.mixed, &g_x, n * q, grads, true)
                .expect("input gradient asked");
            let mut g_qkv = vec![0.0; n * t * 3 * d];
            let mut ga = vec![0.0; t];
            for s in 0..n {
                let base = s * t * 3 * d;
                for head in 0..h {
                    for i in 0..q {
                        let a = &lt.attn[((s * h + head) * q + i) * t..][..t];
                        let gy = &g_mixed[(s * q + i) * d + head * hd..][..hd];
                        let mut dotsum = 0.0;
                        for j in 0..t {
                            let v = &lt.qkv[base + j * 3 * d + 2 * d + head * hd..][..hd];
                            ga[j] = dot(gy, v);
                            dotsum += ga[j] * a[j];
                        }
                        let qi = &lt.qkv[base + i * 3 * d + head * hd..][..hd];
                        for j in 0..t {
                            if a[j] == 0.0 {
                                continue;
                            }
                            let gs = a[j] * (ga[j] - dotsum) * scale;
                            let k = &lt.qkv[base + j * 3 * d + d + head * hd..][..hd];
                            axpy(gs, k, &mut g_qkv[base + i * 3 * d + head * hd..][..hd]);
                            axpy(gs, qi, &mut g_qkv[base + j * 3 * d + d + head * hd..][..hd]);
                            axpy(
                                a[j],
                                gy,
                                &mut g_qkv[base + j * 3 * d + 2 * d + head * hd..][..hd],
                            );
                        }
                    }
                }
            }
            let mut g_input = layer
                .in_proj
                .backward(&lt.input, &g_qkv, n * t, grads, true)
                .expect("input gradient asked");
            // The key bias shifts every score of a query alike: its gradient is exactly zero
            // (the sum above cancels but for rounding, which Adam would scale to full steps).
            grads[layer.in_proj.slot + 1][d..2 * d].fill(0.0);
            for s in 0..n {
                for i in 0..q {
                    let src = &g_x[(s * q + i) * d..][..d];
                    for (g, v) in g_input[(s * t + i) * d..][..d].iter_mut().zip(src) {
                        *g += v;
                    }
                }
            }
            g_x = g_input;
        }
        // `g_x` is the gradient at the embedded tokens `[n, T, d]`.
        for (g, (input, outs)) in self.groups.iter().zip(&tape.groups) {
            let mut g_emb = Vec::with_capacity(n * g.count * d);
            for s in 0..n {
                g_emb.extend_from_slice(&g_x[(s * t + g.row) * d..][..g.count * d]);
            }
            mlp_backward(&g.mlp, input, outs, g_emb, n * g.count, grads, false);
        }
        self.task_row.map(|row| {
            let mut g_task = Vec::with_capacity(n * d);
            for s in 0..n {
                g_task.extend_from_slice(&g_x[(s * t + row) * d..][..d]);
            }
            g_task
        })
    }
}

/// What [`WeightGradModel::backward`] gives.
pub struct Gradients {
    /// Every weight's gradient, in [`WeightGradModel::grad_store`]'s order.
    pub weights: Vec<Vec<f32>>,
    /// The task tokens' gradient `[B, d]`, where the model takes them.
    pub task: Option<Vec<f32>>,
}

/// What [`WeightGradModel::forward_with_tape`] keeps for [`WeightGradModel::backward`].
pub struct Tape {
    chunks: Vec<ChunkTape>,
}

/// What a chunk's forward pass keeps for its backward pass.
struct ChunkTape {
    n: usize,
    /// Per group: the normalised input and its MLP's outputs.
    groups: Vec<(Vec<f32>, Vec<Vec<f32>>)>,
    layers: Vec<LayerTape>,
    /// The last layer's state rows `[n, d]`.
    state: Vec<f32>,
    prior: Vec<Vec<f32>>,
    latent_embed: Vec<Vec<f32>>,
    decoder_input: Vec<f32>,
    decoder: Vec<Vec<f32>>,
    mu: Vec<f32>,
}
