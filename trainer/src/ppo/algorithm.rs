//! PPO (clipped surrogate, clipped value loss, GAE with time-limit bootstrapping, bounds loss,
//! gradient clipping, per-minibatch advantage normalisation, value normalisation, Adam with
//! separate learning rates, an optional adaptive actor learning rate and warm-up), readable top
//! to bottom in the manner of CleanRL.

use anyhow::{bail, Result};
use candle_core::{Device, Tensor};
use serde::{Deserialize, Serialize};
use tasktokens_model::gaussian_log_prob;

use super::actor_loss::{actor_loss, actor_loss_graph, normalize_advantages, ActorLossConfig};
use super::adam::Adam;
use super::critic::Critic;
use super::env::{ObsSpec, VecEnv};
use super::normalizer::RunningMeanStd;
use super::policy::Policy;
use super::rng::SplitMix;
use super::schedule::{warmup_scale, AdaptiveLr};
use super::token_grad::Prepared;

/// Every PPO setting, with the authors' values noted ("public"); the defaults are CPU-sized.
#[derive(clap::Args, Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct PpoConfig {
    /// Steps per environment per update (public: 32).
    #[arg(long, default_value_t = 32)]
    pub horizon: usize,
    /// Minibatch size (public: 4096). Default 1024: two minibatches per epoch at the default 64
    /// environments.
    #[arg(long, default_value_t = 1024)]
    pub minibatch: usize,
    /// Epochs over each rollout (public: 6). Default 1: on this CPU an epoch costs about a
    /// quarter of simulating its samples (docs/RESULTS.md), and at the default actor learning
    /// rate the encoder's updates move the policy far less than the clip range (approximate KL
    /// below 1e-5 per update on Direction), so a second pass over the same samples mostly adds
    /// step size, which `--actor-lr` sets at no cost.
    #[arg(long, default_value_t = 1)]
    pub epochs: usize,
    /// Learning rate of the actor's trainable weights (public: 2e-5). Default 1e-4: the CPU budget
    /// allows about 100x fewer updates than the paper's 4000, so steps are larger.
    #[arg(long, default_value_t = 1e-4)]
    pub actor_lr: f64,
    /// Learning rate of the critic (public: 1e-4). Default 3e-4, for the same reason.
    #[arg(long, default_value_t = 3e-4)]
    pub critic_lr: f64,
    /// Discount (public: 0.99).
    #[arg(long, default_value_t = 0.99)]
    pub gamma: f64,
    /// GAE lambda (public: 0.95).
    #[arg(long, default_value_t = 0.95)]
    pub gae_lambda: f64,
    /// Clip range of the surrogate and the value loss (public: 0.2).
    #[arg(long, default_value_t = 0.2)]
    pub clip: f64,
    /// Weight of the action-mean bounds loss (public: 10).
    #[arg(long, default_value_t = 10.0)]
    pub bounds_coef: f64,
    /// Gradient norm clip, per optimiser (public: 50).
    #[arg(long, default_value_t = 50.0)]
    pub max_grad_norm: f64,
    /// Critic hidden widths (public: 1024,1024,1024). Default 256,256,256: at 512 or more the
    /// critic alone costs more than the pass through the BFM on a CPU.
    #[arg(long, value_delimiter = ',', default_value = "256,256,256")]
    pub critic_widths: Vec<usize>,
    /// Adapt the actor's learning rate to this KL divergence per minibatch (rl_games'
    /// adaptive schedule: divided by 1.5 above twice the target, multiplied by 1.5 below half
    /// of it, within [1e-6, 1e-2]; rl_games' usual target 0.008); `--actor-lr` is where it
    /// starts. Fixed when not given (public: fixed).
    #[arg(long)]
    pub kl_target: Option<f64>,
    /// Updates over which the actor's learning rate rises linearly from 1/N of its value
    /// (0: no warm-up).
    #[arg(long, default_value_t = 0)]
    pub warmup_updates: u64,
    /// Treat time-limit truncations as terminal states instead of bootstrapping them with the
    /// critic's value (the behaviour before bootstrapping existed; for comparisons only).
    #[arg(long)]
    pub no_truncation_bootstrap: bool,
    /// Seed of sampling, minibatch order and critic initialisation.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

