//! Attention with its hand-written backward pass: a layer's state-row attention, the first
//! layer's attention over the constant rows, and the vector helpers they share.

use super::*;

impl EncoderLayer {
    /// Rows of the packed input projection: queries 0, keys 1, values 2; `head`'s share.
    #[inline(always)]
    pub(super) fn proj_rows(&self, which: usize, head: usize, hd: usize) -> &[f32] {
        let d = self.in_proj.inputs;
        &self.in_proj.w[(which * d + head * hd) * d..]
    }

    /// Attention of the state row only over the rows `x` (`[n * t, d]`), with the keys and
    /// values folded into the query side: the scores are `(W_k,h^T q_h) . x_j` (the key bias
    /// adds the same to every score and cancels in the softmax) and the output is
    /// `W_v,h (sum_j a_hj x_j) + b_v,h`, about `4 d^2 + 2 T d` multiply-adds per sample instead
    /// of the `2 T d^2` of projecting every row. Returns the attention output `[n, d]`, the
    /// folded queries `[n, heads, d]` and the attention weights `[n, heads, t]`.
    #[inline(always)]
    pub(super) fn state_row_attention(
        &self,
        x: &[f32],
        bias: &[f32],
        (n, t, heads): (usize, usize, usize),
    ) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
        let d = self.in_proj.inputs;
        let hd = d / heads;
        let scale = 1.0 / (hd as f32).sqrt();
        let b = &self.in_proj.b;
        let mut q = bias_rows(&b[..d], n);
        gemm_nt(n, d, d, x, t * d, &self.in_proj.w, d, &mut q, d, true);
        let mut qk = vec![0.0; n * heads * d];
        for head in 0..heads {
            let w_k = self.proj_rows(1, head, hd);
            gemm_nn(
                n,
                hd,
                d,
                &q[head * hd..],
                d,
                w_k,
                d,
                &mut qk[head * d..],
                heads * d,
                false,
            );
        }
        let mut attn = vec![0.0; n * heads * t];
        let mut mixed = vec![0.0; n * heads * d];
        for s in 0..n {
            let z = &x[s * t * d..][..t * d];
            for head in 0..heads {
                let at = (s * heads + head) * t;
                let a = &mut attn[at..at + t];
                let qk = &qk[(s * heads + head) * d..][..d];
                for (j, a) in a.iter_mut().enumerate() {
                    *a = scale * dot(qk, &z[j * d..][..d]) + bias[s * t + j];
                }
                softmax(a);
                let m = &mut mixed[(s * heads + head) * d..][..d];
                for (j, a) in a.iter().enumerate() {
                    axpy(*a, &z[j * d..][..d], m);
                }
            }
        }
        let mut y = bias_rows(&b[2 * d..], n);
        for head in 0..heads {
            let w_v = self.proj_rows(2, head, hd);
            gemm_nt(
                n,
                d,
                hd,
                &mixed[head * d..],
                heads * d,
                w_v,
                d,
                &mut y[head * hd..],
                d,
                true,
            );
        }
        (y, qk, attn)
    }

    /// The gradient at the rows `x` of [`EncoderLayer::state_row_attention`] from the gradient
    /// `g_y` at its output and `g_res` at the state row's residual path.
    #[allow(clippy::too_many_arguments)]
    #[inline(always)]
    pub(super) fn state_row_attention_backward(
        &self,
        x: &[f32],
        qk: &[f32],
        attn: &[f32],
        g_y: &[f32],
        g_res: &[f32],
        (n, t, heads): (usize, usize, usize),
    ) -> Vec<f32> {
        let d = self.in_proj.inputs;
        let hd = d / heads;
        let scale = 1.0 / (hd as f32).sqrt();
        let mut g_mixed = vec![0.0; n * heads * d];
        for head in 0..heads {
            let w_v = self.proj_rows(2, head, hd);
            let g = &mut g_mixed[head * d..];
            gemm_nn(n, hd, d, &g_y[head * hd..], d, w_v, d, g, heads * d, false);
        }
        let mut g_x = vec![0.0; n * t * d];
        let mut g_qk = vec![0.0; n * heads * d];
        let mut g_a = vec![0.0; t];
        for s in 0..n {
            let z = &x[s * t * d..][..t * d];
            let g_z = &mut g_x[s * t * d..][..t * d];
            for head in 0..heads {
                let row = s * heads + head;
                let a = &attn[row * t..][..t];
                let g_m = &g_mixed[row * d..][..d];
                let mut dotsum = 0.0;
                for j in 0..t {
                    g_a[j] = dot(g_m, &z[j * d..][..d]);
                    dotsum += a[j] * g_a[j];
                }
                let qk = &qk[row * d..][..d];
                let g_qk = &mut g_qk[row * d..][..d];
                for j in 0..t {
                    let g_s = a[j] * (g_a[j] - dotsum) * scale;
                    let g_zj = &mut g_z[j * d..][..d];
                    axpy(a[j], g_m, g_zj);
                    axpy(g_s, qk, g_zj);
                    axpy(g_s, &z[j * d..][..d], g_qk);
                }
            }
        }
        let mut g_q = vec![0.0; n * d];
        for head in 0..heads {
            let w_k = self.proj_rows(1, head, hd);
            gemm_nt(
                n,
                d,
                hd,
                &g_qk[head * d..],
                heads * d,
                w_k,
                d,
                &mut g_q[head * hd..],
                d,
                false,
            );
        }
        gemm_nn(n, d, d, &g_q, d, &self.in_proj.w, d, &mut g_x, t * d, true);
        for s in 0..n {
            axpy(1.0, &g_res[s * d..][..d], &mut g_x[s * t * d..][..d]);
        }
        g_x
    }
}

