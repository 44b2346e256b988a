//! The MaskedMimic-family BFM as a differentiable candle model, and the Task Tokens encoder.

use std::collections::HashMap;

use candle_core::{DType, Device, Tensor, Var, D};

use crate::error::{Error, Result};
use crate::layers::{visibility_bias, Mlp, Params, RunningNorm};
use crate::transformer::Transformer;
use tasktokens_runtime::config::{BfmConfig, OutputActivation, TaskEncoderConfig, TokenKind};
use tasktokens_runtime::format::schema::Module;
use tasktokens_runtime::format::{BfmFile, TaskEncoderFile};

/// The input of one token group for a batch.
#[derive(Clone, Debug)]
pub struct GroupInput {
    /// `[B, count, input_size]` (for the task group: `[B, 1, d_model]`, an encoder's output).
    pub values: Tensor,
    /// `[B, count]`, 1 = visible, 0 = masked; `None` = all visible.
    pub visible: Option<Tensor>,
}

/// Inputs of a batch: the self observation and the groups present. A maskable group that is absent
/// is entirely masked (it is left out of the sequence, which is exact).
#[derive(Clone, Debug)]
pub struct BfmInputs {
    /// `[B, self_obs_size]`.
    pub self_obs: Tensor,
    /// Inputs per token kind (not `state`, which is `self_obs`).
    pub groups: HashMap<TokenKind, GroupInput>,
}

impl BfmInputs {
    /// Inputs with only the self observation.
    pub fn new(self_obs: Tensor) -> Self {
        BfmInputs {
            self_obs,
            groups: HashMap::new(),
        }
    }

    /// Sets a group's input (builder style).
    pub fn with(mut self, kind: TokenKind, values: Tensor, visible: Option<Tensor>) -> Self {
        self.groups.insert(kind, GroupInput { values, visible });
        self
    }
}

/// The inputs of the transformer and the decoder that do not depend on the transformer: what
/// [`Bfm::context`] computes, e.g. once per batch for a hand-written pass over the trunk.
#[derive(Clone, Debug)]
pub struct BfmContext {
    /// Embedded tokens `[B, T, d_model]`, the state token first.
    pub tokens: Tensor,
    /// Additive attention bias `[B, T]` (0 visible, -inf masked), `None` when nothing is masked.
    pub bias: Option<Tensor>,
    /// Decoder inputs before the latent embedding `[B, n]` (normalised self observation, then
    /// the terrain where the decoder reads it).
    pub decoder_input: Tensor,
    /// Row of the task token in `tokens`, where one is given.
    pub task_row: Option<usize>,
}

/// What the model outputs for a batch.
#[derive(Clone, Debug)]
pub struct BfmOutput {
    /// Action means `[B, action_size]`.
    pub mu: Tensor,
    /// Prior mean latent `[B, latent]`.
    pub latent: Tensor,
}

struct TokenEncoder {
    norm: Option<RunningNorm>,
    mlp: Mlp,
}

impl TokenEncoder {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let h = match &self.norm {
            Some(n) => n.forward(x)?,
            None => x.clone(),
        };
        self.mlp.forward(&h)
    }
}

/// The frozen (or fine-tunable) BFM.
pub struct Bfm {
    config: BfmConfig,
    encoders: Vec<Option<TokenEncoder>>, // per config.tokens entry; None for the task slot
    trunk: Transformer,
    prior: Mlp,
    latent_embed: Mlp,
    decoder_norm: RunningNorm,
    decoder: Mlp,
    vars: Vec<(String, Var)>,
}

impl Bfm {
    /// Builds the model from a validated file on `device`. With `trainable`, every weight (not the
    /// normalisation statistics) becomes a `Var` listed by [`Bfm::vars`] (the fine-tune baseline).
    pub fn new(file: &BfmFile, device: &Device, trainable: bool) -> Result<Self> {
        let c = &file.config;
        let mut p = Params::new(&file.weights, device, trainable);
        let mut encoders = Vec::new();
        for spec in &c.tokens {
            if spec.kind == TokenKind::Task {
                encoders.push(None);
                continue;
            }
            let module = Module::Token(spec.kind);
            let norm = if spec.normalized {
                Some(RunningNorm::new(&p, module, c.norm_eps, c.obs_clamp)?)
            } else {
                None
            };
            let mlp = Mlp::new(&mut p, module, spec.widths.len())?;
            encoders.push(Some(TokenEncoder { norm, mlp }));
        }
        let trunk = Transformer::new(&mut p, &c.transformer)?;
        let prior = Mlp::new(&mut p, Module::Prior, c.prior_widths.len())?;
        let latent_embed = Mlp::new(&mut p, Module::LatentEmbed, c.latent_embed_widths.len())?;
        let decoder_norm = RunningNorm::new(&p, Module::Decoder, c.norm_eps, c.obs_clamp)?;
        let decoder = Mlp::new(&mut p, Module::Decoder, c.decoder_widths.len() + 1)?;
        Ok(Bfm {
            config: c.clone(),
            encoders,
            trunk,
            prior,
            latent_embed,
            decoder_norm,
            decoder,
            vars: p.into_vars(),
        })
    }

