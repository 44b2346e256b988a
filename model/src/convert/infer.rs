//! A MaskedMimic v1 model's configuration read off its state dict: every size the tensor shapes
//! tell, the rest from [`Hints`] (the ProtoMotions `config.yaml`, command-line options) or the v1
//! defaults.

use tasktokens_runtime::config::{
    BfmConfig, OutputActivation, Skeleton, TokenKind, TokenSpec, TransformerSpec,
};
use tasktokens_runtime::format::Weights;

use super::names::{
    closest, extra_inputs_in, kind_of_input, missing, v1_input_name, v1_prefix, EXTRA_INPUTS,
    EXTRA_KINDS, TYPE_EMBEDDING,
};
use super::protomotions_config::{ProtoMotionsConfig, TransformerSettings, PRIOR_CONFIG};
use crate::error::{Error, Result};

/// What the shapes cannot tell.
#[derive(Clone, Debug, Default)]
pub struct Hints {
    /// The number of attention heads given on the command line (`--heads`).
    pub heads: Option<usize>,
    /// The run's ProtoMotions configuration, if found.
    pub protomotions: Option<ProtoMotionsConfig>,
}

impl Hints {
    /// The transformer settings the configuration states (all `None` without one).
    fn settings(&self) -> Result<TransformerSettings> {
        self.protomotions
            .as_ref()
            .map_or(Ok(TransformerSettings::default()), |c| c.transformer())
    }

    /// The number of heads: from `--heads` and the configuration, which must agree; an error
    /// naming both options when neither gives it.
    pub fn heads(&self) -> Result<usize> {
        let from_config = self.settings()?.heads;
        match (self.heads, from_config) {
            (Some(a), Some(b)) if a != b => Err(Error::argument(
                "heads",
                format!(
                    "{a} contradicts `{PRIOR_CONFIG}.num_heads: {b}` in {}",
                    self.origin()
                ),
            )),
            (Some(h), _) | (None, Some(h)) => Ok(h),
            (None, None) => Err(Error::argument(
                "heads",
                format!(
                    "the number of attention heads cannot be read from tensor shapes; give \
                     `--heads N`, or the run's ProtoMotions `config.yaml` with \
                     `--protomotions-config PATH` (it is found by itself beside the \
                     checkpoint){}",
                    match &self.protomotions {
                        Some(c) => format!(" ({} has no `{PRIOR_CONFIG}.num_heads`)", c.origin()),
                        None => String::new(),
                    }
                ),
            )),
        }
    }

    /// Refuses a model whose heads contradict the configuration or `--heads`.
    pub fn check_heads(&self, heads: usize) -> Result<()> {
        for (what, h) in [
            ("--heads".to_string(), self.heads),
            (
                format!("`{PRIOR_CONFIG}.num_heads` in {}", self.origin()),
                self.settings()?.heads,
            ),
        ] {
            if let Some(h) = h.filter(|&h| h != heads) {
                return Err(Error::argument(
                    "heads",
                    format!("the model configuration has {heads} heads, but {what} says {h}"),
                ));
            }
        }
        Ok(())
    }

    fn origin(&self) -> String {
        self.protomotions
            .as_ref()
            .map_or_else(|| "the configuration".into(), |c| c.origin().into())
    }
}

/// Layer shapes of a PyTorch `Sequential` of Linear layers at `prefix.{0, 2, 4, ...}`.
struct Mlp {
    input: usize,
    widths: Vec<usize>,
}

fn mlp(state: &Weights, prefix: &str) -> Result<Option<Mlp>> {
    let mut input = 0;
    let mut widths = Vec::new();
    for i in 0.. {
        let name = format!("{prefix}.{}.weight", 2 * i);
        let Some(w) = state.get(&name) else { break };
        let &[out, inp] = w.shape.as_slice() else {
            return Err(Error::tensor(
                name,
                format!("should be a matrix [out, in], found shape {:?}", w.shape),
            ));
        };
        match widths.last() {
            None => input = inp,
            Some(&prev) if prev != inp => {
                return Err(Error::tensor(
                    name,
                    format!("takes {inp} inputs, but the layer before gives {prev}"),
                ))
            }
            _ => {}
        }
        widths.push(out);
    }
    Ok((!widths.is_empty()).then_some(Mlp { input, widths }))
}

fn required_mlp(state: &Weights, prefix: &str) -> Result<Mlp> {
    mlp(state, prefix)?.ok_or_else(|| missing(&format!("{prefix}.0.weight"), state))
}

