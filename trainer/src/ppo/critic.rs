//! The critic: an MLP on the normalised critic input that predicts the normalised value, with
//! its forward and its clipped value loss's gradients written out (no autograd graph).

use anyhow::Result;
use candle_core::backprop::GradStore;
use candle_core::Var;

use super::dense::{grad_store, init_layers, DenseMlp};
use super::rng::SplitMix;

/// The critic: an MLP on the normalised critic input, predicting the normalised value.
pub struct Critic {
    /// `(weight [in, out], bias)` per layer.
    pub layers: Vec<(Var, Var)>,
}

impl Critic {
    /// A freshly initialised critic.
    pub fn new(input: usize, widths: &[usize], seed: u64) -> Result<Self> {
        let mut rng = SplitMix::new(seed ^ 0xC817_1C00);
        let sizes: Vec<usize> = widths.iter().copied().chain([1]).collect();
        let layers = init_layers(&mut rng, input, &sizes, 1.0)?;
        Ok(Critic { layers })
    }

    /// The variables, weight then bias per layer.
    pub fn vars(&self) -> Vec<Var> {
        self.layers
            .iter()
            .flat_map(|(w, b)| [w.clone(), b.clone()])
            .collect()
    }

    /// Values `[rows]` for normalised inputs `x` (`[rows, in]`).
    pub fn values(&self, x: &[f32], rows: usize) -> Result<Vec<f32>> {
        let mut outs = DenseMlp::from_vars(&self.layers, false)?.forward(x, rows);
        Ok(outs.pop().unwrap_or_default())
    }

    /// The clipped value loss `0.5 mean(max((v - ret)^2, (v_clipped - ret)^2))`, with
    /// `v_clipped = old + clamp(v - old, -clip, clip)`, over inputs `x` (`[rows, in]`), and its
    /// gradients for the critic's variables.
    pub fn value_loss(
        &self,
        x: &[f32],
        old: &[f32],
        ret: &[f32],
        clip: f32,
    ) -> Result<(f64, GradStore)> {
        let rows = old.len();
        let mlp = DenseMlp::from_vars(&self.layers, false)?;
        let outs = mlp.forward(x, rows);
        let v = outs.last().expect("the critic has layers");
        let mut loss = 0.0f64;
        let mut g = vec![0.0f32; rows];
        for i in 0..rows {
            let delta = v[i] - old[i];
            let clipped = old[i] + delta.clamp(-clip, clip);
            let (e, ec) = (v[i] - ret[i], clipped - ret[i]);
            let (sq, sqc) = (e * e, ec * ec);
            loss += sq.max(sqc) as f64;
            // The gradient goes to the larger square (halved on a tie, as autograd's maximum);
            // the clipped one passes it on only inside the clamp.
            let (share, share_c) = match sq.partial_cmp(&sqc) {
                Some(std::cmp::Ordering::Greater) => (1.0, 0.0),
                Some(std::cmp::Ordering::Less) => (0.0, 1.0),
                _ => (0.5, 0.5),
            };
            let inside = if delta.abs() < clip { 1.0 } else { 0.0 };
            g[i] = (share * e + share_c * ec * inside) / rows as f32;
        }
        let grads = mlp.backward(x, &outs, g, rows);
        Ok((0.5 * loss / rows as f64, grad_store(&self.layers, grads)?))
    }
}

#[cfg(test)]
mod tests {
    use candle_core::{Device, Tensor};

    use super::Critic;
    use crate::ppo::policy::mlp_forward;
    use crate::ppo::rng::SplitMix;

    /// The written-out values, loss and gradients are candle autograd's on the same loss.
    #[test]
    fn value_loss_gradients_agree_with_autograd() {
        let (rows, input, clip) = (37, 11, 0.2f32);
        let critic = Critic::new(input, &[16, 8], 3).unwrap();
        let mut rng = SplitMix::new(9);
        let x: Vec<f32> = (0..rows * input).map(|_| rng.normal()).collect();
        let xt = Tensor::from_vec(x.clone(), (rows, input), &Device::Cpu).unwrap();
        let v: Vec<f32> = mlp_forward(&critic.layers, &xt)
            .unwrap()
            .squeeze(1)
            .unwrap()
            .to_vec1()
            .unwrap();
        let got_v = critic.values(&x, rows).unwrap();
        let dv = v
            .iter()
            .zip(&got_v)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f32::max);
        assert!(dv < 1e-5, "values differ by {dv}");
        // Old values near and far from the new ones, so that both clamp branches are taken.
        let old: Vec<f32> = v.iter().map(|v| v + rng.uniform(-0.5, 0.5)).collect();
        let ret: Vec<f32> = (0..rows).map(|_| rng.normal()).collect();
        let (loss, grads) = critic.value_loss(&x, &old, &ret, clip).unwrap();

        let t = |v: &[f32]| Tensor::from_vec(v.to_vec(), rows, &Device::Cpu).unwrap();
        let (old_t, ret_t) = (t(&old), t(&ret));
        let vt = mlp_forward(&critic.layers, &xt)
            .unwrap()
            .squeeze(1)
            .unwrap();
        let clipped = (&old_t + (&vt - &old_t).unwrap().clamp(-clip, clip).unwrap()).unwrap();
        let want = ((&vt - &ret_t).unwrap().sqr().unwrap())
            .maximum(&(&clipped - &ret_t).unwrap().sqr().unwrap())
            .unwrap()
            .mean_all()
            .unwrap()
            * 0.5;
        let want = want.unwrap();
        let want_grads = want.backward().unwrap();
        let want_loss = want.to_scalar::<f32>().unwrap() as f64;
        assert!(
            (loss - want_loss).abs() < 1e-6,
            "loss {loss} against {want_loss}"
        );
        let mut largest = 0.0f32;
        for var in critic.vars() {
            let a: Vec<f32> = grads
                .get(var.as_tensor())
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1()
                .unwrap();
            let b: Vec<f32> = want_grads
                .get(var.as_tensor())
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1()
                .unwrap();
            for (a, b) in a.iter().zip(&b) {
                assert!((a - b).abs() < 1e-5, "gradient {a} against {b}");
                largest = largest.max(b.abs());
            }
        }
        assert!(largest > 1e-3, "gradients vanish ({largest})");
    }
}
