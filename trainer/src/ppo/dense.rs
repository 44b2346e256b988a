//! Dense layers on plain slices: the strided matrix product behind the hand-written passes
//! (`token_grad` through the frozen BFM, the critic's training) and a ReLU MLP whose forward
//! and backward (weight gradients included) are written out.

use candle_core::backprop::GradStore;
use candle_core::{Device, Tensor, Var};

use super::rng::SplitMix;

/// `c[m, n] (+)= a[m, k] * b[k, n]` with `a`'s rows `rsa` apart, `b[i, j]` at `i * rsb + j * csb`
/// and `c`'s rows `rsc` apart (columns of `a` and `c` contiguous).
#[allow(clippy::too_many_arguments)]
pub(crate) fn gemm(
    (m, k, n): (usize, usize, usize),
    a: &[f32],
    rsa: usize,
    b: &[f32],
    (rsb, csb): (usize, usize),
    c: &mut [f32],
    rsc: usize,
    accumulate: bool,
) {
    if m == 0 || n == 0 || k == 0 {
        return;
    }
    assert!(a.len() > (m - 1) * rsa + k - 1, "gemm: `a` too small");
    assert!(
        b.len() > (k - 1) * rsb + (n - 1) * csb,
        "gemm: `b` too small"
    );
    assert!(c.len() > (m - 1) * rsc + n - 1, "gemm: `c` too small");
    // SAFETY: the asserts above keep every index the strides reach inside the slices.
    unsafe {
        sgemm(
            (m, k, n),
            (a.as_ptr(), rsa as isize, 1),
            (b.as_ptr(), rsb as isize, csb as isize),
            (c.as_mut_ptr(), rsc as isize, 1),
            accumulate,
        )
    }
}

/// `c (+)= a * b` for `[m, k] x [k, n]` with each matrix given as (pointer, row stride, column
/// stride), one thread (the callers run in parallel already).
///
/// # Safety
/// Every index the strides reach must lie inside the matrices' allocations.
unsafe fn sgemm(
    (m, k, n): (usize, usize, usize),
    (a, rsa, csa): (*const f32, isize, isize),
    (b, rsb, csb): (*const f32, isize, isize),
    (c, rsc, csc): (*mut f32, isize, isize),
    accumulate: bool,
) {
    gemm::gemm(
        m,
        n,
        k,
        c,
        csc,
        rsc,
        accumulate,
        a,
        csa,
        rsa,
        b,
        csb,
        rsb,
        1.0f32,
        1.0f32,
        false,
        false,
        false,
        gemm::Parallelism::None,
    )
}

/// `c[m, n] (+)= a[m, k] * w[n, k]^T`, `w` row-major with row stride `rsw` (a layer's forward).
#[allow(clippy::too_many_arguments)]
pub(crate) fn gemm_nt(
    m: usize,
    k: usize,
    n: usize,
    a: &[f32],
    rsa: usize,
    w: &[f32],
    rsw: usize,
    c: &mut [f32],
    rsc: usize,
    accumulate: bool,
) {
    gemm((m, k, n), a, rsa, w, (1, rsw), c, rsc, accumulate)
}

/// `c[m, k] (+)= g[m, n] * w[n, k]`, `w` row stride `rsw` (a layer's input gradient).
#[allow(clippy::too_many_arguments)]
pub(crate) fn gemm_nn(
    m: usize,
    n: usize,
    k: usize,
    g: &[f32],
    rsg: usize,
    w: &[f32],
    rsw: usize,
    c: &mut [f32],
    rsc: usize,
    accumulate: bool,
) {
    gemm((m, n, k), g, rsg, w, (rsw, 1), c, rsc, accumulate)
}

/// `c[k, n] (+)= x[m, k]^T * g[m, n]` (a layer's weight gradient in `[in, out]` layout), all
/// row-major and contiguous.
pub(crate) fn gemm_tn(
    (m, k, n): (usize, usize, usize),
    x: &[f32],
    g: &[f32],
    c: &mut [f32],
    accumulate: bool,
) {
    if m == 0 || n == 0 || k == 0 {
        return;
    }
    assert!(
        x.len() >= m * k && g.len() >= m * n && c.len() >= k * n,
        "gemm_tn: too small"
    );
    // SAFETY: the assert above keeps every index inside the slices.
    unsafe {
        sgemm(
            (k, m, n),
            (x.as_ptr(), 1, k as isize),
            (g.as_ptr(), n as isize, 1),
            (c.as_mut_ptr(), n as isize, 1),
            accumulate,
        )
    }
}