impl Default for PpoConfig {
    fn default() -> Self {
        use clap::Parser;
        #[derive(Parser)]
        struct Wrapper {
            #[command(flatten)]
            cfg: PpoConfig,
        }
        Wrapper::parse_from(["ppo"]).cfg
    }
}

/// Quantities that tell whether training is healthy, per update.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct UpdateStats {
    /// Update index (1-based).
    pub update: u64,
    /// Environment steps so far.
    pub env_steps: u64,
    /// Mean reward per step in the rollout.
    pub mean_reward: f64,
    /// Episodes that ended in the rollout.
    pub episodes: usize,
    /// Fraction of the ended episodes that succeeded.
    pub success_rate: f64,
    /// Mean clipped-surrogate loss.
    pub policy_loss: f64,
    /// Mean value loss (normalised space).
    pub value_loss: f64,
    /// Mean bounds loss.
    pub bounds_loss: f64,
    /// Approximate KL divergence between the old and new policy.
    pub approx_kl: f64,
    /// Fraction of samples whose ratio was clipped.
    pub clip_fraction: f64,
    /// Explained variance of the value predictions.
    pub explained_variance: f64,
    /// Mean actor gradient norm before clipping.
    pub actor_grad_norm: f64,
    /// The actor's learning rate at the end of the update (after the schedule).
    #[serde(default)]
    pub actor_lr: f64,
    /// Episodes of the rollout that the step limit ended (bootstrapped, not terminal).
    #[serde(default)]
    pub truncated: usize,
    /// Seconds spent collecting the rollout.
    pub rollout_seconds: f64,
    /// Seconds spent in the update.
    pub learn_seconds: f64,
}

/// One rollout: observation fields and what happened, `horizon x num_envs` rows.
struct Rollout {
    fields: Vec<Vec<f32>>,
    critic_inputs: Vec<f32>,
    actions: Vec<f32>,
    log_probs: Vec<f32>,
    values: Vec<f32>,
    rewards: Vec<f32>,
    dones: Vec<bool>,
    truncated: Vec<bool>,
    last_values: Vec<f32>,
    episodes: usize,
    successes: usize,
    /// The policy's constant part of every step (where it has a hand-written pass), reused by
    /// the learning phase.
    prepared: Vec<Prepared>,
}

/// A rollout's per-step records for [`gae`], `horizon x num_envs` rows (row `t * n + e`).
pub struct Steps<'a> {
    /// Reward of each step.
    pub rewards: &'a [f32],
    /// The critic's value of the state each step started from.
    pub values: &'a [f32],
    /// The episode ended after this step (the environment was reset).
    pub dones: &'a [bool],
    /// The episode that ended after this step was cut by the time limit (a subset of `dones`;
    /// empty: none was).
    pub truncated: &'a [bool],
    /// The value of each environment's state after the last step (one per environment).
    pub last_values: &'a [f32],
}

/// Generalised advantage estimates of a rollout. An episode that ended is terminal, except one
/// the time limit cut: its last reward gets `gamma` times the value of the state the step
/// started from (rl_games' `value_bootstrap`). ProtoMotions bootstraps with the value of the
/// final state itself (its resets wait a step); ours reset at once, so the value one step
/// earlier stands in for it.
pub fn gae(s: &Steps, gamma: f64, lambda: f64) -> Vec<f32> {
    let n = s.last_values.len();
    let rows = s.rewards.len();
    let horizon = rows / n.max(1);
    let mut adv = vec![0f32; rows];
    for e in 0..n {
        let mut last = 0f64;
        for t in (0..horizon).rev() {
            let i = t * n + e;
            let next_value = if t + 1 == horizon {
                s.last_values[e]
            } else {
                s.values[i + n]
            } as f64;
            let live = if s.dones[i] { 0.0 } else { 1.0 };
            let mut reward = s.rewards[i] as f64;
            if s.truncated.get(i).copied().unwrap_or(false) {
                reward += gamma * s.values[i] as f64;
            }
            let delta = reward + gamma * next_value * live - s.values[i] as f64;
            last = delta + gamma * lambda * live * last;
            adv[i] = last as f32;
        }
    }
    adv
}

