//! Adam with its moments kept in plain vectors, so that a training checkpoint can store and
//! restore them exactly (candle's optimiser keeps its state private).

use candle_core::backprop::GradStore;
use candle_core::{Tensor, Var};

/// Adam (no weight decay) over a list of variables.
pub struct Adam {
    vars: Vec<Var>,
    /// First moments, one per variable.
    pub m: Vec<Tensor>,
    /// Second moments, one per variable.
    pub v: Vec<Tensor>,
    /// Steps taken.
    pub t: u64,
    /// Learning rate.
    pub lr: f64,
    /// Per variable, a factor on `lr` (1 for all unless [`Self::set_lr_scales`]).
    lr_scales: Vec<f32>,
    beta1: f64,
    beta2: f64,
    eps: f64,
}

impl Adam {
    /// Adam with betas (0.9, 0.999) and eps 1e-8.
    pub fn new(vars: Vec<Var>, lr: f64) -> candle_core::Result<Self> {
        let m = vars
            .iter()
            .map(|v| v.zeros_like())
            .collect::<candle_core::Result<_>>()?;
        let v = vars
            .iter()
            .map(|v| v.zeros_like())
            .collect::<candle_core::Result<_>>()?;
        let lr_scales = vec![1.0; vars.len()];
        Ok(Adam {
            vars,
            m,
            v,
            t: 0,
            lr,
            lr_scales,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
        })
    }

    /// The optimised variables.
    pub fn vars(&self) -> &[Var] {
        &self.vars
    }

    /// Sets each variable's factor on the learning rate (e.g. a fine-tuned BFM's weights slower
    /// than the task encoder's).
    ///
    /// # Panics
    /// When `scales` has another length than the variables.
    pub fn set_lr_scales(&mut self, scales: Vec<f32>) {
        assert_eq!(
            scales.len(),
            self.vars.len(),
            "one learning-rate scale per variable"
        );
        self.lr_scales = scales;
    }

    /// Each variable's gradient in `grads` as plain values.
    fn gradients(&self, grads: &GradStore) -> candle_core::Result<Vec<Option<Vec<f32>>>> {
        self.vars
            .iter()
            .map(|var| {
                grads
                    .get(var.as_tensor())
                    .map(|g| g.flatten_all()?.to_vec1::<f32>())
                    .transpose()
            })
            .collect()
    }

    /// One update; gradients are scaled down so their global norm is at most `max_norm`.
    /// Returns the gradient norm before clipping. The arithmetic runs on plain vectors (one pass
    /// per variable, no intermediate tensors); the moments stay tensors for checkpoints.
    pub fn step(&mut self, grads: &GradStore, max_norm: f64) -> candle_core::Result<f64> {
        let gradients = self.gradients(grads)?;
        let norm = norm(&gradients);
        let scale = if norm > max_norm && norm > 0.0 {
            (max_norm / norm) as f32
        } else {
            1.0
        };
        self.t += 1;
        let bc1 = (1.0 - self.beta1.powi(self.t as i32)) as f32;
        let bc2 = (1.0 - self.beta2.powi(self.t as i32)) as f32;
        let (b1, b2) = (self.beta1 as f32, self.beta2 as f32);
        let eps = self.eps as f32;
        for (i, (var, g)) in self.vars.iter().zip(gradients).enumerate() {
            let Some(g) = g else {
                continue;
            };
            let lr = self.lr as f32 * self.lr_scales[i];
            let values = |t: &Tensor| t.flatten_all()?.to_vec1::<f32>();
            let mut w = values(var.as_tensor())?;
            let mut m = values(&self.m[i])?;
            let mut v = values(&self.v[i])?;
            for (((w, m), v), g) in w.iter_mut().zip(&mut m).zip(&mut v).zip(&g) {
                let g = g * scale;
                *m = b1 * *m + (1.0 - b1) * g;
                *v = b2 * *v + (1.0 - b2) * g * g;
                *w -= lr * (*m / bc1) / ((*v / bc2).sqrt() + eps);
            }
            let shape = var.shape().clone();
            let device = var.device().clone();
            var.set(&Tensor::from_vec(w, shape.clone(), &device)?)?;
            self.m[i] = Tensor::from_vec(m, shape.clone(), &device)?;
            self.v[i] = Tensor::from_vec(v, shape, &device)?;
        }
        Ok(norm)
    }
}

