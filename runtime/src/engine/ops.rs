//! Row operations of the engine: running-statistics normalisation, fused residual + LayerNorm,
//! and attention over one character's visible tokens (masked tokens are never in the sequence).
//! Every reduction has a fixed order over the row's own data (16 lane accumulators then a fixed
//! tree for LayerNorm; in order for attention), so results depend only on that data.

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
fn dot(a: &[f32], b: &[f32]) -> f32 {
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

/// Lanes of a score row: the key count is rounded up to this for the transposed keys.
const KEY_LANES: usize = 8;

/// Rows of one attention operand: row `i`'s `hd` values are `data[i * ld + off..][..hd]`.
#[derive(Clone, Copy)]
pub(crate) struct Rows<'a> {
    pub data: &'a [f32],
    pub ld: usize,
    pub off: usize,
}

impl Rows<'_> {
    #[inline]
    fn row(&self, i: usize, hd: usize) -> &[f32] {
        let s = i * self.ld + self.off;
        &self.data[s..s + hd]
    }
}

/// Scratch of [`attend_head`] for up to `max_keys` keys of `hd` values.
pub(crate) struct AttendScratch {
    /// Keys transposed: `[hd][padded keys]`.
    keys_t: Vec<f32>,
    scores: Vec<f32>,
}

impl AttendScratch {
    pub(crate) fn new(max_keys: usize, hd: usize) -> Self {
        let padded = max_keys.div_ceil(KEY_LANES) * KEY_LANES;
        AttendScratch {
            keys_t: vec![0.0; hd * padded],
            scores: vec![0.0; padded],
        }
    }
}

/// One attention head of one character: for each of the `nq` queries, `out_i =
/// softmax(q_i . k_j * scale) v_j` over the `t` keys, written at `out[i * ldo + o_off..][..hd]`.
///
/// Fixed order, whatever the CPU: each score is four partial sums over the head's dimensions
/// (`c mod 4`) added pairwise (the keys are transposed once per head so that scores are computed
/// `KEY_LANES` keys at a time); the softmax total runs over the keys in order; each output is the
/// sum of two partial sums over even and odd keys. Compiled for AVX2 where the CPU has it: the
/// same operations in the same order, so the same bits.
#[allow(clippy::too_many_arguments)]
pub(crate) fn attend_head(
    queries: Rows<'_>,
    nq: usize,
    keys: Rows<'_>,
    values: Rows<'_>,
    t: usize,
    hd: usize,
    scale: f32,
    scratch: &mut AttendScratch,
    out: &mut [f32],
    ldo: usize,
    o_off: usize,
) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2.
        unsafe {
            return attend_head_avx2(
                queries, nq, keys, values, t, hd, scale, scratch, out, ldo, o_off,
            );
        }
    }
    attend_head_impl(
        queries, nq, keys, values, t, hd, scale, scratch, out, ldo, o_off,
    )
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[allow(clippy::too_many_arguments)]
unsafe fn attend_head_avx2(
    queries: Rows<'_>,
    nq: usize,
    keys: Rows<'_>,
    values: Rows<'_>,
    t: usize,
    hd: usize,
    scale: f32,
    scratch: &mut AttendScratch,
    out: &mut [f32],
    ldo: usize,
    o_off: usize,
) {
    attend_head_impl(
        queries, nq, keys, values, t, hd, scale, scratch, out, ldo, o_off,
    )
}

/// `e^x` from IEEE additions and multiplications only (Cephes' single-precision polynomial, about
/// 1 ulp from the correctly rounded value), so that it vectorises and gives the same bits on every
/// CPU, unlike the platform's `expf`. Arguments below -87.3 (results below the smallest normal
/// float) give `e^-87.3`; NaN stays NaN. Used for the softmax, whose arguments are at most 0.
#[inline(always)]
fn exp_fixed(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    // 1.5 * 2^23: adding and subtracting it rounds to the nearest integer.
    const ROUND: f32 = 12_582_912.0;
    let x = if x < -87.3 { -87.3 } else { x };
    let x = if x > 88.0 { 88.0 } else { x };
    let n = (x * LOG2E + ROUND) - ROUND;
    let r = (x - n * LN2_HI) - n * LN2_LO;
    let p = 1.987_569_1e-4;
    let p = p * r + 1.398_199_9e-3;
    let p = p * r + 8.333_452e-3;
    let p = p * r + 4.166_579_6e-2;
    let p = p * r + 0.166_666_65;
    let p = p * r + 0.5;
    let y = p * (r * r) + r + 1.0;
    // 2^n through the exponent field (n is within [-126, 127] here; NaN gives 0, y stays NaN).
    y * f32::from_bits(((n as i32 + 127) as u32) << 23)
}

/// Value dimensions accumulated at once (kept in registers over all keys).
const VALUE_LANES: usize = 16;