    /// The model's configuration.
    pub fn config(&self) -> &BfmConfig {
        &self.config
    }

    /// The trainable variables (empty unless built with `trainable`).
    pub fn vars(&self) -> &[(String, Var)] {
        &self.vars
    }

    /// Runs the model on a batch.
    pub fn forward(&self, inputs: &BfmInputs) -> Result<BfmOutput> {
        let ctx = self.context(inputs)?;
        let h = self.trunk.forward(&ctx.tokens, ctx.bias.as_ref())?;
        let latent = self.prior.forward(&h.narrow(1, 0, 1)?.squeeze(1)?)?;
        let le = self.latent_embed.forward(&latent)?;
        let mut mu = self
            .decoder
            .forward(&Tensor::cat(&[ctx.decoder_input, le], D::Minus1)?)?;
        if self.config.output_activation == OutputActivation::Tanh {
            mu = mu.tanh()?;
        }
        Ok(BfmOutput { mu, latent })
    }

    /// The part of the forward pass before the transformer: the embedded tokens, their visibility
    /// bias and the decoder's inputs other than the latent embedding (checks every input's shape).
    pub fn context(&self, inputs: &BfmInputs) -> Result<BfmContext> {
        let c = &self.config;
        let s = &inputs.self_obs;
        let (b, s_size) = s.dims2().map_err(|_| {
            Error::argument(
                "self_obs",
                format!(
                    "expected [batch, {}], found {:?}",
                    c.self_obs_size(),
                    s.dims()
                ),
            )
        })?;
        if s_size != c.self_obs_size() {
            return Err(Error::argument(
                "self_obs",
                format!(
                    "expected [batch, {}], found {:?}",
                    c.self_obs_size(),
                    s.dims()
                ),
            ));
        }
        for kind in inputs.groups.keys() {
            if *kind == TokenKind::State || c.token(*kind).is_none() {
                return Err(Error::argument(
                    kind.as_str(),
                    "this model has no such token group (or it is given as self_obs)",
                ));
            }
        }
        let mut tokens = Vec::new();
        let mut biases = Vec::new();
        let mut any_mask = false;
        let mut terrain = None;
        let (mut rows, mut task_row) = (0, None);
        for (spec, enc) in c.tokens.iter().zip(&self.encoders) {
            let name = spec.kind.as_str();
            let (x, visible) = if spec.kind == TokenKind::State {
                (s.unsqueeze(1)?, None)
            } else {
                match inputs.groups.get(&spec.kind) {
                    Some(g) => (g.values.clone(), g.visible.clone()),
                    None if spec.maskable || spec.kind == TokenKind::Task => continue,
                    None => {
                        return Err(Error::argument(
                            name,
                            "this token group is never masked and must be given",
                        ))
                    }
                }
            };
            let width = if spec.kind == TokenKind::Task {
                c.transformer.d_model
            } else {
                spec.input_size
            };
            if x.dims() != [b, spec.count, width] {
                return Err(Error::argument(
                    name,
                    format!(
                        "expected shape [{b}, {}, {width}], found {:?}",
                        spec.count,
                        x.dims()
                    ),
                ));
            }
            if spec.kind == TokenKind::Terrain {
                terrain = Some(x.squeeze(1)?);
            }
            let token = match enc {
                Some(e) => e.forward(&x)?,
                None => x,
            };
            let bias = match visible {
                Some(v) => {
                    if v.dims() != [b, spec.count] {
                        return Err(Error::argument(
                            format!("{name}.visible"),
                            format!("expected shape [{b}, {}], found {:?}", spec.count, v.dims()),
                        ));
                    }
                    if !spec.maskable && spec.kind != TokenKind::Task {
                        return Err(Error::argument(
                            format!("{name}.visible"),
                            "this token can never be masked",
                        ));
                    }
                    any_mask = true;
                    visibility_bias(&v)?
                }
                None => Tensor::zeros((b, spec.count), DType::F32, s.device())?,
            };
            if spec.kind == TokenKind::Task {
                task_row = Some(rows);
            }
            rows += spec.count;
            tokens.push(token);
            biases.push(bias);
        }
        let seq = Tensor::cat(&tokens, 1)?;
        let bias = if any_mask {
            Some(Tensor::cat(&biases, 1)?)
        } else {
            None
        };
        let mut dec_in = vec![self.decoder_norm.forward(s)?];
        if c.decoder_uses_terrain {
            if let Some(t) = terrain {
                dec_in.push(t);
            }
        }
        Ok(BfmContext {
            tokens: seq,
            bias,
            decoder_input: Tensor::cat(&dec_in, D::Minus1)?,
            task_row,
        })
    }

