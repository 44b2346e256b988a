//! The tensor schema of the two file kinds: every tensor's name, shape and role, spelled in this
//! file only. The format's validation, the random initialisation, the lean engine, the candle
//! model, the checkpoint converter and the trainer's hand-written gradients read names from here.
//!
//! A BFM holds, in this order: per token group (not `task`) optional running statistics and an
//! MLP (`tokens.<kind>.norm.*`, `tokens.<kind>.mlp.<i>.*`); the transformer layers
//! (`trunk.layers.<l>.*`); the prior, latent-embedding and decoder MLPs, the decoder with running
//! statistics of the self observation. A task encoder holds running statistics and an MLP
//! without a prefix (`norm.*`, `mlp.<i>.*`). `docs/FORMAT.md` lists them for users.

use crate::config::{BfmConfig, TaskEncoderConfig, TokenKind};

/// A module made of an MLP (`<prefix>.mlp.<i>`) and, for some, running statistics
/// (`<prefix>.norm.*`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Module {
    /// The tokenizer MLP of one token group (and its input statistics when it is normalised).
    Token(TokenKind),
    /// The prior MLP on the transformer's output.
    Prior,
    /// The MLP that embeds the latent for the decoder.
    LatentEmbed,
    /// The action decoder (and the statistics of the self observation it reads).
    Decoder,
    /// A task encoder file's MLP and input statistics (no prefix).
    TaskEncoder,
}

impl Module {
    fn prefix(self) -> String {
        match self {
            Module::Token(kind) => format!("tokens.{}", kind.as_str()),
            Module::Prior => "prior".into(),
            Module::LatentEmbed => "latent_embed".into(),
            Module::Decoder => "decoder".into(),
            Module::TaskEncoder => String::new(),
        }
    }

    fn scoped(self, name: &str) -> String {
        let prefix = self.prefix();
        if prefix.is_empty() {
            name.to_string()
        } else {
            format!("{prefix}.{name}")
        }
    }

    /// Layer `i` of the module's MLP.
    pub fn mlp_layer(self, i: usize) -> WeightBias {
        WeightBias {
            prefix: self.scoped(&format!("mlp.{i}")),
        }
    }

    /// The module's running statistics.
    pub fn stats(self) -> RunningStats {
        RunningStats {
            mean: self.scoped("norm.mean"),
            var: self.scoped("norm.var"),
            count: self.scoped("norm.count"),
        }
    }
}

/// The tensors of a linear layer or a LayerNorm: `<prefix>.weight` and `<prefix>.bias`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct WeightBias {
    /// The common prefix (what candle's `VarBuilder::pp` takes).
    pub prefix: String,
}

impl WeightBias {
    /// The weight: `[out, in]` for a linear layer, `[d]` for a LayerNorm.
    pub fn weight(&self) -> String {
        format!("{}.weight", self.prefix)
    }

    /// The bias: `[out]`, or `[d]` for a LayerNorm.
    pub fn bias(&self) -> String {
        format!("{}.bias", self.prefix)
    }
}

/// The tensor names of running statistics: mean and variance `[size]`, sample count (scalar).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RunningStats {
    /// Per-feature mean.
    pub mean: String,
    /// Per-feature variance.
    pub var: String,
    /// Samples seen (an i64 scalar).
    pub count: String,
}

/// One transformer encoder layer (post-norm, as PyTorch's `TransformerEncoderLayer`).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct TrunkLayer {
    /// Packed query, key and value projection `[3 d, d]`.
    pub in_proj: WeightBias,
    /// Attention output projection `[d, d]`.
    pub out_proj: WeightBias,
    /// Feed-forward expansion `[ff, d]`.
    pub ff0: WeightBias,
    /// Feed-forward contraction `[d, ff]`.
    pub ff1: WeightBias,
    /// LayerNorm after attention `[d]`.
    pub norm1: WeightBias,
    /// LayerNorm after the feed-forward block `[d]`.
    pub norm2: WeightBias,
}

/// Transformer layer `l`.
pub fn trunk_layer(l: usize) -> TrunkLayer {
    let p = format!("trunk.layers.{l}");
    let at = |name: &str| WeightBias {
        prefix: format!("{p}.{name}"),
    };
    TrunkLayer {
        in_proj: at("self_attn.in_proj"),
        out_proj: at("self_attn.out_proj"),
        ff0: at("ff.0"),
        ff1: at("ff.1"),
        norm1: at("norm1"),
        norm2: at("norm2"),
    }
}

/// What a tensor is, for an initialisation that treats each kind its own way.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Role {
    /// A linear layer's weight `[out, in]`; `action_output` marks the decoder's last layer.
    LinearWeight {
        /// Inputs of the layer.
        fan_in: usize,
        /// Whether this layer produces the action.
        action_output: bool,
    },
    /// A linear layer's bias `[out]`.
    LinearBias {
        /// Inputs of the layer.
        fan_in: usize,
    },
    /// The attention's packed query, key and value projection weight `[3 d, d]`.
    AttentionInWeight,
    /// The attention's packed projection bias `[3 d]`.
    AttentionInBias,
    /// A LayerNorm's scale `[d]`.
    LayerNormWeight,
    /// A LayerNorm's shift `[d]`.
    LayerNormBias,
    /// Running mean `[size]`.
    StatsMean,
    /// Running variance `[size]`.
    StatsVar,
    /// Running sample count (an i64 scalar).
    StatsCount,
}