#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn attend_head_impl(
    queries: Rows<'_>,
    nq: usize,
    keys: Rows<'_>,
    values: Rows<'_>,
    t: usize,
    hd: usize,
    scale: f32,
    scratch: &mut AttendScratch,
    out: &mut [f32],
    ldo: usize,
    o_off: usize,
) {
    let tp = t.div_ceil(KEY_LANES) * KEY_LANES;
    let kt = &mut scratch.keys_t[..hd * tp];
    for j in 0..t {
        for (c, &v) in keys.row(j, hd).iter().enumerate() {
            kt[c * tp + j] = v;
        }
    }
    for c in 0..hd {
        kt[c * tp + t..(c + 1) * tp].fill(0.0);
    }
    let scores = &mut scratch.scores[..tp];
    for i in 0..nq {
        let q = queries.row(i, hd);
        for (jb, block) in scores.chunks_exact_mut(KEY_LANES).enumerate() {
            // Four partial sums over the dimensions c = 0, 1, 2, 3 (mod 4), then (0 + 1) + (2 + 3):
            // four independent chains instead of one.
            let key = |c: usize| -> &[f32; KEY_LANES] {
                kt[c * tp + jb * KEY_LANES..c * tp + (jb + 1) * KEY_LANES]
                    .try_into()
                    .expect("one block")
            };
            let mut acc = [[0f32; KEY_LANES]; 4];
            let quads = hd / 4 * 4;
            for c0 in (0..quads).step_by(4) {
                for (p, accp) in acc.iter_mut().enumerate() {
                    let qc = q[c0 + p];
                    for (a, &kv) in accp.iter_mut().zip(key(c0 + p)) {
                        *a += qc * kv;
                    }
                }
            }
            for (c, &qc) in q.iter().enumerate().skip(quads) {
                for (a, &kv) in acc[0].iter_mut().zip(key(c)) {
                    *a += qc * kv;
                }
            }
            for (l, out) in block.iter_mut().enumerate() {
                *out = (acc[0][l] + acc[1][l]) + (acc[2][l] + acc[3][l]);
            }
        }
        let mut max = f32::NEG_INFINITY;
        for s in scores[..t].iter_mut() {
            *s *= scale;
            max = max.max(*s);
        }
        // Every lane, padding included (its value is never used): whole blocks vectorise.
        for block in scores.chunks_exact_mut(KEY_LANES) {
            for s in block.iter_mut() {
                *s = exp_fixed(*s - max);
            }
        }
        let scores = &mut scores[..t];
        let mut total = 0.0;
        for s in scores.iter() {
            total += *s;
        }
        for s in scores.iter_mut() {
            *s /= total;
        }
        let o = &mut out[i * ldo + o_off..i * ldo + o_off + hd];
        let full = hd / VALUE_LANES * VALUE_LANES;
        for c0 in (0..full).step_by(VALUE_LANES) {
            // Two partial sums over even and odd keys, then their sum.
            let value = |j: usize| -> &[f32; VALUE_LANES] {
                values.row(j, hd)[c0..c0 + VALUE_LANES]
                    .try_into()
                    .expect("full chunk")
            };
            let mut acc = [[0f32; VALUE_LANES]; 2];
            let pairs = t / 2 * 2;
            for j0 in (0..pairs).step_by(2) {
                for (p, accp) in acc.iter_mut().enumerate() {
                    let w = scores[j0 + p];
                    for (a, &x) in accp.iter_mut().zip(value(j0 + p)) {
                        *a += w * x;
                    }
                }
            }
            for (j, &w) in scores.iter().enumerate().skip(pairs) {
                for (a, &x) in acc[0].iter_mut().zip(value(j)) {
                    *a += w * x;
                }
            }
            for (l, out) in o[c0..c0 + VALUE_LANES].iter_mut().enumerate() {
                *out = acc[0][l] + acc[1][l];
            }
        }
        if full < hd {
            let o = &mut o[full..];
            o.fill(0.0);
            for (j, &p) in scores.iter().enumerate() {
                for (a, &x) in o.iter_mut().zip(&values.row(j, hd)[full..]) {
                    *a += p * x;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::exp_fixed;

    #[test]
    fn exp_fixed_is_within_two_ulp_of_expf_where_softmax_uses_it() {
        let mut worst = 0u32;
        let mut x = -87.0f32;
        while x <= 0.0 {
            let (got, want) = (exp_fixed(x), x.exp());
            let ulp = got.to_bits().abs_diff(want.to_bits());
            assert!(ulp <= 2, "exp({x}) = {got}, expf {want}: {ulp} ulp");
            worst = worst.max(ulp);
            x += 0.001_37;
        }
        assert_eq!(exp_fixed(0.0), 1.0);
        assert!(exp_fixed(-1000.0) > 0.0 && exp_fixed(-1000.0) < 1e-37);
        assert!(exp_fixed(f32::NAN).is_nan());
        eprintln!("worst {worst} ulp");
    }
}
