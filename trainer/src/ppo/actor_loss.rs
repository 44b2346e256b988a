//! The actor's loss on a minibatch: PPO's clipped surrogate on the fixed-sigma Gaussian of the
//! action means, plus the bounds loss on the means. [`actor_loss`] computes it and its gradient
//! with respect to the means by hand (the path of the hand-written pass through the frozen BFM);
//! [`actor_loss_graph`] builds it in candle's graph (autograd policies). Both take advantages
//! already normalised ([`normalize_advantages`]).

use candle_core::{Device, Tensor, D};
use tasktokens_model::gaussian_log_prob;

/// Settings of the actor's loss.
#[derive(Clone, Copy, Debug)]
pub struct ActorLossConfig {
    /// Log standard deviation of every action dimension.
    pub log_sigma: f32,
    /// Surrogate clip epsilon.
    pub clip: f64,
    /// Weight of the bounds loss.
    pub bounds_coef: f64,
}

/// The parts of the actor's loss on one minibatch.
#[derive(Clone, Debug, Default)]
pub struct ActorLoss {
    /// `-mean(min(r A, clamp(r, 1 - eps, 1 + eps) A))`.
    pub policy: f64,
    /// `mean(sum(relu(mu - 1)^2 + relu(-1 - mu)^2))` (before its weight).
    pub bounds: f64,
    /// `log r` per sample.
    pub log_ratio: Vec<f32>,
}

/// Advantages normalised to zero mean and unit (unbiased) standard deviation.
pub fn normalize_advantages(adv: &mut [f32]) {
    let n = adv.len() as f64;
    let mean = adv.iter().map(|v| *v as f64).sum::<f64>() / n;
    let var = adv.iter().map(|v| (*v as f64 - mean).powi(2)).sum::<f64>() / (n - 1.0).max(1.0);
    let scale = 1.0 / (var.sqrt() + 1e-8);
    for v in adv {
        *v = ((*v as f64 - mean) * scale) as f32;
    }
}

/// The loss for means `mu` (`[m, a]`), sampled `actions` (`[m, a]`), the rollout's log
/// probabilities `old_lp` and normalised advantages `adv` (`[m]`), and its gradient with respect
/// to `mu` (the surrogate's minimum and clamp pass gradients as autograd's do: halved on a tie,
/// none outside the clamp).
pub fn actor_loss(
    mu: &[f32],
    actions: &[f32],
    old_lp: &[f32],
    adv: &[f32],
    cfg: ActorLossConfig,
) -> (ActorLoss, Vec<f32>) {
    let m = adv.len();
    let a = mu.len() / m.max(1);
    let sigma = (cfg.log_sigma as f64).exp() as f32;
    let c = a as f64 * (cfg.log_sigma as f64 + 0.5 * (2.0 * std::f64::consts::PI).ln());
    let (lo, hi) = ((1.0 - cfg.clip) as f32, (1.0 + cfg.clip) as f32);
    let mut loss = ActorLoss {
        log_ratio: Vec::with_capacity(m),
        ..ActorLoss::default()
    };
    let mut grad = vec![0.0; mu.len()];
    for i in 0..m {
        let (mu_i, act) = (&mu[i * a..(i + 1) * a], &actions[i * a..(i + 1) * a]);
        let sq: f32 = mu_i
            .iter()
            .zip(act)
            .map(|(mu, x)| ((x - mu) / sigma).powi(2))
            .sum();
        let lp = (-0.5 * sq) as f64 - c;
        let log_ratio = (lp as f32) - old_lp[i];
        let ratio = log_ratio.exp();
        loss.log_ratio.push(log_ratio);
        let (s1, s2) = (ratio * adv[i], ratio.clamp(lo, hi) * adv[i]);
        loss.policy -= s1.min(s2) as f64 / m as f64;
        let (share1, share2) = match s1.partial_cmp(&s2) {
            Some(std::cmp::Ordering::Less) => (1.0, 0.0),
            Some(std::cmp::Ordering::Greater) => (0.0, 1.0),
            _ => (0.5, 0.5),
        };
        let inside = if ratio > lo && ratio < hi { 1.0 } else { 0.0 };
        let g_ratio = -(share1 + share2 * inside) * adv[i] / m as f32;
        // d ratio / d mu = ratio * (x - mu) / sigma^2.
        let g_lp = g_ratio * ratio;
        let g = &mut grad[i * a..(i + 1) * a];
        for ((g, mu), x) in g.iter_mut().zip(mu_i).zip(act) {
            let over = (mu - 1.0).max(0.0);
            let under = (-mu - 1.0).max(0.0);
            loss.bounds += (over * over + under * under) as f64 / m as f64;
            let g_bounds = 2.0 * (over - under) / m as f32;
            *g = g_lp * (x - mu) / (sigma * sigma) + cfg.bounds_coef as f32 * g_bounds;
        }
    }
    (loss, grad)
}