/// The gradients of an MLP's `(weight, bias)` variables (from [`DenseMlp::backward`], same
/// layout) as candle's gradient store, for the optimiser.
pub fn grad_store(
    layers: &[(Var, Var)],
    grads: Vec<(Vec<f32>, Vec<f32>)>,
) -> candle_core::Result<GradStore> {
    let mut store = GradStore::default();
    insert_grads(&mut store, layers, grads)?;
    Ok(store)
}

/// Adds an MLP's `(weight, bias)` gradients to `store` (see [`grad_store`]).
pub fn insert_grads(
    store: &mut GradStore,
    layers: &[(Var, Var)],
    grads: Vec<(Vec<f32>, Vec<f32>)>,
) -> candle_core::Result<()> {
    for ((w, b), (g_w, g_b)) in layers.iter().zip(grads) {
        store.insert(w.as_tensor(), Tensor::from_vec(g_w, w.shape(), w.device())?);
        store.insert(b.as_tensor(), Tensor::from_vec(g_b, b.shape(), b.device())?);
    }
    Ok(())
}

/// Fresh `(weight [in, out], bias)` variables of an MLP from `fan_in` through `sizes`, each
/// layer uniform in +-1/sqrt(fan_in) as PyTorch initialises it (weights, then biases, drawn
/// from `rng`), the last layer scaled by `last_scale`.
pub fn init_layers(
    rng: &mut SplitMix,
    mut fan_in: usize,
    sizes: &[usize],
    last_scale: f32,
) -> candle_core::Result<Vec<(Var, Var)>> {
    let mut layers = Vec::with_capacity(sizes.len());
    for (k, &out) in sizes.iter().enumerate() {
        let bound = 1.0 / (fan_in as f32).sqrt();
        let scale = if k + 1 == sizes.len() {
            last_scale
        } else {
            1.0
        };
        let w: Vec<f32> = (0..out * fan_in)
            .map(|_| rng.uniform(-bound, bound) * scale)
            .collect();
        let b: Vec<f32> = (0..out)
            .map(|_| rng.uniform(-bound, bound) * scale)
            .collect();
        layers.push((
            Var::from_vec(w, (fan_in, out), &Device::Cpu)?,
            Var::from_vec(b, out, &Device::Cpu)?,
        ));
        fan_in = out;
    }
    Ok(layers)
}

/// A ReLU MLP (no activation after the last layer).
pub struct DenseMlp {
    /// `(weight, bias [out])` per layer, the weight row-major `[in, out]`, or `[out, in]`
    /// (PyTorch's layout) where `out_in`.
    pub layers: Vec<(Vec<f32>, Vec<f32>)>,
    /// Whether the weights are `[out, in]`.
    pub out_in: bool,
}

impl DenseMlp {
    /// The current values of `(weight, bias)` variables per layer.
    pub fn from_vars(layers: &[(Var, Var)], out_in: bool) -> candle_core::Result<Self> {
        let values = |v: &Var| v.as_tensor().flatten_all()?.to_vec1::<f32>();
        let layers = layers
            .iter()
            .map(|(w, b)| Ok((values(w)?, values(b)?)))
            .collect::<candle_core::Result<_>>()?;
        Ok(DenseMlp { layers, out_in })
    }

    fn width(&self, i: usize) -> (usize, usize) {
        let out = self.layers[i].1.len();
        (self.layers[i].0.len() / out, out)
    }

