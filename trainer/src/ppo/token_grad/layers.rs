//! The frozen model's layers with their hand-written backward passes to the input: linear,
//! ReLU MLP and LayerNorm.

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

#[inline(always)]
pub(super) fn relu(x: &mut [f32]) {
    for v in x {
        *v = v.max(0.0);
    }
}

/// Zeroes `g` where the ReLU's output `y` is zero.
#[inline(always)]
pub(super) fn relu_backward(g: &mut [f32], y: &[f32]) {
    for (g, y) in g.iter_mut().zip(y) {
        if *y <= 0.0 {
            *g = 0.0;
        }
    }
}

/// LayerNorm over rows of `d` values; keeps the normalised values and inverse deviations.
pub(super) struct LayerNorm {
    pub(super) gamma: Vec<f32>,
    pub(super) beta: Vec<f32>,
    pub(super) eps: f32,
}

impl LayerNorm {
    pub(super) fn load(weights: &Weights, names: &schema::WeightBias, eps: f64) -> Result<Self> {
        Ok(LayerNorm {
            gamma: weights.values(&names.weight())?.to_vec(),
            beta: weights.values(&names.bias())?.to_vec(),
            eps: eps as f32,
        })
    }

    /// Normalises `u` in place to the layer's output; returns (normalised, 1/std per row).
    #[inline(always)]
    pub(super) fn forward(&self, u: &mut [f32]) -> (Vec<f32>, Vec<f32>) {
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
    pub(super) fn backward(&self, g: &mut [f32], normed: &[f32], rstd: &[f32]) {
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

pub(super) struct EncoderLayer {
    pub(super) in_proj: Linear,
    pub(super) out_proj: Linear,
    pub(super) ff0: Linear,
    pub(super) ff1: Linear,
    pub(super) norm1: LayerNorm,
    pub(super) norm2: LayerNorm,
}
