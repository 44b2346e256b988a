//! Building blocks of the differentiable model: parameters, Linear, MLP, running-statistics
//! normalisation and LayerNorm. Only composed candle ops are used, so gradients flow through every
//! block (candle's fused layer norm and softmax have no backward pass).

use candle_core::{DType, Device, Tensor, Var};

use crate::error::{Error, Result};
use tasktokens_runtime::format::schema::{self, Module};
use tasktokens_runtime::format::Weights;

/// Where a model's parameters come from: frozen constants, or trainable `Var`s collected for an
/// optimiser.
pub struct Params<'a> {
    weights: &'a Weights,
    device: Device,
    trainable: bool,
    vars: Vec<(String, Var)>,
}

impl<'a> Params<'a> {
    /// Parameters read from `weights`; `trainable` turns them into `Var`s (normalisation
    /// statistics always stay constant).
    pub fn new(weights: &'a Weights, device: &Device, trainable: bool) -> Self {
        Params {
            weights,
            device: device.clone(),
            trainable,
            vars: Vec::new(),
        }
    }

    /// The device tensors are created on.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// A constant tensor with the stored shape.
    pub fn constant(&self, name: &str) -> Result<Tensor> {
        let w = self
            .weights
            .get(name)
            .ok_or_else(|| Error::tensor(name, "missing"))?;
        let v = self.weights.values(name)?;
        Ok(Tensor::from_slice(v, w.shape.as_slice(), &self.device)?)
    }

    /// A parameter: a `Var` when trainable, else a constant.
    pub fn param(&mut self, name: &str) -> Result<(Tensor, bool)> {
        let t = self.constant(name)?;
        if self.trainable {
            let var = Var::from_tensor(&t)?;
            let tensor = var.as_tensor().clone();
            self.vars.push((name.to_string(), var));
            Ok((tensor, true))
        } else {
            Ok((t, false))
        }
    }

    /// The trainable variables created so far, with their tensor names.
    pub fn into_vars(self) -> Vec<(String, Var)> {
        self.vars
    }
}

/// `y = x W^T + b` with `W` stored `[out, in]`.
///
/// The input's leading dimensions are flattened into rows so that one matrix product serves the
/// whole batch, and a trainable bias is added as `ones[rows, 1] b[1, out]`. Both keep candle's
/// backward pass on matrix products: a `broadcast_matmul` would produce one weight gradient per
/// batch entry and reduce them, and a broadcast bias reduces its gradient over the rows with
/// candle's single-threaded strided sum, which together took most of a distillation step.
#[derive(Clone, Debug)]
pub struct Linear {
    /// `W^T`, `[in, out]`: contiguous for frozen weights, a transposed view of the `Var` otherwise.
    weight_t: Tensor,
    bias: Tensor,
    /// The bias is trained (a `Var`).
    bias_is_var: bool,
}

impl Linear {
    /// Loads the layer's weight and bias.
    pub fn new(p: &mut Params, names: &schema::WeightBias) -> Result<Self> {
        let (w, is_var) = p.param(&names.weight())?;
        let (bias, bias_is_var) = p.param(&names.bias())?;
        // A view keeps sharing the Var's storage, so optimiser updates stay visible.
        let weight_t = if is_var { w.t()? } else { w.t()?.contiguous()? };
        Ok(Linear {
            weight_t,
            bias,
            bias_is_var,
        })
    }

    /// Applies the layer to `[..., in]`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let dims = x.dims().to_vec();
        let (inputs, outputs) = self.weight_t.dims2()?;
        let rows = x.elem_count() / inputs.max(1);
        let flat = if x.rank() == 2 {
            x.clone()
        } else {
            x.reshape((rows, inputs))?
        };
        let y = flat.matmul(&self.weight_t)?;
        let y = if self.bias_is_var {
            let ones = Tensor::ones((rows, 1), y.dtype(), y.device())?;
            (y + ones.matmul(&self.bias.reshape((1, outputs))?)?)?
        } else {
            y.broadcast_add(&self.bias)?
        };
        if x.rank() == 2 {
            return Ok(y);
        }
        let mut out = dims;
        *out.last_mut().expect("rank > 2") = outputs;
        Ok(y.reshape(out)?)
    }
}

/// Linear layers with ReLU between them (none after the last).
#[derive(Clone, Debug)]
pub struct Mlp {
    layers: Vec<Linear>,
}

impl Mlp {
    /// Loads the first `layers` layers of `module`'s MLP.
    pub fn new(p: &mut Params, module: Module, layers: usize) -> Result<Self> {
        let layers = (0..layers)
            .map(|i| Linear::new(p, &module.mlp_layer(i)))
            .collect::<Result<_>>()?;
        Ok(Mlp { layers })
    }