    /// Every layer's output for `x` (`[m, in]`), hidden ones after the ReLU; the last is the
    /// MLP's output.
    pub fn forward(&self, x: &[f32], m: usize) -> Vec<Vec<f32>> {
        let mut outs: Vec<Vec<f32>> = Vec::with_capacity(self.layers.len());
        for (i, (w, b)) in self.layers.iter().enumerate() {
            let (inputs, out) = self.width(i);
            let mut y = Vec::with_capacity(m * out);
            for _ in 0..m {
                y.extend_from_slice(b);
            }
            let input = outs.last().map_or(x, |v| v.as_slice());
            gemm(
                (m, inputs, out),
                input,
                inputs,
                w,
                if self.out_in { (1, inputs) } else { (out, 1) },
                &mut y,
                out,
                true,
            );
            if i + 1 < self.layers.len() {
                for v in &mut y {
                    *v = v.max(0.0);
                }
            }
            outs.push(y);
        }
        outs
    }

    /// The weight and bias gradients (in the weights' layout) of a loss whose gradient at the
    /// output is `g` (`[m, out]`), given the input `x` and the outputs of [`DenseMlp::forward`].
    pub fn backward(
        &self,
        x: &[f32],
        outs: &[Vec<f32>],
        mut g: Vec<f32>,
        m: usize,
    ) -> Vec<(Vec<f32>, Vec<f32>)> {
        let mut grads = Vec::with_capacity(self.layers.len());
        for i in (0..self.layers.len()).rev() {
            let (inputs, out) = self.width(i);
            let input = if i == 0 { x } else { &outs[i - 1] };
            let mut g_w = vec![0.0; inputs * out];
            if self.out_in {
                gemm_tn((m, out, inputs), &g, input, &mut g_w, false);
            } else {
                gemm_tn((m, inputs, out), input, &g, &mut g_w, false);
            }
            let mut g_b = vec![0.0; out];
            for row in g.chunks_exact(out) {
                for (b, v) in g_b.iter_mut().zip(row) {
                    *b += v;
                }
            }
            grads.push((g_w, g_b));
            if i > 0 {
                let mut g_in = vec![0.0; m * inputs];
                let w = &self.layers[i].0;
                gemm(
                    (m, out, inputs),
                    &g,
                    out,
                    w,
                    if self.out_in { (inputs, 1) } else { (1, out) },
                    &mut g_in,
                    inputs,
                    false,
                );
                for (g, y) in g_in.iter_mut().zip(input) {
                    if *y <= 0.0 {
                        *g = 0.0;
                    }
                }
                g = g_in;
            }
        }
        grads.reverse();
        grads
    }
}

/// Softmax of the scores `a` in place (minus their maximum first).
#[inline(always)]
pub(crate) fn softmax(a: &mut [f32]) {
    let max = a.iter().fold(f32::NEG_INFINITY, |m, v| m.max(*v));
    let mut sum = 0.0;
    for v in a.iter_mut() {
        *v = (*v - max).exp();
        sum += *v;
    }
    for v in a.iter_mut() {
        *v /= sum;
    }
}

/// Dot product with eight independent accumulators (a plain f32 sum is not vectorised: its
/// order is fixed).
#[inline(always)]
pub(crate) fn dot(a: &[f32], b: &[f32]) -> f32 {
    let n = a.len().min(b.len());
    let mut acc = [0f32; 8];
    let (ac, bc) = (a[..n].chunks_exact(8), b[..n].chunks_exact(8));
    let tail: f32 = ac
        .remainder()
        .iter()
        .zip(bc.remainder())
        .map(|(x, y)| x * y)
        .sum();
    for (x, y) in ac.zip(bc) {
        for k in 0..8 {
            acc[k] += x[k] * y[k];
        }
    }
    acc.iter().sum::<f32>() + tail
}

/// `y += alpha x`.
#[inline(always)]
pub(crate) fn axpy(alpha: f32, x: &[f32], y: &mut [f32]) {
    for (y, x) in y.iter_mut().zip(x) {
        *y += alpha * x;
    }
}

/// A linear layer `y = x W^T + b`, `W` row-major `[out, in]` (PyTorch layout): the hand-written
/// passes' one implementation (`token_grad` through the frozen BFM, `weight_grad` with its
/// weights' gradients).
pub(crate) struct Linear {
    pub(crate) w: Vec<f32>,
    pub(crate) b: Vec<f32>,
    pub(crate) inputs: usize,
    pub(crate) outputs: usize,
}