/// Global L2 norm of the gradients present.
fn norm(gradients: &[Option<Vec<f32>>]) -> f64 {
    gradients
        .iter()
        .flatten()
        .flat_map(|g| g.iter().map(|v| (*v as f64) * (*v as f64)))
        .sum::<f64>()
        .sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn moments_keep_no_backward_graph() {
        let w = Var::from_vec(vec![1f32, -2.0, 3.0], 3, &Device::Cpu).unwrap();
        let mut opt = Adam::new(vec![w.clone()], 0.1).unwrap();
        for _ in 0..3 {
            let loss = (w.as_tensor() * w.as_tensor()).unwrap().sum_all().unwrap();
            opt.step(&loss.backward().unwrap(), 10.0).unwrap();
        }
        // A moment that tracked its ops would hold every step's graph alive.
        assert!(!opt.m[0].track_op() && !opt.v[0].track_op());
        let after = w.as_tensor().to_vec1::<f32>().unwrap();
        assert!(
            after[0] < 1.0 && after[1] > -2.0 && after[2] < 3.0,
            "{after:?}"
        );
    }

    /// Adam's first step moves every weight by the learning rate against its gradient's sign
    /// (bias-corrected moments), whatever the gradient's scale, and reports the unclipped norm.
    #[test]
    fn first_step_moves_each_weight_by_the_learning_rate() {
        let w = Var::from_vec(vec![1f32, -2.0, 3.0], 3, &Device::Cpu).unwrap();
        let mut opt = Adam::new(vec![w.clone()], 0.1).unwrap();
        let loss = (w.as_tensor() * w.as_tensor()).unwrap().sum_all().unwrap();
        let norm = opt.step(&loss.backward().unwrap(), 1.0).unwrap();
        assert!(
            (norm - (4.0f64 + 16.0 + 36.0).sqrt()).abs() < 1e-5,
            "{norm}"
        );
        let after = w.as_tensor().to_vec1::<f32>().unwrap();
        for (a, want) in after.iter().zip([0.9f32, -1.9, 2.9]) {
            assert!((a - want).abs() < 1e-5, "{after:?}");
        }
        // The first moment holds the clipped gradient (norm 1): 0.1 * g / |g|.
        let m = opt.m[0].to_vec1::<f32>().unwrap();
        for (m, g) in m.iter().zip([2.0f32, -4.0, 6.0]) {
            assert!((m - 0.1 * g / 56f32.sqrt()).abs() < 1e-6, "{m}");
        }
    }

    /// A variable's learning-rate scale scales its step (a fine-tuned BFM's weights slower than
    /// the encoder's); the others keep the learning rate.
    #[test]
    fn a_variables_learning_rate_scale_scales_its_step() {
        let a = Var::from_vec(vec![1f32, -2.0], 2, &Device::Cpu).unwrap();
        let b = Var::from_vec(vec![3f32, -4.0], 2, &Device::Cpu).unwrap();
        let mut opt = Adam::new(vec![a.clone(), b.clone()], 0.1).unwrap();
        opt.set_lr_scales(vec![1.0, 0.25]);
        let loss = ((a.as_tensor() * a.as_tensor()).unwrap().sum_all().unwrap()
            + (b.as_tensor() * b.as_tensor()).unwrap().sum_all().unwrap())
        .unwrap();
        opt.step(&loss.backward().unwrap(), 1e9).unwrap();
        let moved = |v: &Var, before: [f32; 2]| -> Vec<f32> {
            let after = v.as_tensor().to_vec1::<f32>().unwrap();
            after
                .iter()
                .zip(before)
                .map(|(x, y)| (x - y).abs())
                .collect()
        };
        for d in moved(&a, [1.0, -2.0]) {
            assert!((d - 0.1).abs() < 1e-5, "{d}");
        }
        for d in moved(&b, [3.0, -4.0]) {
            assert!((d - 0.025).abs() < 1e-5, "{d}");
        }
    }
}
