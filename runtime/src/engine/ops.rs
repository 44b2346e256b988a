//! Row operations of the engine: running-statistics normalisation, fused residual + LayerNorm,
//! and masked-free attention over one character's visible tokens. Every reduction uses a fixed
//! order (16 lane accumulators, then a fixed tree), so results depend only on the row's own data.

/// Frozen running-statistics normalisation `clamp((x - mean) / sqrt(var + eps), ±clamp)`.
pub(crate) struct Norm {
    mean: Vec<f32>,
    std: Vec<f32>,
    clamp: Option<f32>,
}

impl Norm {
    /// From the stored mean and variance.
    pub(crate) fn new(mean: &[f32], var: &[f32], eps: f32, clamp: Option<f32>) -> Self {
        Norm {
            mean: mean.to_vec(),
            std: var.iter().map(|v| (v + eps).sqrt()).collect(),
            clamp,
        }
    }

    /// Normalises `x` into `out` (same length as the statistics).
    #[inline]
    pub(crate) fn apply(&self, x: &[f32], out: &mut [f32]) {
        match self.clamp {
            None => {
                for (((o, &v), &m), &s) in out.iter_mut().zip(x).zip(&self.mean).zip(&self.std) {
                    *o = (v - m) / s;
                }
            }
            Some(c) => {
                for (((o, &v), &m), &s) in out.iter_mut().zip(x).zip(&self.mean).zip(&self.std) {
                    *o = ((v - m) / s).clamp(-c, c);
                }
            }
        }
    }
}

const LANES: usize = 16;

#[inline(always)]
fn tree(acc: [f32; LANES]) -> f32 {
    let mut a = acc;
    let mut w = LANES / 2;
    while w > 0 {
        for i in 0..w {
            a[i] += a[i + w];
        }
        w /= 2;
    }
    a[0]
}

/// Sum of `x` in a fixed order.
#[inline]
fn sum(x: &[f32]) -> f32 {
    let mut acc = [0f32; LANES];
    let chunks = x.chunks_exact(LANES);
    let rest = chunks.remainder();
    for c in chunks {
        for i in 0..LANES {
            acc[i] += c[i];
        }
    }
    let mut s = tree(acc);
    for v in rest {
        s += v;
    }
    s
}

/// Dot product in a fixed order.
#[inline]
pub(crate) fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0f32; LANES];
    let ca = a.chunks_exact(LANES);
    let cb = b.chunks_exact(LANES);
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for i in 0..LANES {
            acc[i] += x[i] * y[i];
        }
    }
    let mut s = tree(acc);
    for (x, y) in ra.iter().zip(rb) {
        s += x * y;
    }
    s
}

/// `h = LayerNorm(h + add) * weight + bias` for one row (the composed form of the candle model:
/// mean, centred, mean of squares, division by `sqrt(var + eps)`).
#[inline]
pub(crate) fn add_layer_norm(h: &mut [f32], add: &[f32], weight: &[f32], bias: &[f32], eps: f32) {
    let d = h.len() as f32;
    for (x, a) in h.iter_mut().zip(add) {
        *x += a;
    }
    let mean = sum(h) / d;
    for x in h.iter_mut() {
        *x -= mean;
    }
    let var = dot(h, h) / d;
    let s = (var + eps).sqrt();
    for ((x, w), b) in h.iter_mut().zip(weight).zip(bias) {
        *x = *x / s * w + b;
    }
}

/// One attention head for one query: `out = softmax(q . k_j * scale) v_j` over `t` keys, where key
/// `j` is `kv[j * ld + k_off ..]` and its value `kv[j * ld + v_off ..]`. `scores` holds `t` values.
#[allow(clippy::too_many_arguments)]
#[inline]
pub(crate) fn attend(
    q: &[f32],
    kv: &[f32],
    ld: usize,
    k_off: usize,
    v_off: usize,
    t: usize,
    scale: f32,
    scores: &mut [f32],
    out: &mut [f32],
) {
    let hd = q.len();
    let scores = &mut scores[..t];
    let mut max = f32::NEG_INFINITY;
    for (j, s) in scores.iter_mut().enumerate() {
        let k = &kv[j * ld + k_off..j * ld + k_off + hd];
        *s = dot(q, k) * scale;
        max = max.max(*s);
    }
    let mut total = 0.0;
    for s in scores.iter_mut() {
        *s = (*s - max).exp();
        total += *s;
    }
    out.fill(0.0);
    for (j, s) in scores.iter().enumerate() {
        let p = s / total;
        let v = &kv[j * ld + v_off..j * ld + v_off + hd];
        for (o, x) in out.iter_mut().zip(v) {
            *o += p * x;
        }
    }
}