impl TokenGradModel {
    /// One sample's first-layer attention of every row over the rows other than the task row,
    /// which do not change while PPO learns: mixed values `mix` (`[T, d]`) and log-sum-exp of
    /// the scores `lse` (`[T, heads]`), from the sample's projections `qkv` (`[T, 3d]`).
    pub(super) fn first_layer_constants(
        &self,
        qkv: &[f32],
        bias: &[f32],
        mix: &mut [f32],
        lse: &mut [f32],
    ) {
        let (t, d, h) = (self.tokens, self.d, self.heads);
        let hd = d / h;
        let scale = 1.0 / (hd as f32).sqrt();
        let mut a = vec![0.0; t];
        for i in (0..t).filter(|i| *i != self.task_row) {
            for head in 0..h {
                let q = &qkv[i * 3 * d + head * hd..][..hd];
                let mut max = f32::NEG_INFINITY;
                for j in (0..t).filter(|j| *j != self.task_row) {
                    let k = &qkv[j * 3 * d + d + head * hd..][..hd];
                    a[j] = scale * dot(q, k) + bias[j];
                    max = max.max(a[j]);
                }
                let m = &mut mix[i * d + head * hd..][..hd];
                if max == f32::NEG_INFINITY {
                    lse[i * h + head] = f32::NEG_INFINITY;
                    continue;
                }
                let mut sum = 0.0;
                for j in (0..t).filter(|j| *j != self.task_row) {
                    let e = (a[j] - max).exp();
                    sum += e;
                    axpy(e, &qkv[j * 3 * d + 2 * d + head * hd..][..hd], m);
                }
                for v in m.iter_mut() {
                    *v /= sum;
                }
                lse[i * h + head] = max + sum.ln();
            }
        }
    }

