//! Learning-rate schedules of the actor: rl_games' adaptive rule on a KL target and an optional
//! linear warm-up. Both are options: the authors train task tokens at a fixed rate
//! (ProtoMotions' `ppo.yaml`: actor 2e-5, critic 1e-4, no scheduler).

use serde::{Deserialize, Serialize};

/// rl_games' `AdaptiveScheduler`: after each minibatch, divide the learning rate by `factor`
/// when the policy moved more than twice the KL target, multiply it when it moved less than
/// half, and keep it within `[min_lr, max_lr]`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct AdaptiveLr {
    /// The KL divergence per minibatch the rule steers towards.
    pub kl_target: f64,
    /// Factor of each change (rl_games: 1.5).
    pub factor: f64,
    /// Smallest learning rate (rl_games: 1e-6).
    pub min_lr: f64,
    /// Largest learning rate (rl_games: 1e-2).
    pub max_lr: f64,
}

impl AdaptiveLr {
    /// The rule with rl_games' factor and bounds around `kl_target`.
    pub fn new(kl_target: f64) -> Self {
        AdaptiveLr {
            kl_target,
            factor: 1.5,
            min_lr: 1e-6,
            max_lr: 1e-2,
        }
    }

    /// The learning rate after a minibatch that moved the policy by `kl`.
    pub fn next(&self, lr: f64, kl: f64) -> f64 {
        if kl > 2.0 * self.kl_target {
            (lr / self.factor).max(self.min_lr)
        } else if kl < 0.5 * self.kl_target {
            (lr * self.factor).min(self.max_lr)
        } else {
            lr
        }
    }
}

/// Scale of the learning rate in update `update` (0-based) of a linear warm-up over `updates`
/// updates: `(update + 1) / updates`, then 1; always 1 without a warm-up.
pub fn warmup_scale(update: u64, updates: u64) -> f64 {
    if updates == 0 {
        1.0
    } else {
        ((update + 1) as f64 / updates as f64).min(1.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_adaptive_rule_moves_by_its_factor_only_outside_the_band_and_stays_in_bounds() {
        let s = AdaptiveLr::new(0.008);
        assert_eq!(s.next(1e-4, 0.008), 1e-4);
        assert_eq!(s.next(1e-4, 0.0159), 1e-4);
        assert_eq!(s.next(1e-4, 0.0041), 1e-4);
        assert!((s.next(1e-4, 0.02) - 1e-4 / 1.5).abs() < 1e-18);
        assert!((s.next(1e-4, 0.001) - 1.5e-4).abs() < 1e-18);
        assert_eq!(s.next(1.1e-6, 1.0), 1e-6);
        assert_eq!(s.next(9e-3, 0.0), 1e-2);
        // A run of quiet minibatches climbs geometrically to the ceiling.
        let mut lr = 1e-5;
        for _ in 0..30 {
            lr = s.next(lr, 0.0);
        }
        assert_eq!(lr, 1e-2);
    }

    #[test]
    fn the_warmup_rises_linearly_then_holds() {
        assert_eq!(warmup_scale(0, 0), 1.0);
        assert_eq!(warmup_scale(7, 0), 1.0);
        assert_eq!(warmup_scale(0, 4), 0.25);
        assert_eq!(warmup_scale(2, 4), 0.75);
        assert_eq!(warmup_scale(3, 4), 1.0);
        assert_eq!(warmup_scale(100, 4), 1.0);
    }
}
