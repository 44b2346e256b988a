//! The post-norm transformer encoder trunk (PyTorch `TransformerEncoderLayer` with
//! `norm_first=False`, ReLU, no dropout) with key-padding masks.

use candle_core::{Tensor, D};

use crate::error::Result;
use crate::layers::{LayerNorm, Linear, Params};
use tasktokens_runtime::config::TransformerSpec;
use tasktokens_runtime::format::schema;

/// Multi-head self-attention with a packed q/k/v projection.
#[derive(Clone, Debug)]
pub struct SelfAttention {
    in_proj: Linear,
    out_proj: Linear,
    heads: usize,
}

impl SelfAttention {
    /// Applies attention to `x` `[B, T, d]`; `bias` `[B, T]` is 0 for visible keys and -inf for
    /// masked ones.
    pub fn forward(&self, x: &Tensor, bias: Option<&Tensor>) -> Result<Tensor> {
        let (b, t, d) = x.dims3()?;
        let hd = d / self.heads;
        let qkv = self.in_proj.forward(x)?; // [B, T, 3d]
        let split = |i: usize| -> Result<Tensor> {
            Ok(qkv
                .narrow(2, i * d, d)?
                .reshape((b, t, self.heads, hd))?
                .transpose(1, 2)?
                .contiguous()?)
        };
        let (q, k, v) = (split(0)?, split(1)?, split(2)?);
        let scale = 1.0 / (hd as f64).sqrt();
        let mut scores = (q.matmul(&k.t()?)? * scale)?; // [B, H, T, T]
        if let Some(bias) = bias {
            scores = scores.broadcast_add(&bias.reshape((b, 1, 1, t))?)?;
        }
        let attn = candle_nn::ops::softmax(&scores, D::Minus1)?;
        let y = attn.matmul(&v)?.transpose(1, 2)?.reshape((b, t, d))?;
        self.out_proj.forward(&y)
    }
}

/// One post-norm encoder layer.
#[derive(Clone, Debug)]
pub struct EncoderLayer {
    attn: SelfAttention,
    ff0: Linear,
    ff1: Linear,
    norm1: LayerNorm,
    norm2: LayerNorm,
}

impl EncoderLayer {
    /// Loads transformer layer `index`.
    pub fn new(p: &mut Params, spec: &TransformerSpec, index: usize) -> Result<Self> {
        let names = schema::trunk_layer(index);
        Ok(EncoderLayer {
            attn: SelfAttention {
                in_proj: Linear::new(p, &names.in_proj)?,
                out_proj: Linear::new(p, &names.out_proj)?,
                heads: spec.heads,
            },
            ff0: Linear::new(p, &names.ff0)?,
            ff1: Linear::new(p, &names.ff1)?,
            norm1: LayerNorm::new(p, &names.norm1, spec.layer_norm_eps)?,
            norm2: LayerNorm::new(p, &names.norm2, spec.layer_norm_eps)?,
        })
    }

    /// `x = LN1(x + attn(x)); x = LN2(x + W2 relu(W1 x))`.
    pub fn forward(&self, x: &Tensor, bias: Option<&Tensor>) -> Result<Tensor> {
        let x = self.norm1.forward(&(x + self.attn.forward(x, bias)?)?)?;
        let ff = self.ff1.forward(&self.ff0.forward(&x)?.relu()?)?;
        self.norm2.forward(&(x + ff)?)
    }
}

/// The stack of encoder layers.
#[derive(Clone, Debug)]
pub struct Transformer {
    layers: Vec<EncoderLayer>,
}

impl Transformer {
    /// Loads every layer of `spec`.
    pub fn new(p: &mut Params, spec: &TransformerSpec) -> Result<Self> {
        let layers = (0..spec.layers)
            .map(|l| EncoderLayer::new(p, spec, l))
            .collect::<Result<_>>()?;
        Ok(Transformer { layers })
    }

    /// Runs all layers over `x` `[B, T, d]`.
    pub fn forward(&self, x: &Tensor, bias: Option<&Tensor>) -> Result<Tensor> {
        let mut h = x.clone();
        for l in &self.layers {
            h = l.forward(&h, bias)?;
        }
        Ok(h)
    }
}
