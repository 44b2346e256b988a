//! A task token fitted to imitate the task's joint-conditioning prompt, as a start for PPO
//! (`train --token-start imitate`).
//!
//! On states of the task, the frozen BFM's action means with the encoder's token (and no
//! prompt) are pulled towards its means under the prompt (and no token) by Adam on their mean
//! squared difference; the gradient flows through the frozen model into the encoder only, by
//! the same hand-written pass PPO uses. The first round's states come from the prompted model,
//! later rounds' from the student itself (DAgger), both acting with the policy's Gaussian noise
//! so that the states are those PPO will see. The environments are not reset between rounds:
//! a round continues the episodes the previous one was in.

use anyhow::{bail, Context, Result};

use super::adam::Adam;
use super::env::{ObsSpec, VecEnv};
use super::policy::{FrozenBfmPolicy, Policy, TaskTokensPolicy};
use super::rng::SplitMix;

/// Settings of [`imitate_prompt`].
#[derive(Clone, Debug, PartialEq)]
pub struct ImitateConfig {
    /// Rounds of (rollout, fit).
    pub rounds: usize,
    /// Steps per environment in each round's rollout.
    pub horizon: usize,
    /// Passes over each round's samples.
    pub epochs: usize,
    /// Samples per Adam step.
    pub minibatch: usize,
    /// Adam's learning rate.
    pub lr: f64,
    /// Gradient clipping (global norm).
    pub max_grad_norm: f64,
    /// Seed of the action noise and the minibatch order.
    pub seed: u64,
}

impl ImitateConfig {
    /// Environment steps the imitation takes with `num_envs` environments.
    pub fn env_steps(&self, num_envs: usize) -> u64 {
        (self.rounds * self.horizon * num_envs) as u64
    }
}

/// What one round of [`imitate_prompt`] did.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct RoundStats {
    /// Round number, from 1.
    pub round: usize,
    /// Environment steps taken so far, this round's included.
    pub env_steps: u64,
    /// Who acted in the rollout: `prompt` (the teacher) or `token` (the student).
    pub actor: &'static str,
    /// Mean reward per step of the rollout.
    pub reward: f64,
    /// Mean squared difference of the means (per action value) over the round's first epoch.
    pub mse_first: f64,
    /// The same over its last epoch.
    pub mse_last: f64,
}

/// Fits `student`'s encoder (its trainable variables) so that its actions imitate `teacher`'s
/// on `env`, which observes the prompt (layout `env.obs_spec()`, read by `teacher`);
/// `student_spec` is the layout `student` reads (the same fields without the prompt's).
/// Calls `report` after every round. Returns the environment steps taken.
///
/// A student that keeps running input statistics ([`TaskTokensPolicy::with_running_norm`])
/// merges each round's encoder inputs into them before the round's fit, so that PPO can go on
/// from the normalisation the imitation fitted under.
pub fn imitate_prompt(
    student: &mut TaskTokensPolicy,
    teacher: &FrozenBfmPolicy,
    env: &mut dyn VecEnv,
    student_spec: &ObsSpec,
    cfg: &ImitateConfig,
    mut report: impl FnMut(&RoundStats),
) -> Result<u64> {
    if !student.hand_written() {
        bail!("imitating the prompt needs the hand-written pass through the frozen BFM (not --method fine-tune or --autograd)");
    }
    if cfg.rounds == 0 || cfg.horizon == 0 || cfg.epochs == 0 || cfg.minibatch == 0 {
        bail!("imitation rounds, horizon, epochs and minibatch must all be at least 1: {cfg:?}");
    }
    let spec = env.obs_spec();
    let (n, a) = (env.num_envs(), env.action_size());
    let sigma = student.log_sigma().exp();
    let mut rng = SplitMix::new(cfg.seed);
    let mut opt = Adam::new(student.trainable(), cfg.lr)?;
    let mut steps = 0u64;
    for round in 1..=cfg.rounds {
        let by_teacher = round == 1;
        let mut fields = vec![Vec::new(); student_spec.fields.len()];
        let mut targets = Vec::with_capacity(cfg.horizon * n * a);
        let mut reward = 0.0;
        for _ in 0..cfg.horizon {
            let obs = env.observe()?;
            let target: Vec<f32> = teacher
                .mean(&spec.tensors(&obs)?)?
                .flatten_all()?
                .to_vec1()?;
            let own = student_spec
                .select(&obs, &spec)
                .context("the prompted environments against the training ones")?;
            let mu = if by_teacher {
                target.clone()
            } else {
                student
                    .mean(&student_spec.tensors(&own)?)?
                    .flatten_all()?
                    .to_vec1()?
            };
            let actions: Vec<f32> = mu.iter().map(|m| m + sigma * rng.normal()).collect();
            let out = env.step(&actions)?;
            reward += out.rewards.iter().map(|r| *r as f64).sum::<f64>();
            targets.extend(target);
            for (f, v) in fields.iter_mut().zip(own) {
                f.extend(v);
            }
        }
        let rows = cfg.horizon * n;
        steps += rows as u64;
        let fields = student_spec.tensors(&fields)?;
        // Before the fit (PPO merges after its update, for its log-probabilities; here nothing
        // depends on the old statistics): the first round's fit already sees its inputs
        // normalised, not by the identity.
        student.update_input_stats(&fields)?;
        let prepared = student.prepare(&fields)?;
        let mut order: Vec<u32> = (0..rows as u32).collect();
        let (mut mse_first, mut mse_last) = (0.0, 0.0);
        for epoch in 0..cfg.epochs {
            rng.shuffle(&mut order);
            let mut sum = 0.0;
            for chunk in order.chunks(cfg.minibatch) {
                let (mu, tape) = student.detached_mean(prepared.as_ref(), chunk, &fields)?;
                let count = mu.len() as f32;
                let mut grad = Vec::with_capacity(mu.len());
                for (k, &row) in chunk.iter().enumerate() {
                    let t = &targets[row as usize * a..(row as usize + 1) * a];
                    for (m, t) in mu[k * a..(k + 1) * a].iter().zip(t) {
                        sum += ((m - t) * (m - t)) as f64;
                        grad.push(2.0 * (m - t) / count);
                    }
                }
                opt.step(&student.detached_gradients(tape, &grad)?, cfg.max_grad_norm)?;
            }
            let mse = sum / (rows * a) as f64;
            if epoch == 0 {
                mse_first = mse;
            }
            mse_last = mse;
        }
        report(&RoundStats {
            round,
            env_steps: steps,
            actor: if by_teacher { "prompt" } else { "token" },
            reward: reward / rows as f64,
            mse_first,
            mse_last,
        });
    }
    Ok(steps)
}