impl Linear {
    /// The layer of weight `w` and bias `b`; fails, naming the layer `prefix`, when the weight
    /// is not a whole number of rows of the bias's length.
    pub(crate) fn new(prefix: &str, w: Vec<f32>, b: Vec<f32>) -> anyhow::Result<Self> {
        let outputs = b.len();
        if outputs == 0 || !w.len().is_multiple_of(outputs) {
            anyhow::bail!(
                "`{prefix}`: weight of {} values for {outputs} outputs",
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
    pub(crate) fn forward(&self, x: &[f32], m: usize) -> Vec<f32> {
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

    /// The input gradient `gx[m, in] = gy[m, out] W`.
    #[inline(always)]
    pub(crate) fn backward(&self, gy: &[f32], m: usize) -> Vec<f32> {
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

impl AsRef<Linear> for Linear {
    fn as_ref(&self) -> &Linear {
        self
    }
}

/// `m` copies of the bias `b`, one per row.
#[inline(always)]
pub(crate) fn bias_rows(b: &[f32], m: usize) -> Vec<f32> {
    let mut y = Vec::with_capacity(m * b.len());
    for _ in 0..m {
        y.extend_from_slice(b);
    }
    y
}

/// Every layer's output of a ReLU MLP of `layers` (no activation after the last) for `x`
/// (`[m, in]`), hidden ones after the ReLU; the last is the MLP's output.
#[inline(always)]
pub(crate) fn mlp_forward<L: AsRef<Linear>>(layers: &[L], x: &[f32], m: usize) -> Vec<Vec<f32>> {
    let mut outs: Vec<Vec<f32>> = Vec::with_capacity(layers.len());
    for (i, l) in layers.iter().enumerate() {
        let mut y = l
            .as_ref()
            .forward(outs.last().map_or(x, |v| v.as_slice()), m);
        if i + 1 < layers.len() {
            relu(&mut y);
        }
        outs.push(y);
    }
    outs
}

/// ReLU in place.
#[inline(always)]
pub(crate) fn relu(x: &mut [f32]) {
    for v in x {
        *v = v.max(0.0);
    }
}

/// Zeroes `g` where the ReLU's output `y` is zero.
#[inline(always)]
pub(crate) fn relu_backward(g: &mut [f32], y: &[f32]) {
    for (g, y) in g.iter_mut().zip(y) {
        if *y <= 0.0 {
            *g = 0.0;
        }
    }
}

/// LayerNorm over rows of `d` values (`gamma.len()`), as PyTorch's: the hand-written passes'
/// one implementation.
pub(crate) struct LayerNorm {
    pub(crate) gamma: Vec<f32>,
    pub(crate) beta: Vec<f32>,
    pub(crate) eps: f32,
}

impl LayerNorm {
    /// Normalises `u` in place to the layer's output; returns (normalised, 1/std per row).
    #[inline(always)]
    pub(crate) fn forward(&self, u: &mut [f32]) -> (Vec<f32>, Vec<f32>) {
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

    /// Turns the output gradient `g` into the input's (in place), given [`LayerNorm::forward`]'s
    /// normalised values and inverse deviations; adds the gain's and shift's gradients to
    /// `params` where given.
    #[inline(always)]
    pub(crate) fn backward(
        &self,
        g: &mut [f32],
        normed: &[f32],
        rstd: &[f32],
        params: Option<(&mut [f32], &mut [f32])>,
    ) {
        let d = self.gamma.len();
        if let Some((g_gamma, g_beta)) = params {
            for (grow, nrow) in g.chunks_exact(d).zip(normed.chunks_exact(d)) {
                for j in 0..d {
                    g_gamma[j] += grow[j] * nrow[j];
                    g_beta[j] += grow[j];
                }
            }
        }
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

/// Adds the gradients `b` to `a`, tensor by tensor (same layout).
pub(crate) fn add_gradients(a: &mut [Vec<f32>], b: Vec<Vec<f32>>) {
    for (x, y) in a.iter_mut().zip(b) {
        for (x, y) in x.iter_mut().zip(y) {
            *x += y;
        }
    }
}