/// One tensor a file must hold.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct TensorSpec {
    /// Its name.
    pub name: String,
    /// Its shape (empty for a scalar).
    pub shape: Vec<usize>,
    /// What it is.
    pub role: Role,
}

impl TensorSpec {
    /// Whether it holds floating-point values (every tensor but a sample count).
    pub fn is_float(&self) -> bool {
        self.role != Role::StatsCount
    }
}

fn push_mlp(out: &mut Vec<TensorSpec>, m: Module, input: usize, widths: &[usize]) {
    let mut fan_in = input;
    for (i, &w) in widths.iter().enumerate() {
        let l = m.mlp_layer(i);
        let action_output = m == Module::Decoder && i + 1 == widths.len();
        out.push(TensorSpec {
            name: l.weight(),
            shape: vec![w, fan_in],
            role: Role::LinearWeight {
                fan_in,
                action_output,
            },
        });
        out.push(TensorSpec {
            name: l.bias(),
            shape: vec![w],
            role: Role::LinearBias { fan_in },
        });
        fan_in = w;
    }
}

fn push_stats(out: &mut Vec<TensorSpec>, m: Module, size: usize) {
    let s = m.stats();
    out.push(TensorSpec {
        name: s.mean,
        shape: vec![size],
        role: Role::StatsMean,
    });
    out.push(TensorSpec {
        name: s.var,
        shape: vec![size],
        role: Role::StatsVar,
    });
    out.push(TensorSpec {
        name: s.count,
        shape: vec![],
        role: Role::StatsCount,
    });
}

/// Every tensor of a BFM with configuration `c`, in file order.
pub fn bfm_tensors(c: &BfmConfig) -> Vec<TensorSpec> {
    let mut out = Vec::new();
    for t in c.tokens.iter().filter(|t| t.kind != TokenKind::Task) {
        let m = Module::Token(t.kind);
        if t.normalized {
            push_stats(&mut out, m, t.input_size);
        }
        push_mlp(&mut out, m, t.input_size, &t.widths);
    }
    let tr = &c.transformer;
    let (d, ff) = (tr.d_model, tr.feed_forward);
    for l in 0..tr.layers {
        let names = trunk_layer(l);
        let mut push = |name: String, shape: Vec<usize>, role: Role| {
            out.push(TensorSpec { name, shape, role })
        };
        push(
            names.in_proj.weight(),
            vec![3 * d, d],
            Role::AttentionInWeight,
        );
        push(names.in_proj.bias(), vec![3 * d], Role::AttentionInBias);
        for (lin, o, i) in [
            (&names.out_proj, d, d),
            (&names.ff0, ff, d),
            (&names.ff1, d, ff),
        ] {
            push(
                lin.weight(),
                vec![o, i],
                Role::LinearWeight {
                    fan_in: i,
                    action_output: false,
                },
            );
            push(lin.bias(), vec![o], Role::LinearBias { fan_in: i });
        }
        for n in [&names.norm1, &names.norm2] {
            push(n.weight(), vec![d], Role::LayerNormWeight);
            push(n.bias(), vec![d], Role::LayerNormBias);
        }
    }
    push_mlp(&mut out, Module::Prior, d, &c.prior_widths);
    push_mlp(
        &mut out,
        Module::LatentEmbed,
        c.latent_size(),
        &c.latent_embed_widths,
    );
    push_stats(&mut out, Module::Decoder, c.self_obs_size());
    let mut dec = c.decoder_widths.clone();
    dec.push(c.action_size);
    push_mlp(&mut out, Module::Decoder, c.decoder_input_size(), &dec);
    out
}

/// Every tensor of a task encoder with configuration `c`, in file order.
pub fn encoder_tensors(c: &TaskEncoderConfig) -> Vec<TensorSpec> {
    let mut out = Vec::new();
    push_stats(&mut out, Module::TaskEncoder, c.input_size);
    push_mlp(&mut out, Module::TaskEncoder, c.input_size, &c.widths);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_follow_the_documented_layout() {
        assert_eq!(
            Module::Token(TokenKind::TargetPose).mlp_layer(2).weight(),
            "tokens.target_pose.mlp.2.weight"
        );
        assert_eq!(Module::TaskEncoder.stats().count, "norm.count");
        assert_eq!(Module::Decoder.stats().var, "decoder.norm.var");
        assert_eq!(trunk_layer(3).ff1.bias(), "trunk.layers.3.ff.1.bias");
        assert_eq!(trunk_layer(0).norm2.prefix, "trunk.layers.0.norm2");
    }

    #[test]
    fn every_name_is_unique_and_only_the_action_layer_is_marked() {
        let c = BfmConfig::masked_mimic_v1();
        let specs = bfm_tensors(&c);
        let names: std::collections::HashSet<_> = specs.iter().map(|s| &s.name).collect();
        assert_eq!(names.len(), specs.len());
        let marked: Vec<_> = specs
            .iter()
            .filter(|s| {
                matches!(
                    s.role,
                    Role::LinearWeight {
                        action_output: true,
                        ..
                    }
                )
            })
            .collect();
        assert_eq!(marked.len(), 1);
        assert_eq!(marked[0].shape[0], c.action_size);
    }
}
