//! The frozen model's layers with their hand-written backward passes to the input: linear and
//! ReLU MLP (LayerNorm and the ReLU are `ppo::dense`'s).

use super::*;

/// A linear layer `y = x W^T + b`, `W` row-major `[out, in]` (PyTorch layout).
pub(super) struct Linear {
    pub(super) w: Vec<f32>,
    pub(super) b: Vec<f32>,
    pub(super) inputs: usize,
    pub(super) outputs: usize,
}

impl Linear {
    pub(super) fn load(weights: &Weights, names: &schema::WeightBias) -> Result<Self> {
        let w = weights.values(&names.weight())?.to_vec();
        let b = weights.values(&names.bias())?.to_vec();
        let outputs = b.len();
        if outputs == 0 || w.len() % outputs != 0 {
            bail!(
                "`{}`: weight of {} values for {outputs} outputs",
                names.prefix,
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
    pub(super) fn forward(&self, x: &[f32], m: usize) -> Vec<f32> {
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
    pub(super) fn backward(&self, gy: &[f32], m: usize) -> Vec<f32> {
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
pub(super) fn bias_rows(b: &[f32], m: usize) -> Vec<f32> {
    let mut y = Vec::with_capacity(m * b.len());
    for _ in 0..m {
        y.extend_from_slice(b);
    }
    y
}

/// A ReLU MLP (no activation after the last layer), as `model::layers::Mlp`.
pub(super) struct Mlp {
    pub(super) layers: Vec<Linear>,
}

impl Mlp {
    pub(super) fn load(weights: &Weights, module: Module, layers: usize) -> Result<Self> {
        let layers = (0..layers)
            .map(|i| Linear::load(weights, &module.mlp_layer(i)))
            .collect::<Result<_>>()?;
        Ok(Mlp { layers })
    }

    /// Every layer's output (hidden ones after the ReLU); the last is the MLP's output.
    #[inline(always)]
    pub(super) fn forward(&self, x: &[f32], m: usize) -> Vec<Vec<f32>> {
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
    pub(super) fn backward_from(&self, outs: &[Vec<f32>], mut g: Vec<f32>, m: usize) -> Vec<f32> {
        for i in (1..self.layers.len()).rev() {
            g = self.layers[i].backward(&g, m);
            relu_backward(&mut g, &outs[i - 1]);
        }
        g
    }
}

pub(super) use crate::ppo::dense::{relu, relu_backward, LayerNorm};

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
