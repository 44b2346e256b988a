//! The frozen model's layers with their hand-written backward passes to the input: the ReLU
//! MLP and the loaders (the linear layer, LayerNorm and the ReLU are `ppo::dense`'s).

use super::*;

pub(super) use crate::ppo::dense::{bias_rows, Linear};

/// Loads a linear layer's weight and bias.
pub(super) fn load_linear(weights: &Weights, names: &schema::WeightBias) -> Result<Linear> {
    Linear::new(
        &names.prefix,
        weights.values(&names.weight())?.to_vec(),
        weights.values(&names.bias())?.to_vec(),
    )
}

/// A ReLU MLP (no activation after the last layer), as `model::layers::Mlp`.
pub(super) struct Mlp {
    pub(super) layers: Vec<Linear>,
}

impl Mlp {
    pub(super) fn load(weights: &Weights, module: Module, layers: usize) -> Result<Self> {
        let layers = (0..layers)
            .map(|i| load_linear(weights, &module.mlp_layer(i)))
            .collect::<Result<_>>()?;
        Ok(Mlp { layers })
    }

    /// Every layer's output (hidden ones after the ReLU); the last is the MLP's output.
    #[inline(always)]
    pub(super) fn forward(&self, x: &[f32], m: usize) -> Vec<Vec<f32>> {
        mlp_forward(&self.layers, x, m)
    }

    /// The gradient at the first layer's pre-activation from the gradient `g` at the output,
    /// given the outputs of [`Mlp::forward`].
    #[inline(always)]
    pub(super) fn backward_from(&self, outs: &[Vec<f32>], mut g: Vec<f32>, m: usize) -> Vec<f32> {
        for i in (1..self.layers.len()).rev() {
            g = self.layers[i].backward(&g, m);
            relu_backward(&mut g, &outs[i - 1]);
        }
        g
    }
}

pub(super) use crate::ppo::dense::{mlp_forward, relu, relu_backward, LayerNorm};

/// Loads a LayerNorm's gain and shift.
pub(super) fn load_norm(
    weights: &Weights,
    names: &schema::WeightBias,
    eps: f64,
) -> Result<LayerNorm> {
    Ok(LayerNorm {
        gamma: weights.values(&names.weight())?.to_vec(),
        beta: weights.values(&names.bias())?.to_vec(),
        eps: eps as f32,
    })
}

pub(super) struct EncoderLayer {
    pub(super) in_proj: Linear,
    pub(super) out_proj: Linear,
    pub(super) ff0: Linear,
    pub(super) ff1: Linear,
    pub(super) norm1: LayerNorm,
    pub(super) norm2: LayerNorm,
}