/// The same loss in candle's graph, for means `mu` that carry one: the total to differentiate
/// and its parts.
pub fn actor_loss_graph(
    mu: &Tensor,
    actions: &[f32],
    old_lp: &[f32],
    adv: &[f32],
    cfg: ActorLossConfig,
) -> candle_core::Result<(Tensor, ActorLoss)> {
    let dev = Device::Cpu;
    let m = adv.len();
    let actions = Tensor::from_slice(actions, mu.shape(), &dev)?;
    let old_lp = Tensor::from_slice(old_lp, m, &dev)?;
    let adv = Tensor::from_slice(adv, m, &dev)?;
    let lp = gaussian_log_prob(mu, &actions, cfg.log_sigma).map_err(candle_core::Error::wrap)?;
    let log_ratio = (&lp - old_lp)?;
    let ratio = log_ratio.exp()?;
    let s1 = (&ratio * &adv)?;
    let s2 = (ratio.clamp(1.0 - cfg.clip, 1.0 + cfg.clip)? * &adv)?;
    let policy = s1.minimum(&s2)?.mean_all()?.neg()?;
    let bounds = ((mu - 1.0)?.relu()?.sqr()? + (mu.neg()? - 1.0)?.relu()?.sqr()?)?
        .sum(D::Minus1)?
        .mean_all()?;
    let total = (&policy + (&bounds * cfg.bounds_coef)?)?;
    let parts = ActorLoss {
        policy: policy.to_scalar::<f32>()? as f64,
        bounds: bounds.to_scalar::<f32>()? as f64,
        log_ratio: log_ratio.to_vec1()?,
    };
    Ok((total, parts))
}

#[cfg(test)]
mod tests {
    use candle_core::{Device, Var};

    use super::*;
    use crate::ppo::rng::SplitMix;

    /// The written-out loss and gradient are autograd's on the same minibatch, with samples
    /// inside and outside the clip range and means beyond the bounds.
    #[test]
    fn hand_written_loss_and_gradient_agree_with_autograd() {
        let (m, a) = (64, 5);
        let cfg = ActorLossConfig {
            log_sigma: -1.0,
            clip: 0.2,
            bounds_coef: 10.0,
        };
        let mut rng = SplitMix::new(4);
        let mu: Vec<f32> = (0..m * a).map(|_| rng.normal() * 0.8).collect();
        let actions: Vec<f32> = mu.iter().map(|v| v + 0.37 * rng.normal()).collect();
        // Old log-probabilities near the new ones, so that ratios fall on both sides of the clip.
        let var = Var::from_vec(mu.clone(), (m, a), &Device::Cpu).unwrap();
        let actions_t = Tensor::from_slice(&actions, (m, a), &Device::Cpu).unwrap();
        let lp: Vec<f32> = gaussian_log_prob(var.as_tensor(), &actions_t, cfg.log_sigma)
            .unwrap()
            .to_vec1()
            .unwrap();
        let old_lp: Vec<f32> = lp.iter().map(|v| v + rng.uniform(-0.5, 0.5)).collect();
        let mut adv: Vec<f32> = (0..m).map(|_| rng.normal()).collect();
        normalize_advantages(&mut adv);

        let (want_total, want) =
            actor_loss_graph(var.as_tensor(), &actions, &old_lp, &adv, cfg).unwrap();
        let want_grad: Vec<f32> = want_total
            .backward()
            .unwrap()
            .get(var.as_tensor())
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let (got, grad) = actor_loss(&mu, &actions, &old_lp, &adv, cfg);
        assert!(
            (got.policy - want.policy).abs() < 1e-5,
            "{} {}",
            got.policy,
            want.policy
        );
        assert!(
            (got.bounds - want.bounds).abs() < 1e-5,
            "{} {}",
            got.bounds,
            want.bounds
        );
        assert!(want.bounds > 0.0, "no mean beyond the bounds");
        let clipped = got
            .log_ratio
            .iter()
            .filter(|l| (l.exp() - 1.0).abs() > 0.2)
            .count();
        assert!(clipped > 5 && clipped < m - 5, "{clipped} of {m} clipped");
        for (g, w) in grad.iter().zip(&want_grad) {
            assert!(
                (g - w).abs() < 1e-5 * (1.0 + w.abs()),
                "gradient {g} against {w}"
            );
        }
    }

    #[test]
    fn normalised_advantages_have_zero_mean_and_unit_deviation() {
        let mut adv = vec![1.0f32, 2.0, 3.0, 6.0];
        normalize_advantages(&mut adv);
        let mean: f32 = adv.iter().sum::<f32>() / 4.0;
        let var: f32 = adv.iter().map(|v| (v - mean).powi(2)).sum::<f32>() / 3.0;
        assert!(mean.abs() < 1e-6 && (var - 1.0).abs() < 1e-5, "{adv:?}");
    }
}