    /// Applies the MLP to `[..., in]`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mut h = x.clone();
        for (i, l) in self.layers.iter().enumerate() {
            h = l.forward(&h)?;
            if i + 1 < self.layers.len() {
                h = h.relu()?;
            }
        }
        Ok(h)
    }
}

/// Frozen running-statistics normalisation: `clamp((x - mean) / sqrt(var + eps), ±clamp)`.
#[derive(Clone, Debug)]
pub struct RunningNorm {
    mean: Tensor,
    std: Tensor,
    clamp: Option<f32>,
}

impl RunningNorm {
    /// Loads `module`'s running mean and variance (always constants).
    pub fn new(p: &Params, module: Module, eps: f32, clamp: Option<f32>) -> Result<Self> {
        let stats = module.stats();
        let mean = p.constant(&stats.mean)?;
        let var: Vec<f32> = p.constant(&stats.var)?.to_vec1()?;
        Ok(RunningNorm {
            std: Self::std_of(&var, eps, mean.device())?,
            mean,
            clamp,
        })
    }

    /// From plain statistics (on the CPU).
    pub fn from_stats(mean: &[f32], var: &[f32], eps: f32, clamp: Option<f32>) -> Result<Self> {
        let dev = candle_core::Device::Cpu;
        Ok(RunningNorm {
            mean: Tensor::from_slice(mean, mean.len(), &dev)?,
            std: Self::std_of(var, eps, &dev)?,
            clamp,
        })
    }

    /// `sqrt(var + eps)` in f32, as the engine computes it, so that both normalise bit for bit
    /// alike.
    fn std_of(var: &[f32], eps: f32, dev: &candle_core::Device) -> Result<Tensor> {
        let std: Vec<f32> = var.iter().map(|v| (v + eps).sqrt()).collect();
        Ok(Tensor::from_vec(std, var.len(), dev)?)
    }

    /// Normalises `[..., n]`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let y = x.broadcast_sub(&self.mean)?.broadcast_div(&self.std)?;
        Ok(match self.clamp {
            Some(c) => y.clamp(-c, c)?,
            None => y,
        })
    }
}

/// LayerNorm over the last dimension, composed from differentiable ops.
///
/// Trainable gain and bias are spread over the rows as `ones[rows, 1] w[1, d]` (see [`Linear`]:
/// their gradients then come from matrix products instead of candle's strided row sums).
#[derive(Clone, Debug)]
pub struct LayerNorm {
    weight: Tensor,
    bias: Tensor,
    eps: f64,
    trainable: bool,
}

impl LayerNorm {
    /// Loads the scale and shift.
    pub fn new(p: &mut Params, names: &schema::WeightBias, eps: f64) -> Result<Self> {
        let (weight, trainable) = p.param(&names.weight())?;
        let (bias, _) = p.param(&names.bias())?;
        Ok(LayerNorm {
            weight,
            bias,
            eps,
            trainable,
        })
    }

    /// Normalises `[..., d]`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let last = x.rank() - 1;
        let mean = x.mean_keepdim(last)?;
        let centered = x.broadcast_sub(&mean)?;
        let var = centered.sqr()?.mean_keepdim(last)?;
        let y = centered.broadcast_div(&(var + self.eps)?.sqrt()?)?;
        if !self.trainable {
            return Ok(y.broadcast_mul(&self.weight)?.broadcast_add(&self.bias)?);
        }
        let d = self.weight.elem_count();
        let dims = y.dims().to_vec();
        let rows = y.elem_count() / d.max(1);
        let ones = Tensor::ones((rows, 1), y.dtype(), y.device())?;
        let spread = |p: &Tensor| ones.matmul(&p.reshape((1, d))?);
        let y = ((y.reshape((rows, d))? * spread(&self.weight)?)? + spread(&self.bias)?)?;
        Ok(y.reshape(dims)?)
    }
}

/// Converts a `[B, n]` visibility tensor (1 = visible, 0 = masked; any dtype) into an additive
/// attention bias (0 or -inf) in f32.
pub fn visibility_bias(visible: &Tensor) -> Result<Tensor> {
    let v = visible.to_dtype(DType::F32)?;
    let zeros = v.zeros_like()?;
    let ninf = Tensor::full(f32::NEG_INFINITY, v.shape(), v.device())?;
    Ok(v.gt(0.5)?.where_cond(&zeros, &ninf)?)
}