/// A PPO learner for one policy.
pub struct Ppo<P: Policy> {
    /// Settings.
    pub config: PpoConfig,
    /// The policy being trained.
    pub policy: P,
    /// The critic.
    pub critic: Critic,
    /// Actor optimiser (the policy's trainable variables).
    pub actor_opt: Adam,
    /// Critic optimiser.
    pub critic_opt: Adam,
    /// Running statistics of the critic input.
    pub critic_norm: RunningMeanStd,
    /// Running statistics of the returns (value normalisation).
    pub value_norm: RunningMeanStd,
    /// Sampling and shuffling generator.
    pub rng: SplitMix,
    /// Updates done.
    pub updates: u64,
    /// Environment steps done.
    pub env_steps: u64,
    /// The actor's learning rate before the warm-up's scale: `config.actor_lr` at the start,
    /// then wherever the adaptive schedule moved it.
    pub actor_lr: f64,
    spec: ObsSpec,
    critic_fields: Vec<usize>,
}

impl<P: Policy> Ppo<P> {
    /// A learner for `policy` on environments with observation layout `spec`.
    pub fn new(policy: P, spec: ObsSpec, config: PpoConfig) -> Result<Self> {
        let critic_fields: Vec<usize> = spec
            .critic
            .iter()
            .map(|n| {
                spec.index(n)
                    .ok_or_else(|| anyhow::anyhow!("critic field `{n}` is not provided"))
            })
            .collect::<Result<_>>()?;
        if critic_fields.is_empty() {
            bail!("the critic needs at least one observation field");
        }
        let critic = Critic::new(spec.critic_size(), &config.critic_widths, config.seed)?;
        let actor_vars = policy.trainable();
        if actor_vars.is_empty() {
            bail!("the policy has no trainable weights");
        }
        let actor_lr = config.actor_lr;
        Ok(Ppo {
            actor_opt: Adam::new(actor_vars, config.actor_lr)?,
            critic_opt: Adam::new(critic.vars(), config.critic_lr)?,
            critic_norm: RunningMeanStd::new(spec.critic_size()),
            value_norm: RunningMeanStd::new(1),
            rng: SplitMix::new(config.seed),
            critic,
            policy,
            config,
            updates: 0,
            env_steps: 0,
            actor_lr,
            spec,
            critic_fields,
        })
    }

    fn critic_input(&self, fields: &[Vec<f32>], rows: usize) -> Vec<f32> {
        let mut out = Vec::with_capacity(rows * self.spec.critic_size());
        for r in 0..rows {
            for &i in &self.critic_fields {
                let n = self.spec.fields[i].1;
                out.extend_from_slice(&fields[i][r * n..(r + 1) * n]);
            }
        }
        out
    }

    fn values(&self, critic_inputs: &[f32], rows: usize) -> Result<Vec<f32>> {
        let mut x = critic_inputs.to_vec();
        self.critic_norm.normalize(&mut x, 5.0);
        let mut v = self.critic.values(&x, rows)?;
        self.value_norm.denormalize(&mut v);
        Ok(v)
    }

    fn field_tensors(&self, fields: &[Vec<f32>], rows: usize) -> Result<Vec<Tensor>> {
        fields
            .iter()
            .zip(&self.spec.fields)
            .map(|(f, (_, n))| Ok(Tensor::from_slice(f, (rows, *n), &Device::Cpu)?))
            .collect()
    }