/// The configuration of the v1 actor in `state`.
///
/// From shapes: which token groups exist (the prior's extra inputs), every MLP width and input
/// size, whether an input is normalised, `d_model`, the layer count, the feed-forward width, the
/// prior, latent-embedding and decoder widths, the action size and whether the decoder reads the
/// terrain. The skeleton is SMPL's when the self observation has SMPL's size (other skeletons need
/// a full configuration). The heads come from [`Hints::heads`]; the observation clamp from the
/// ProtoMotions configuration (else none, as v1). Token counts, history frames and stride, the
/// conditioning bodies, the output activation (none) and the epsilons are v1's.
pub fn infer_config(state: &Weights, hints: &Hints) -> Result<BfmConfig> {
    let v1 = BfmConfig::masked_mimic_v1();
    if let Some(t) = state.get(TYPE_EMBEDDING) {
        if t.shape.first().copied().unwrap_or(0) > 0 {
            return Err(Error::tensor(
                TYPE_EMBEDDING,
                format!(
                    "type embeddings of width {} are not supported (MaskedMimic v1 has width 0)",
                    t.shape[0]
                ),
            ));
        }
    }
    for name in extra_inputs_in(state) {
        if kind_of_input(&name).is_some() || name.ends_with("_mask") {
            continue;
        }
        let known = EXTRA_KINDS.map(v1_input_name);
        let why = if name == "object_pointclouds" {
            " (a point-cloud object encoder, which the runtime does not implement; \
             `object_bounding_box_obs` is supported)"
                .to_string()
        } else {
            match closest(&name, known, 1).first() {
                Some(c) => format!("; did you mean `{c}`?"),
                None => String::new(),
            }
        };
        return Err(Error::tensor(
            format!("{EXTRA_INPUTS}.{name}"),
            format!(
                "is not an input of MaskedMimic v1 (known: {}){why}",
                known.join(", ")
            ),
        ));
    }

    let state_mlp = required_mlp(state, &format!("{}.trunk", v1_prefix(TokenKind::State)))?;
    let s = state_mlp.input;
    let skeleton = Skeleton::smpl();
    if s != skeleton.self_obs_size() {
        return Err(Error::config(format!(
            "the self observation has {s} values; only the SMPL skeleton (24 bodies, 358 values) \
             can be inferred, so give the model's configuration with `--config FILE` \
             (docs/FORMAT.md)"
        )));
    }
    let normalized = |kind| {
        state
            .get(&format!("{}.running_obs_norm.mean", v1_prefix(kind)))
            .is_some()
    };
    let mut tokens = vec![TokenSpec {
        kind: TokenKind::State,
        count: 1,
        input_size: s,
        widths: state_mlp.widths.clone(),
        normalized: normalized(TokenKind::State),
        maskable: false,
    }];
    for kind in EXTRA_KINDS {
        if kind == TokenKind::Task {
            // The slot is always there; a task encoder file fills it.
            tokens.push(v1.token(kind).expect("v1 has a task slot").clone());
            continue;
        }
        let Some(m) = mlp(state, &format!("{}.trunk", v1_prefix(kind)))? else {
            continue;
        };
        let default = v1.token(kind).expect("v1 has every kind");
        tokens.push(TokenSpec {
            kind,
            count: default.count,
            input_size: m.input,
            widths: m.widths,
            normalized: normalized(kind),
            maskable: default.maskable,
        });
    }
    let d_model = *state_mlp.widths.last().expect("an MLP has a layer");

    let layer = |l: usize| format!("{}.seqTransEncoder.layers.{l}", super::names::PRIOR_TRUNK);
    let layers = (0..)
        .take_while(|&l| {
            state
                .get(&format!("{}.self_attn.in_proj_weight", layer(l)))
                .is_some()
        })
        .count();
    if layers == 0 {
        return Err(missing(
            &format!("{}.self_attn.in_proj_weight", layer(0)),
            state,
        ));
    }
    let ff_name = format!("{}.linear1.weight", layer(0));
    let feed_forward = state
        .get(&ff_name)
        .and_then(|w| w.shape.first().copied())
        .ok_or_else(|| missing(&ff_name, state))?;
    let settings = hints.settings()?;
    for (key, stated, found) in [
        ("latent_dim", settings.d_model, d_model),
        ("ff_size", settings.feed_forward, feed_forward),
        ("num_layers", settings.layers, layers),
    ] {
        if let Some(v) = stated.filter(|&v| v != found) {
            return Err(Error::config(format!(
                "`{PRIOR_CONFIG}.{key}: {v}` in {} contradicts the checkpoint, whose tensors \
                 give {found}: is it the configuration of another run?",
                hints.origin()
            )));
        }
    }
    let heads = hints.heads()?;

    let prior = required_mlp(state, "vae_prior.output_models.mu.trunk")?;
    let latent = required_mlp(state, "mu_model.extra_input_models.vae_latent.trunk")?;
    let decoder = required_mlp(state, "mu_model.trunk")?;
    let terrain = tokens
        .iter()
        .find(|t| t.kind == TokenKind::Terrain)
        .map_or(0, |t| t.input_size);
    let embed = *latent.widths.last().expect("an MLP has a layer");
    let decoder_uses_terrain = if decoder.input == s + embed {
        false
    } else if terrain > 0 && decoder.input == s + terrain + embed {
        true
    } else {
        return Err(Error::tensor(
            "mu_model.trunk.0.weight",
            format!(
                "takes {} inputs, which is neither the self observation and latent embedding \
                 ({s} + {embed}) nor those and the terrain ({s} + {terrain} + {embed})",
                decoder.input
            ),
        ));
    };
    let mut decoder_widths = decoder.widths;
    let action_size = decoder_widths.pop().expect("an MLP has a layer");
    let obs_clamp = match &hints.protomotions {
        Some(c) => c.obs_clamp()?.unwrap_or(None),
        None => None,
    };

    let config = BfmConfig {
        skeleton,
        tokens,
        transformer: TransformerSpec {
            d_model,
            heads,
            layers,
            feed_forward,
            layer_norm_eps: v1.transformer.layer_norm_eps,
        },
        prior_widths: prior.widths,
        latent_embed_widths: latent.widths,
        decoder_widths,
        decoder_uses_terrain,
        action_size,
        output_activation: OutputActivation::None,
        obs_clamp,
        ..v1
    };
    config.validate()?;
    Ok(config)
}