    /// The first layer's attention outputs of the first `q_rows` rows of each sample, where
    /// only the task row differs from [`Prepared`]: a row other than the task row mixes its
    /// constant part `mix` and the task row's value with the weight `sigmoid(s - lse)` of the
    /// task row's score `s`; the task row attends over all rows. From every row's projections
    /// `qkv` (`[n * T, 3d]`, the task rows' own); returns the outputs `[n * q_rows, d]`, the
    /// weights on the task row `[n, q_rows, heads]` and the task row's weights `[n, heads, T]`
    /// (empty when `q_rows` leaves the task row out).
    #[allow(clippy::too_many_arguments)]
    #[inline(always)]
    pub(super) fn first_layer_attention(
        &self,
        qkv: &[f32],
        mix: &[f32],
        lse: &[f32],
        bias: &[f32],
        n: usize,
        q_rows: usize,
    ) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
        let (t, d, h, tr) = (self.tokens, self.d, self.heads, self.task_row);
        let hd = d / h;
        let scale = 1.0 / (hd as f32).sqrt();
        let mut y = vec![0.0; n * q_rows * d];
        let mut weights = vec![0.0; n * q_rows * h];
        let task_rows = if tr < q_rows { n * h * t } else { 0 };
        let mut task_attn = vec![0.0; task_rows];
        for s in 0..n {
            let base = s * t * 3 * d;
            for head in 0..h {
                let k_task = &qkv[base + tr * 3 * d + d + head * hd..][..hd];
                let v_task = &qkv[base + tr * 3 * d + 2 * d + head * hd..][..hd];
                for i in (0..q_rows).filter(|i| *i != tr) {
                    let q = &qkv[base + i * 3 * d + head * hd..][..hd];
                    let z = scale * dot(q, k_task) + bias[s * t + tr] - lse[(s * t + i) * h + head];
                    let w = 1.0 / (1.0 + (-z).exp());
                    weights[(s * q_rows + i) * h + head] = w;
                    let c = &mix[(s * t + i) * d + head * hd..][..hd];
                    let yi = &mut y[(s * q_rows + i) * d + head * hd..][..hd];
                    for ((y, c), v) in yi.iter_mut().zip(c).zip(v_task) {
                        *y = c + w * (v - c);
                    }
                }
                if task_rows > 0 {
                    let sample = &qkv[base..base + t * 3 * d];
                    let a = &mut task_attn[(s * h + head) * t..][..t];
                    let yi = &mut y[(s * q_rows + tr) * d + head * hd..][..hd];
                    self.attend(sample, &bias[s * t..(s + 1) * t], tr, head, a, yi);
                }
            }
        }
        (y, weights, task_attn)
    }

    /// The gradient at the task rows' projections (`[n, 3d]`) from the gradient `g_y` at the
    /// outputs of [`TokenGradModel::first_layer_attention`].
    #[inline(always)]
    pub(super) fn first_layer_attention_backward(
        &self,
        tape: &FirstLayerTape,
        g_y: &[f32],
        n: usize,
        q_rows: usize,
    ) -> Vec<f32> {
        let (t, d, h, tr) = (self.tokens, self.d, self.heads, self.task_row);
        let hd = d / h;
        let scale = 1.0 / (hd as f32).sqrt();
        let qkv = &tape.qkv;
        let mut g_task = vec![0.0; n * 3 * d];
        let mut g_a = vec![0.0; t];
        for s in 0..n {
            let base = s * t * 3 * d;
            for head in 0..h {
                let v_task = &qkv[base + tr * 3 * d + 2 * d + head * hd..][..hd];
                let (g_q, g_kv) = g_task[s * 3 * d..][..3 * d].split_at_mut(d);
                let (g_k, g_v) = g_kv.split_at_mut(d);
                let g_q = &mut g_q[head * hd..][..hd];
                let g_k = &mut g_k[head * hd..][..hd];
                let g_v = &mut g_v[head * hd..][..hd];
                for i in (0..q_rows).filter(|i| *i != tr) {
                    let w = tape.weights[(s * q_rows + i) * h + head];
                    let gy = &g_y[(s * q_rows + i) * d + head * hd..][..hd];
                    let c = &tape.mix[(s * t + i) * d + head * hd..][..hd];
                    let g_w: f32 = gy
                        .iter()
                        .zip(v_task)
                        .zip(c)
                        .map(|((g, v), c)| g * (v - c))
                        .sum();
                    axpy(w, gy, g_v);
                    let g_z = g_w * w * (1.0 - w) * scale;
                    axpy(g_z, &qkv[base + i * 3 * d + head * hd..][..hd], g_k);
                }
                if !tape.task_attn.is_empty() {
                    let a = &tape.task_attn[(s * h + head) * t..][..t];
                    let gy = &g_y[(s * q_rows + tr) * d + head * hd..][..hd];
                    let mut dotsum = 0.0;
                    for j in 0..t {
                        g_a[j] = dot(gy, &qkv[base + j * 3 * d + 2 * d + head * hd..][..hd]);
                        dotsum += a[j] * g_a[j];
                    }
                    let q = &qkv[base + tr * 3 * d + head * hd..][..hd];
                    for j in 0..t {
                        let g_s = a[j] * (g_a[j] - dotsum) * scale;
                        axpy(g_s, &qkv[base + j * 3 * d + d + head * hd..][..hd], g_q);
                        if j == tr {
                            axpy(g_s, q, g_k);
                            axpy(a[j], gy, g_v);
                        }
                    }
                }
            }
        }
        g_task
    }

    /// Attention of the first `q_rows` rows of each sample over all of its rows, from every
    /// row's projections `qkv` (`[n * T, 3d]`): the outputs `[n * q_rows, d]` and the weights
    /// `[n, heads, q_rows, T]`.
    #[inline(always)]
    pub(super) fn projected_attention(
        &self,
        qkv: &[f32],
        bias: &[f32],
        n: usize,
        q_rows: usize,
    ) -> (Vec<f32>, Vec<f32>) {
        let (t, d, h) = (self.tokens, self.d, self.heads);
        let hd = d / h;
        let mut attn = vec![0.0; n * h * q_rows * t];
        let mut y = vec![0.0; n * q_rows * d];
        for s in 0..n {
            let sample = &qkv[s * t * 3 * d..(s + 1) * t * 3 * d];
            for head in 0..h {
                for i in 0..q_rows {
                    let a = &mut attn[((s * h + head) * q_rows + i) * t..][..t];
                    let yi = &mut y[(s * q_rows + i) * d + head * hd..][..hd];
                    self.attend(sample, &bias[s * t..(s + 1) * t], i, head, a, yi);
                }
            }
        }
        (y, attn)
    }

    /// Row `i`'s attention in `head` over one sample's rows, from the sample's projections
    /// `qkv` (`[T, 3d]`) and attention bias (`[T]`): the weights into `a` (`[T]`) and the
    /// weighted values added to `y` (`[hd]`).
    #[inline(always)]
    pub(super) fn attend(
        &self,
        qkv: &[f32],
        bias: &[f32],
        i: usize,
        head: usize,
        a: &mut [f32],
        y: &mut [f32],
    ) {
        let d = self.d;
        let hd = d / self.heads;
        let scale = 1.0 / (hd as f32).sqrt();
        let q = &qkv[i * 3 * d + head * hd..][..hd];
        for (j, a) in a.iter_mut().enumerate() {
            *a = scale * dot(q, &qkv[j * 3 * d + d + head * hd..][..hd]) + bias[j];
        }
        softmax(a);
        for (j, a) in a.iter().enumerate() {
            axpy(*a, &qkv[j * 3 * d + 2 * d + head * hd..][..hd], y);
        }
    }
}