    fn collect(&mut self, env: &mut dyn VecEnv) -> Result<Rollout> {
        let (n, a) = (env.num_envs(), env.action_size());
        let horizon = self.config.horizon;
        let sigma = self.policy.log_sigma().exp();
        let mut r = Rollout {
            fields: vec![Vec::new(); self.spec.fields.len()],
            critic_inputs: Vec::new(),
            actions: Vec::new(),
            log_probs: Vec::new(),
            values: Vec::new(),
            rewards: Vec::new(),
            dones: Vec::new(),
            truncated: Vec::new(),
            last_values: Vec::new(),
            episodes: 0,
            successes: 0,
            prepared: Vec::new(),
        };
        for _ in 0..horizon {
            let obs = env.observe()?;
            let ci = self.critic_input(&obs, n);
            self.critic_norm.update(&ci);
            let fields = self.field_tensors(&obs, n)?;
            let mu = if self.policy.hand_written() {
                let prepared = self.policy.prepare(&fields)?;
                let rows: Vec<u32> = (0..n as u32).collect();
                let (mu, _) = self
                    .policy
                    .detached_mean(prepared.as_ref(), &rows, &fields)?;
                r.prepared.extend(prepared);
                mu
            } else {
                self.policy.mean(&fields)?.flatten_all()?.to_vec1()?
            };
            let actions: Vec<f32> = mu.iter().map(|m| m + sigma * self.rng.normal()).collect();
            let lp: Vec<f32> = gaussian_log_prob(
                &Tensor::from_slice(&mu, (n, a), &Device::Cpu)?,
                &Tensor::from_slice(&actions, (n, a), &Device::Cpu)?,
                self.policy.log_sigma(),
            )?
            .to_vec1()?;
            r.values.extend(self.values(&ci, n)?);
            let out = env.step(&actions)?;
            for (k, f) in obs.into_iter().enumerate() {
                r.fields[k].extend(f);
            }
            r.critic_inputs.extend(ci);
            r.actions.extend(actions);
            r.log_probs.extend(lp);
            r.rewards.extend(&out.rewards);
            for (i, d) in out.dones.iter().enumerate() {
                if *d {
                    r.episodes += 1;
                    r.successes += out.successes.get(i).copied().unwrap_or(false) as usize;
                }
            }
            r.truncated.extend(
                (0..n).map(|i| out.dones[i] && out.truncated.get(i).copied().unwrap_or(false)),
            );
            r.dones.extend(out.dones);
        }
        let obs = env.observe()?;
        let ci = self.critic_input(&obs, n);
        r.last_values = self.values(&ci, n)?;
        self.env_steps += (horizon * n) as u64;
        Ok(r)
    }

    /// Collects one rollout from `env` and updates the policy and critic on it.
    pub fn iteration(&mut self, env: &mut dyn VecEnv) -> Result<UpdateStats> {
        let t0 = std::time::Instant::now();
        let r = self.collect(env)?;
        let rollout_seconds = t0.elapsed().as_secs_f64();
        let t1 = std::time::Instant::now();
        let mut stats = self.learn(r, env.num_envs())?;
        stats.rollout_seconds = rollout_seconds;
        stats.learn_seconds = t1.elapsed().as_secs_f64();
        Ok(stats)
    }