    /// Log-density of `action` under `Normal(mu, exp(action_log_sigma))`, summed over the action
    /// dimensions: `[B]`.
    pub fn log_prob(&self, mu: &Tensor, action: &Tensor) -> Result<Tensor> {
        gaussian_log_prob(mu, action, self.config.action_log_sigma)
    }
}

/// Fixed-sigma diagonal Gaussian log-density summed over the last dimension.
pub fn gaussian_log_prob(mu: &Tensor, action: &Tensor, log_sigma: f32) -> Result<Tensor> {
    let sigma = (log_sigma as f64).exp();
    let z = ((action - mu)? / sigma)?;
    let n = mu.dim(D::Minus1)? as f64;
    let c = n * (log_sigma as f64 + 0.5 * (2.0 * std::f64::consts::PI).ln());
    Ok(((z.sqr()?.sum(D::Minus1)? * -0.5)? - c)?)
}

/// A Task Tokens encoder: normalisation and an MLP from the task input to one token.
pub struct TaskEncoder {
    config: TaskEncoderConfig,
    norm: RunningNorm,
    mlp: Mlp,
    vars: Vec<(String, Var)>,
}

impl TaskEncoder {
    /// Builds the encoder from a validated file; `trainable` turns its MLP into `Var`s.
    pub fn new(file: &TaskEncoderFile, device: &Device, trainable: bool) -> Result<Self> {
        let c = &file.config;
        let mut p = Params::new(&file.weights, device, trainable);
        let norm = RunningNorm::new(&p, Module::TaskEncoder, c.norm_eps, c.obs_clamp)?;
        let mlp = Mlp::new(&mut p, Module::TaskEncoder, c.widths.len())?;
        Ok(TaskEncoder {
            config: c.clone(),
            norm,
            mlp,
            vars: p.into_vars(),
        })
    }

    /// The encoder's configuration.
    pub fn config(&self) -> &TaskEncoderConfig {
        &self.config
    }

    /// The trainable variables (empty unless built with `trainable`).
    pub fn vars(&self) -> &[(String, Var)] {
        &self.vars
    }

    /// Maps `[B, input_size]` task inputs to `[B, 1, d_model]` tokens.
    pub fn forward(&self, input: &Tensor) -> Result<Tensor> {
        Ok(self.mlp.forward(&self.normalize(input)?)?.unsqueeze(1)?)
    }

    /// Replaces the normalisation statistics (a trainer's running mean and variance, one per
    /// input); the MLP is untouched.
    pub fn set_normalizer(&mut self, mean: &[f32], var: &[f32]) -> Result<()> {
        let n = self.config.input_size;
        if mean.len() != n || var.len() != n {
            return Err(Error::argument(
                "mean/var",
                format!(
                    "expected {n} values each, found {} and {}",
                    mean.len(),
                    var.len()
                ),
            ));
        }
        self.norm =
            RunningNorm::from_stats(mean, var, self.config.norm_eps, self.config.obs_clamp)?;
        Ok(())
    }

    /// The normalised task inputs `[B, input_size]` the MLP reads (the statistics are
    /// constants, never trained).
    pub fn normalize(&self, input: &Tensor) -> Result<Tensor> {
        match input.dims() {
            [_, n] if *n == self.config.input_size => {}
            d => {
                return Err(Error::argument(
                    "task_input",
                    format!("expected [batch, {}], found {d:?}", self.config.input_size),
                ))
            }
        }
        self.norm.forward(input)
    }
}