    fn learn(&mut self, mut r: Rollout, n: usize) -> Result<UpdateStats> {
        let cfg = self.config.clone();
        let rows = r.rewards.len();
        let horizon = rows / n;
        let truncated: &[bool] = if cfg.no_truncation_bootstrap {
            &[]
        } else {
            &r.truncated
        };
        let adv = gae(
            &Steps {
                rewards: &r.rewards,
                values: &r.values,
                dones: &r.dones,
                truncated,
                last_values: &r.last_values,
            },
            cfg.gamma,
            cfg.gae_lambda,
        );
        let returns: Vec<f32> = adv.iter().zip(&r.values).map(|(a, v)| a + v).collect();
        self.value_norm.update(&returns);
        let mut ret_n = returns.clone();
        self.value_norm.normalize(&mut ret_n, f32::MAX);
        let mut old_v_n = r.values.clone();
        self.value_norm.normalize(&mut old_v_n, f32::MAX);
        let mut ci = std::mem::take(&mut r.critic_inputs);
        self.critic_norm.normalize(&mut ci, 5.0);

        let dev = Device::Cpu;
        let a = r.actions.len() / rows;
        // The rollout's buffers become the tensors (no copies).
        let fields: Vec<Tensor> = std::mem::take(&mut r.fields)
            .into_iter()
            .zip(&self.spec.fields)
            .map(|(f, (_, width))| Tensor::from_vec(f, (rows, *width), &dev))
            .collect::<candle_core::Result<_>>()?;
        let actions = std::mem::take(&mut r.actions);
        let loss_cfg = ActorLossConfig {
            log_sigma: self.policy.log_sigma(),
            clip: cfg.clip,
            bounds_coef: cfg.bounds_coef,
        };

        let hand = self.policy.hand_written();
        let prepared = std::mem::take(&mut r.prepared);
        let prepared = match (hand, prepared.len() == horizon) {
            (false, _) => None,
            (true, true) => Some(Prepared::concat(prepared)?),
            (true, false) => self.policy.prepare(&fields)?,
        };
        let mb = cfg.minibatch.clamp(1, rows);
        let warm = warmup_scale(self.updates, cfg.warmup_updates);
        let (mut pl, mut vl, mut bl, mut kl, mut cf, mut gn, mut count) =
            (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
        let mut order: Vec<u32> = (0..rows as u32).collect();
        for _ in 0..cfg.epochs {
            self.rng.shuffle(&mut order);
            for chunk in order.chunks(mb) {
                let gather = |v: &[f32], width: usize| -> Vec<f32> {
                    let mut out = Vec::with_capacity(chunk.len() * width);
                    for &i in chunk {
                        out.extend_from_slice(&v[i as usize * width..(i as usize + 1) * width]);
                    }
                    out
                };
                let (act, old_lp) = (gather(&actions, a), gather(&r.log_probs, 1));
                let mut adv_mb = gather(&adv, 1);
                normalize_advantages(&mut adv_mb);
                // The policy's hand-written path where it has one, with the loss's gradient at the
                // means written out too; candle's autograd otherwise.
                let (loss, grads) = if hand {
                    let p = prepared.as_ref();
                    let (mu, tape) = self.policy.detached_mean(p, chunk, &fields)?;
                    let (loss, g_mu) = actor_loss(&mu, &act, &old_lp, &adv_mb, loss_cfg);
                    (loss, self.policy.detached_gradients(tape, &g_mu)?)
                } else {
                    let idx = Tensor::from_slice(chunk, chunk.len(), &dev)?;
                    let f: Vec<Tensor> = fields
                        .iter()
                        .map(|t| t.index_select(&idx, 0))
                        .collect::<candle_core::Result<_>>()?;
                    let mu = self.policy.mean(&f)?;
                    let (total, loss) = actor_loss_graph(&mu, &act, &old_lp, &adv_mb, loss_cfg)?;
                    (loss, total.backward()?)
                };
                self.actor_opt.lr = self.actor_lr * warm;
                gn += self.actor_opt.step(&grads, cfg.max_grad_norm)?;

                let x = gather(&ci, self.spec.critic_size());
                let (old_v, ret) = (gather(&old_v_n, 1), gather(&ret_n, 1));
                let (value_loss, grads) =
                    self.critic.value_loss(&x, &old_v, &ret, cfg.clip as f32)?;
                self.critic_opt.step(&grads, cfg.max_grad_norm)?;

                let lr = &loss.log_ratio;
                // The k3 estimate of KL(old || new) on this minibatch.
                let mb_kl =
                    lr.iter().map(|x| ((x.exp() - 1.0) - x) as f64).sum::<f64>() / lr.len() as f64;
                kl += mb_kl;
                if let Some(target) = cfg.kl_target {
                    self.actor_lr = AdaptiveLr::new(target).next(self.actor_lr, mb_kl);
                }
                cf += lr
                    .iter()
                    .filter(|x| (x.exp() as f64 - 1.0).abs() > cfg.clip)
                    .count() as f64
                    / lr.len() as f64;
                pl += loss.policy;
                vl += value_loss;
                bl += loss.bounds;
                count += 1.0;
            }
        }
        // The task encoder's running input statistics take this rollout in only now, so that
        // its log-probabilities and every learning pass above saw the same normalisation.
        self.policy.update_input_stats(&fields)?;
        self.updates += 1;
        let var = |x: &[f32]| {
            let m = x.iter().map(|v| *v as f64).sum::<f64>() / x.len() as f64;
            x.iter().map(|v| (*v as f64 - m).powi(2)).sum::<f64>() / x.len() as f64
        };
        let resid: Vec<f32> = returns.iter().zip(&r.values).map(|(a, b)| a - b).collect();
        let ret_var = var(&returns);
        Ok(UpdateStats {
            update: self.updates,
            env_steps: self.env_steps,
            mean_reward: r.rewards.iter().map(|v| *v as f64).sum::<f64>() / rows as f64,
            episodes: r.episodes,
            success_rate: if r.episodes > 0 {
                r.successes as f64 / r.episodes as f64
            } else {
                0.0
            },
            policy_loss: pl / count,
            value_loss: vl / count,
            bounds_loss: bl / count,
            approx_kl: kl / count,
            clip_fraction: cf / count,
            explained_variance: if ret_var > 0.0 {
                1.0 - var(&resid) / ret_var
            } else {
                0.0
            },
            actor_grad_norm: gn / count,
            actor_lr: self.actor_lr * warm,
            truncated: r.truncated.iter().filter(|t| **t).count(),
            rollout_seconds: 0.0,
            learn_seconds: 0.0,
        })
    }
}
