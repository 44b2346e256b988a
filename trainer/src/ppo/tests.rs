//! PPO correctness on a problem with a known optimum, and gradient flow through the frozen BFM.

use std::path::Path;

use anyhow::Result;
use candle_core::{Device, Tensor};
use tasktokens_model::convert::{convert_masked_mimic_v1, read_state_dict};
use tasktokens_runtime::config::BfmConfig;
use tasktokens_runtime::{BfmFile, TaskEncoderFile};

use super::rng::SplitMix;
use super::*;

/// Contextual target reaching: each episode draws a target `x` in [-0.8, 0.8]^2 and lasts 4 steps;
/// the reward is `-|a - x|^2`. The optimal policy mean is `a = x`.
struct TargetEnv {
    targets: Vec<[f32; 2]>,
    t: Vec<usize>,
    rng: SplitMix,
    /// Also observe a `reference` field of half the target (a policy adding it to its output
    /// has the other half left to learn).
    reference: bool,
}

impl TargetEnv {
    fn new(n: usize, seed: u64) -> Self {
        let mut rng = SplitMix::new(seed);
        let targets = (0..n)
            .map(|_| [rng.uniform(-0.8, 0.8), rng.uniform(-0.8, 0.8)])
            .collect();
        TargetEnv {
            targets,
            t: vec![0; n],
            rng,
            reference: false,
        }
    }

    fn with_reference(mut self) -> Self {
        self.reference = true;
        self
    }
}

impl VecEnv for TargetEnv {
    fn num_envs(&self) -> usize {
        self.targets.len()
    }
    fn action_size(&self) -> usize {
        2
    }
    fn obs_spec(&self) -> ObsSpec {
        let mut fields = vec![("task_obs".into(), 2)];
        if self.reference {
            fields.push(("reference".into(), 2));
        }
        ObsSpec {
            fields,
            critic: vec!["task_obs".into()],
        }
    }
    fn observe(&mut self) -> Result<Vec<Vec<f32>>> {
        let x: Vec<f32> = self.targets.iter().flatten().copied().collect();
        Ok(if self.reference {
            let half = x.iter().map(|v| 0.5 * v).collect();
            vec![x, half]
        } else {
            vec![x]
        })
    }
    fn step(&mut self, actions: &[f32]) -> Result<StepOutcome> {
        let mut out = StepOutcome::default();
        for (e, x) in self.targets.iter_mut().enumerate() {
            let d = (actions[2 * e] - x[0]).powi(2) + (actions[2 * e + 1] - x[1]).powi(2);
            out.rewards.push(-d);
            self.t[e] += 1;
            let done = self.t[e] == 4;
            out.dones.push(done);
            out.successes.push(d < 0.1);
            if done {
                self.t[e] = 0;
                *x = [self.rng.uniform(-0.8, 0.8), self.rng.uniform(-0.8, 0.8)];
            }
        }
        Ok(out)
    }
}

fn mean_error(policy: &MlpPolicy, env: &mut TargetEnv) -> f32 {
    let obs = env.observe().unwrap();
    let n = env.num_envs();
    let mu: Vec<f32> = policy
        .mean(&[Tensor::from_slice(&obs[0], (n, 2), &Device::Cpu).unwrap()])
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    mu.iter()
        .zip(&obs[0])
        .map(|(m, x)| (m - x).abs())
        .sum::<f32>()
        / mu.len() as f32
}

#[test]
fn ppo_reaches_the_known_optimum_within_a_bounded_number_of_updates() {
    let mut env = TargetEnv::new(64, 1);
    let policy = MlpPolicy::new(&env.obs_spec(), &["task_obs"], &[64, 64], 2, -1.6, 3).unwrap();
    let before = mean_error(&policy, &mut env);
    let config = PpoConfig {
        horizon: 16,
        minibatch: 256,
        epochs: 4,
        actor_lr: 3e-3,
        critic_lr: 3e-3,
        critic_widths: vec![64, 64],
        seed: 5,
        ..PpoConfig::default()
    };
    let mut ppo = Ppo::new(policy, env.obs_spec(), config).unwrap();
    let mut reached = None;
    for u in 0..80 {
        let s = ppo.iteration(&mut env).unwrap();
        assert!(s.approx_kl.is_finite() && s.value_loss.is_finite());
        if mean_error(&ppo.policy, &mut env) < 0.08 {
            reached = Some(u);
            break;
        }
    }
    let after = mean_error(&ppo.policy, &mut env);
    assert!(
        before > 0.3,
        "the untrained policy should be far from the optimum ({before})"
    );
    assert!(
        reached.is_some(),
        "PPO did not reach the optimum in 80 updates: mean error {after}"
    );
}

fn small_bfm() -> (BfmFile, TaskEncoderFile) {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../runtime/tests/fixtures/bfm_small");
    let config: BfmConfig =
        serde_json::from_str(&std::fs::read_to_string(dir.join("config.json")).unwrap()).unwrap();
    let c = convert_masked_mimic_v1(
        &read_state_dict(&dir.join("checkpoint.safetensors")).unwrap(),
        config,
        "t",
    )
    .unwrap();
    (c.bfm, c.task_encoder.unwrap())
}

/// Random BFM-shaped observations; reward favours a positive first action.
struct BfmShapedEnv {
    rng: SplitMix,
    n: usize,
}

impl VecEnv for BfmShapedEnv {
    fn num_envs(&self) -> usize {
        self.n
    }
    fn action_size(&self) -> usize {
        12
    }
    fn obs_spec(&self) -> ObsSpec {
        ObsSpec {
            fields: vec![
                ("self_obs".into(), 73),
                ("history".into(), 3 * 46),
                ("terrain".into(), 16),
                ("task_input".into(), 7),
            ],
            critic: vec!["self_obs".into(), "task_input".into()],
        }
    }
    fn observe(&mut self) -> Result<Vec<Vec<f32>>> {
        Ok(self
            .obs_spec()
            .fields
            .iter()
            .map(|(_, k)| (0..self.n * k).map(|_| self.rng.normal()).collect())
            .collect())
    }
    fn step(&mut self, actions: &[f32]) -> Result<StepOutcome> {
        Ok(StepOutcome {
            rewards: actions.chunks(12).map(|a| a[0]).collect(),
            dones: vec![false; self.n],
            successes: vec![false; self.n],
            truncated: Vec::new(),
        })
    }
}

#[test]
fn encoder_gradients_flow_through_the_frozen_bfm_and_only_the_encoder_changes() {
    let (bfm, enc) = small_bfm();
    let mut env = BfmShapedEnv {
        rng: SplitMix::new(2),
        n: 16,
    };
    let spec = env.obs_spec();
    let policy = TaskTokensPolicy::new(&bfm, &enc, &spec, false).unwrap();
    // Gradient of a loss on the action mean reaches every encoder tensor.
    let obs = env.observe().unwrap();
    let fields: Vec<Tensor> = obs
        .iter()
        .zip(&spec.fields)
        .map(|(f, (_, k))| Tensor::from_slice(f, (16, *k), &Device::Cpu).unwrap())
        .collect();
    let loss = policy
        .mean(&fields)
        .unwrap()
        .sqr()
        .unwrap()
        .sum_all()
        .unwrap();
    let grads = loss.backward().unwrap();
    let trainable = policy.trainable();
    assert_eq!(
        trainable.len(),
        2 * enc.config.widths.len(),
        "only the encoder is trainable"
    );
    for v in &trainable {
        let g = grads
            .get(v.as_tensor())
            .expect("every encoder weight gets a gradient");
        let norm = g
            .sqr()
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(norm > 0.0, "zero gradient for an encoder weight");
    }
    // One PPO update changes the encoder and leaves the frozen model bit for bit unchanged.
    let frozen_before = FrozenBfmPolicy::new(&bfm, &spec)
        .unwrap()
        .mean(&fields)
        .unwrap();
    let enc_before: Vec<Vec<f32>> = trainable
        .iter()
        .map(|v| v.flatten_all().unwrap().to_vec1().unwrap())
        .collect();
    let config = PpoConfig {
        horizon: 4,
        minibatch: 32,
        epochs: 2,
        critic_widths: vec![32],
        ..PpoConfig::default()
    };
    let mut ppo = Ppo::new(policy, spec.clone(), config).unwrap();
    ppo.iteration(&mut env).unwrap();
    let enc_after: Vec<Vec<f32>> = ppo
        .policy
        .trainable()
        .iter()
        .map(|v| v.flatten_all().unwrap().to_vec1().unwrap())
        .collect();
    assert_ne!(enc_before, enc_after, "the encoder did not change");
    let new_file = ppo.policy.encoder_file(&enc).unwrap();
    new_file.check_compatible(&bfm).unwrap();
    let frozen_after = ppo
        .policy
        .bfm()
        .forward(
            &tasktokens_model::BfmInputs::new(fields[0].clone())
                .with(
                    tasktokens_runtime::config::TokenKind::History,
                    fields[1].reshape((16, 3, 46)).unwrap(),
                    None,
                )
                .with(
                    tasktokens_runtime::config::TokenKind::Terrain,
                    fields[2].reshape((16, 1, 16)).unwrap(),
                    None,
                ),
        )
        .unwrap()
        .mu;
    let a: Vec<f32> = frozen_before.flatten_all().unwrap().to_vec1().unwrap();
    let b: Vec<f32> = frozen_after.flatten_all().unwrap().to_vec1().unwrap();
    assert_eq!(a, b, "the frozen BFM changed");
}

#[test]
fn finetuning_makes_the_bfm_weights_trainable() {
    let (bfm, enc) = small_bfm();
    let env = BfmShapedEnv {
        rng: SplitMix::new(2),
        n: 4,
    };
    let policy = TaskTokensPolicy::new(&bfm, &enc, &env.obs_spec(), true).unwrap();
    assert!(policy.trainable().len() > 2 * enc.config.widths.len() + 20);
    // `--bfm-lr`: the encoder's variables keep the learning rate, the BFM's take the scale.
    let scales = policy.lr_scales(0.1);
    assert_eq!(scales.len(), policy.trainable().len());
    let frozen = TaskTokensPolicy::new(&bfm, &enc, &env.obs_spec(), false).unwrap();
    let encoder = frozen.trainable().len();
    assert!(scales[..encoder].iter().all(|s| *s == 1.0), "{scales:?}");
    assert!(scales[encoder..].iter().all(|s| *s == 0.1), "{scales:?}");
    assert!(frozen.lr_scales(0.1).iter().all(|s| *s == 1.0));
}

fn bits(t: &Tensor) -> Vec<u32> {
    t.flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap()
        .iter()
        .map(|v| v.to_bits())
        .collect()
}

fn target_ppo(policy_seed: u64) -> Ppo<MlpPolicy> {
    target_ppo_with(policy_seed, false, false)
}

/// [`target_ppo`], its policy differentiated by autograd where `autograd`, adding the
/// environment's `reference` field to its output where `reference`.
fn target_ppo_with(policy_seed: u64, autograd: bool, reference: bool) -> Ppo<MlpPolicy> {
    let mut env = TargetEnv::new(16, 1);
    if reference {
        env = env.with_reference();
    }
    let policy = MlpPolicy::new(
        &env.obs_spec(),
        &["task_obs"],
        &[32, 32],
        2,
        -1.6,
        policy_seed,
    )
    .unwrap();
    let policy = if autograd {
        policy.with_autograd()
    } else {
        policy
    };
    let policy = if reference {
        policy.with_offset(&env.obs_spec(), "reference").unwrap()
    } else {
        policy
    };
    let config = PpoConfig {
        horizon: 8,
        minibatch: 64,
        epochs: 2,
        actor_lr: 3e-3,
        critic_lr: 3e-3,
        critic_widths: vec![32],
        seed: 5,
        ..PpoConfig::default()
    };
    Ppo::new(policy, env.obs_spec(), config).unwrap()
}

/// Every tensor, optimiser moment and step count, normaliser, generator state and count, bit for bit.
fn assert_same_state(a: &Ppo<MlpPolicy>, b: &Ppo<MlpPolicy>) {
    for (oa, ob) in [(&a.actor_opt, &b.actor_opt), (&a.critic_opt, &b.critic_opt)] {
        assert_eq!(oa.vars().len(), ob.vars().len());
        for i in 0..oa.vars().len() {
            assert_eq!(
                bits(oa.vars()[i].as_tensor()),
                bits(ob.vars()[i].as_tensor())
            );
            assert_eq!(bits(&oa.m[i]), bits(&ob.m[i]), "Adam m {i}");
            assert_eq!(bits(&oa.v[i]), bits(&ob.v[i]), "Adam v {i}");
        }
        assert_eq!(oa.t, ob.t);
    }
    let f64_bits = |x: &[f64]| x.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
    for (na, nb) in [
        (&a.critic_norm, &b.critic_norm),
        (&a.value_norm, &b.value_norm),
    ] {
        assert_eq!(f64_bits(&na.mean), f64_bits(&nb.mean));
        assert_eq!(f64_bits(&na.var), f64_bits(&nb.var));
        assert_eq!(na.count.to_bits(), nb.count.to_bits());
    }
    assert_eq!(a.rng, b.rng);
    assert_eq!(a.updates, b.updates);
    assert_eq!(a.env_steps, b.env_steps);
}

#[test]
fn training_checkpoint_round_trips_bit_for_bit_and_resume_loses_no_update() {
    use crate::checkpoint;
    let dir = std::env::temp_dir().join(format!("tt-ckpt-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("checkpoint.safetensors");
    let extra = serde_json::json!({"mode": "test"});

    // Run A: 3 updates without interruption.
    let mut env_a = TargetEnv::new(16, 1);
    let mut a = target_ppo(3);
    for _ in 0..3 {
        a.iteration(&mut env_a).unwrap();
    }

    // Run B: 2 updates, checkpoint, "killed"; a fresh learner (other initial weights) resumes.
    let mut env_b = TargetEnv::new(16, 1);
    let mut b = target_ppo(3);
    for _ in 0..2 {
        b.iteration(&mut env_b).unwrap();
    }
    checkpoint::save(&b, &path, extra.clone()).unwrap();
    let mut resumed = target_ppo(99);
    let meta = checkpoint::load(&mut resumed, &path).unwrap();
    assert_eq!(meta.updates, 2);
    assert_eq!(meta.extra, extra);
    assert_same_state(&b, &resumed);
    // Saving the restored learner gives the same bytes.
    assert_eq!(
        checkpoint::to_bytes(&b, extra.clone()).unwrap(),
        checkpoint::to_bytes(&resumed, extra.clone()).unwrap()
    );

    // The update count continues, and with the environment's own state kept (the test env is
    // not restarted) the resumed run is bitwise the uninterrupted one.
    let s = resumed.iteration(&mut env_b).unwrap();
    assert_eq!(s.update, 3);
    assert_eq!(s.env_steps, 3 * 8 * 16);
    assert_same_state(&a, &resumed);

    // A checkpoint of another shape is refused without touching the learner.
    let mut other = {
        let env = TargetEnv::new(16, 1);
        let policy = MlpPolicy::new(&env.obs_spec(), &["task_obs"], &[8], 2, -1.6, 0).unwrap();
        Ppo::new(policy, env.obs_spec(), target_ppo(0).config.clone()).unwrap()
    };
    assert!(checkpoint::load(&mut other, &path).is_err());
    assert_eq!(other.updates, 0);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn task_tokens_checkpoint_restores_the_encoder() {
    use crate::checkpoint;
    let (bfm, enc) = small_bfm();
    let mut env = BfmShapedEnv {
        rng: SplitMix::new(2),
        n: 8,
    };
    let spec = env.obs_spec();
    let config = PpoConfig {
        horizon: 2,
        minibatch: 16,
        epochs: 1,
        critic_widths: vec![16],
        ..PpoConfig::default()
    };
    let mut ppo = Ppo::new(
        TaskTokensPolicy::new(&bfm, &enc, &spec, false).unwrap(),
        spec.clone(),
        config.clone(),
    )
    .unwrap();
    ppo.iteration(&mut env).unwrap();
    let bytes = checkpoint::to_bytes(&ppo, serde_json::Value::Null).unwrap();
    let mut fresh = Ppo::new(
        TaskTokensPolicy::new(&bfm, &enc, &spec, false).unwrap(),
        spec,
        config,
    )
    .unwrap();
    checkpoint::restore_bytes(&mut fresh, &bytes).unwrap();
    let a: Vec<Vec<u32>> = ppo.policy.trainable().iter().map(|v| bits(v)).collect();
    let b: Vec<Vec<u32>> = fresh.policy.trainable().iter().map(|v| bits(v)).collect();
    assert_eq!(a, b);
    assert_eq!(fresh.updates, 1);
    assert_eq!(
        checkpoint::to_bytes(&fresh, serde_json::Value::Null).unwrap(),
        bytes
    );
}

#[test]
fn hand_written_learning_takes_the_same_updates_as_autograd() {
    hand_written_learning_agrees(false);
}

/// The fine-tune baseline's hand-written pass (`ppo::weight_grad` with the task token) takes
/// the updates autograd takes, for the encoder and every BFM weight.
#[test]
fn hand_written_fine_tuning_takes_the_same_updates_as_autograd() {
    hand_written_learning_agrees(true);
}

fn hand_written_learning_agrees(finetune: bool) {
    let (bfm, enc) = small_bfm();
    let config = PpoConfig {
        horizon: 4,
        minibatch: 24,
        epochs: 2,
        critic_widths: vec![32],
        actor_lr: 1e-3,
        ..PpoConfig::default()
    };
    let run = |hand: bool| -> Vec<Vec<f32>> {
        let mut env = BfmShapedEnv {
            rng: SplitMix::new(5),
            n: 16,
        };
        let spec = env.obs_spec();
        let policy = TaskTokensPolicy::new(&bfm, &enc, &spec, finetune).unwrap();
        assert!(policy.hand_written());
        let weights = |p: &dyn Policy| -> Vec<Vec<f32>> {
            p.trainable()
                .iter()
                .map(|v| v.flatten_all().unwrap().to_vec1().unwrap())
                .collect()
        };
        let policy = if hand { policy } else { policy.with_autograd() };
        let mut ppo = Ppo::new(policy, spec, config.clone()).unwrap();
        for _ in 0..3 {
            ppo.iteration(&mut env).unwrap();
        }
        weights(&ppo.policy)
    };
    let (before, hand, auto) = {
        let spec = BfmShapedEnv {
            rng: SplitMix::new(5),
            n: 16,
        }
        .obs_spec();
        let p = TaskTokensPolicy::new(&bfm, &enc, &spec, finetune).unwrap();
        let before: Vec<Vec<f32>> = p
            .trainable()
            .iter()
            .map(|v| v.flatten_all().unwrap().to_vec1().unwrap())
            .collect();
        (before, run(true), run(false))
    };
    // The attention's key bias has a gradient of exactly zero (it shifts every score of a
    // query alike); the hand-written pass gives it 0, autograd rounding noise that Adam scales
    // to full steps. Neither moves the outputs; those entries are left out.
    let d = bfm.config.transformer.d_model;
    let encoder = 2 * enc.config.widths.len();
    let names: Vec<String> = {
        let spec = BfmShapedEnv {
            rng: SplitMix::new(5),
            n: 16,
        }
        .obs_spec();
        let p = TaskTokensPolicy::new(&bfm, &enc, &spec, finetune).unwrap();
        let mut n = vec![String::new(); encoder];
        n.extend(p.bfm().vars().iter().map(|(name, _)| name.clone()));
        n
    };
    let (mut moved, mut diff) = (0f32, 0f32);
    for (k, ((b, h), a)) in before.iter().zip(&hand).zip(&auto).enumerate() {
        let key_bias = names
            .get(k)
            .is_some_and(|n| n.contains("in_proj") && n.ends_with("bias"));
        for (i, ((b, h), a)) in b.iter().zip(h).zip(a).enumerate() {
            if key_bias && (d..2 * d).contains(&i) {
                continue;
            }
            moved = moved.max((a - b).abs());
            diff = diff.max((h - a).abs());
        }
    }
    assert!(moved > 1e-4, "the weights barely moved ({moved})");
    // Adam scales every gradient to a step of about the learning rate, rounding noise of the
    // near-zero ones too; with every BFM weight trained that noise is larger (the gradients
    // themselves are compared at 1e-3 in `fine_tuning_gradients_of_one_minibatch_...`).
    let tolerance = if finetune { 3e-3 } else { 1e-3 };
    assert!(
        diff < tolerance * moved,
        "hand-written and autograd updates differ by {diff} (the weights moved {moved})"
    );
    if finetune {
        // The BFM's own weights moved too (the encoder's come first).
        let bfm_moved = before[encoder..]
            .iter()
            .zip(&hand[encoder..])
            .flat_map(|(b, h)| b.iter().zip(h).map(|(b, h)| (h - b).abs()))
            .fold(0f32, f32::max);
        assert!(
            bfm_moved > 1e-5,
            "the BFM's weights barely moved ({bfm_moved})"
        );
    }
}

/// The MLP policy's hand-written path (`ppo::dense`, `ppo::actor_loss`) takes the updates
/// autograd takes, with and without a reference field added to its output.
#[test]
fn mlp_hand_written_learning_takes_the_same_updates_as_autograd() {
    for reference in [false, true] {
        let run = |hand: bool| -> (Vec<Vec<f32>>, Vec<Vec<f32>>) {
            let mut ppo = target_ppo_with(2, !hand, reference);
            let before: Vec<Vec<f32>> = ppo
                .policy
                .trainable()
                .iter()
                .map(|v| v.flatten_all().unwrap().to_vec1().unwrap())
                .collect();
            let mut env = TargetEnv::new(16, 1);
            if reference {
                env = env.with_reference();
            }
            for _ in 0..3 {
                ppo.iteration(&mut env).unwrap();
            }
            let after = ppo
                .policy
                .trainable()
                .iter()
                .map(|v| v.flatten_all().unwrap().to_vec1().unwrap())
                .collect();
            (before, after)
        };
        let ((before, hand), (_, auto)) = (run(true), run(false));
        let (mut moved, mut diff) = (0f32, 0f32);
        for ((b, h), a) in before.iter().zip(&hand).zip(&auto) {
            for ((b, h), a) in b.iter().zip(h).zip(a) {
                moved = moved.max((a - b).abs());
                diff = diff.max((h - a).abs());
            }
        }
        assert!(moved > 1e-3, "the policy barely moved ({moved})");
        assert!(
            diff < 1e-3 * moved,
            "reference {reference}: hand-written and autograd updates differ by {diff} (the policy moved {moved})"
        );
    }
}

/// A policy with a reference offset outputs `MLP(x) + reference` through both of its paths, and
/// the grown start (`checkpoint::load_actor_grown`) of a wider-input MLP computes what the
/// stored one did whatever the new inputs hold.
#[test]
fn reference_offset_is_added_and_a_grown_start_keeps_the_stored_function() {
    let mut env = TargetEnv::new(8, 3).with_reference();
    let spec = env.obs_spec();
    let plain = MlpPolicy::new(&spec, &["task_obs"], &[16], 2, -1.6, 4).unwrap();
    let offset = MlpPolicy::new(&spec, &["task_obs"], &[16], 2, -1.6, 4)
        .unwrap()
        .with_offset(&spec, "reference")
        .unwrap();
    let obs = env.observe().unwrap();
    let fields: Vec<Tensor> = obs
        .iter()
        .map(|v| Tensor::from_slice(v, (8, 2), &Device::Cpu).unwrap())
        .collect();
    let flat = |t: Tensor| -> Vec<f32> { t.flatten_all().unwrap().to_vec1().unwrap() };
    let (a, b) = (
        flat(plain.mean(&fields).unwrap()),
        flat(offset.mean(&fields).unwrap()),
    );
    for ((a, b), r) in a.iter().zip(&b).zip(&obs[1]) {
        assert!((b - a - r).abs() < 1e-6, "{b} != {a} + {r}");
    }
    let rows: Vec<u32> = (0..8).collect();
    let (mu, _) = offset.detached_mean(None, &rows, &fields).unwrap();
    for (m, b) in mu.iter().zip(&b) {
        assert!((m - b).abs() < 1e-5, "detached {m} vs graph {b}");
    }
    assert!(MlpPolicy::new(&spec, &["task_obs"], &[16], 2, -1.6, 4)
        .unwrap()
        .with_offset(&spec, "task_obs_missing")
        .is_err());

    // Grown start: store the 2-input MLP, start a 4-input one ([task_obs, reference]) from it.
    use crate::checkpoint;
    let dir = std::env::temp_dir().join(format!("tt-grown-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("c.safetensors");
    let ppo = Ppo::new(plain, spec.clone(), PpoConfig::default()).unwrap();
    checkpoint::save(&ppo, &path, serde_json::json!({})).unwrap();
    let wide = MlpPolicy::new(&spec, &["task_obs", "reference"], &[16], 2, -1.6, 9).unwrap();
    checkpoint::load_actor_grown(&wide.trainable(), &path).unwrap();
    let w = flat(wide.mean(&fields).unwrap());
    for (w, a) in w.iter().zip(&a) {
        assert!((w - a).abs() < 1e-6, "grown {w} vs stored {a}");
    }
    let narrow_hidden = MlpPolicy::new(&spec, &["task_obs"], &[8], 2, -1.6, 9).unwrap();
    let err = checkpoint::load_actor_grown(&narrow_hidden.trainable(), &path).unwrap_err();
    assert!(format!("{err:#}").contains("actor.0"), "{err:#}");
    std::fs::remove_dir_all(&dir).ok();
}

/// One environment, 3 steps of reward 1, value 5 everywhere: the episode ends after step 1. As
/// a terminal state that cuts the return there; as a time-limit truncation it is bootstrapped
/// with gamma times the value (rl_games' `value_bootstrap`), so the advantage of step 1 becomes
/// `r + gamma V - V` instead of `r - V`; the steps after the reset are the same either way.
#[test]
fn truncated_episodes_are_bootstrapped_and_terminal_ones_are_not() {
    let (gamma, lambda) = (0.9, 0.5);
    let steps = |truncated: &'static [bool]| super::algorithm::Steps {
        rewards: &[1.0, 1.0, 1.0],
        values: &[5.0, 5.0, 5.0],
        dones: &[false, true, false],
        truncated,
        last_values: &[5.0],
    };
    let terminal = gae(&steps(&[]), gamma, lambda);
    let cut = gae(&steps(&[false, true, false]), gamma, lambda);
    // Step 2 (after the reset): 1 + 0.9 * 5 - 5 = 0.5 in both.
    assert!((terminal[2] - 0.5).abs() < 1e-6 && (cut[2] - 0.5).abs() < 1e-6);
    // Step 1: terminal 1 - 5 = -4; truncated 1 + 0.9 * 5 - 5 = 0.5.
    assert!((terminal[1] + 4.0).abs() < 1e-6, "{terminal:?}");
    assert!((cut[1] - 0.5).abs() < 1e-6, "{cut:?}");
    // Step 0 carries step 1's advantage through gamma * lambda: 0.5 + 0.45 * a1.
    assert!((terminal[0] - (0.5 + 0.45 * -4.0)).abs() < 1e-6);
    assert!((cut[0] - (0.5 + 0.45 * 0.5)).abs() < 1e-6);
}

/// With a KL target the actor's learning rate moves after each minibatch, the update reports
/// it, and a checkpoint carries it over to the resumed learner unless the resumed run configures
/// another rate or no schedule; a warm-up scales it.
#[test]
fn the_adaptive_learning_rate_moves_and_survives_a_checkpoint() {
    let mut env = TargetEnv::new(16, 2);
    let spec = env.obs_spec();
    let policy = || MlpPolicy::new(&spec, &["task_obs"], &[16], 2, -1.0, 3).unwrap();
    let config = PpoConfig {
        horizon: 8,
        minibatch: 32,
        epochs: 2,
        actor_lr: 1e-5,
        critic_widths: vec![16],
        kl_target: Some(0.5),
        warmup_updates: 4,
        seed: 1,
        ..PpoConfig::default()
    };
    let mut ppo = Ppo::new(policy(), spec.clone(), config.clone()).unwrap();
    let s = ppo.iteration(&mut env).unwrap();
    // Tiny steps move the policy far less than half the target: the rate rose by 1.5 per
    // minibatch (4 minibatches x 2 epochs), and the first update ran at a quarter of it.
    assert!(
        (ppo.actor_lr - 1e-5 * 1.5f64.powi(8)).abs() < 1e-12,
        "{}",
        ppo.actor_lr
    );
    assert!(
        (s.actor_lr - ppo.actor_lr * 0.25).abs() < 1e-15,
        "{}",
        s.actor_lr
    );
    let bytes = crate::checkpoint::to_bytes(&ppo, serde_json::json!({})).unwrap();
    let mut resumed = Ppo::new(policy(), spec.clone(), config.clone()).unwrap();
    crate::checkpoint::restore_bytes(&mut resumed, &bytes).unwrap();
    assert_eq!(resumed.actor_lr, ppo.actor_lr);
    // Resumed with another configured rate, the learner starts from that one.
    let changed = PpoConfig {
        actor_lr: 3e-6,
        ..config.clone()
    };
    let mut resumed = Ppo::new(policy(), spec.clone(), changed).unwrap();
    crate::checkpoint::restore_bytes(&mut resumed, &bytes).unwrap();
    assert_eq!(resumed.actor_lr, 3e-6);
    // Resumed without the schedule, the rate is the configured one, fixed.
    let fixed = PpoConfig {
        kl_target: None,
        ..config.clone()
    };
    let mut resumed = Ppo::new(policy(), spec.clone(), fixed).unwrap();
    crate::checkpoint::restore_bytes(&mut resumed, &bytes).unwrap();
    assert_eq!(resumed.actor_lr, 1e-5);
}

/// The encoder's running input statistics, updated by PPO, written into the encoder file and
/// applied by the runtime: for the same character state the runtime's controller composes and
/// normalises exactly the bits the trainer's encoder reads, for every current-pose option.
#[test]
fn the_runtime_reproduces_the_trainers_normalised_encoder_input_bit_for_bit() {
    use crate::sim::tasks::TaskKind;
    use crate::sim::vec_env::VecEnvConfig;
    use crate::sim_env::SimTaskEnv;
    use tasktokens_runtime::config::PoseInput;
    use tasktokens_runtime::controller::Controller;

    let bfm = BfmFile::random(BfmConfig::compact_smpl(), 3).unwrap();
    for pose in PoseInput::ALL {
        let cfg = VecEnvConfig {
            num_envs: 4,
            task: TaskKind::Reach,
            seed: 11,
            pose_input: pose,
            ..VecEnvConfig::default()
        };
        let mut env = SimTaskEnv::new(cfg, &bfm.config).unwrap();
        let spec = env.obs_spec();
        let input = env.sim().encoder_input_size();
        assert_eq!(input, 3 + pose.size());
        let mut template =
            TaskEncoderFile::random_with_pose(&bfm, "reach", pose, input, &[16], 1).unwrap();
        template.config.obs_clamp = Some(5.0);
        let policy = TaskTokensPolicy::new(&bfm, &template, &spec, false)
            .unwrap()
            .with_running_norm()
            .unwrap();
        let config = PpoConfig {
            horizon: 4,
            minibatch: 16,
            critic_widths: vec![16],
            ..PpoConfig::default()
        };
        let mut ppo = Ppo::new(policy, spec.clone(), config).unwrap();
        for _ in 0..2 {
            ppo.iteration(&mut env).unwrap();
        }
        let stats = ppo.policy.input_stats().unwrap();
        assert_eq!(stats.count, 1.0 + 2.0 * 4.0 * 4.0);
        assert!(
            stats.mean.iter().any(|m| m.abs() > 1e-3),
            "{:?}",
            stats.mean
        );
        let file = ppo.policy.encoder_file(&template).unwrap();
        assert_eq!(file.config.pose_input, pose);
        assert_eq!(
            file.weights.get("norm.count"),
            Some(&tasktokens_runtime::format::Weight::count(33))
        );

        let obs = env.observe().unwrap();
        let trainer = ppo
            .policy
            .normalized_task_input(&spec.tensors(&obs).unwrap())
            .unwrap();
        let mut ctl = Controller::new(bfm.clone()).unwrap();
        let task = ctl.add_task(&file).unwrap();
        let task_obs = &obs[spec.index(crate::sim_env::TASK_OBS).unwrap()];
        let bodies = env.sim().body_states().to_vec();
        let nb = bodies.len() / 4;
        for i in 0..4 {
            let runtime = ctl
                .encoder_input(
                    task,
                    &task_obs[i * 3..(i + 1) * 3],
                    &bodies[i * nb..(i + 1) * nb],
                )
                .unwrap();
            let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(
                bits(&runtime),
                bits(&trainer[i * input..(i + 1) * input]),
                "{} env {i}",
                pose.name()
            );
        }
    }
}

/// The distillation student's rollouts run on the lean engine: on a tracking environment's
/// fields, with some prompt tokens masked, the engine's action means equal the candle model's.
#[test]
fn the_engine_policy_acts_as_the_candle_model_on_the_environments_fields() {
    use crate::sim::tasks::TaskKind;
    use crate::sim::vec_env::VecEnvConfig;
    use crate::sim_env::SimTaskEnv;

    let bfm = BfmFile::random(BfmConfig::compact_smpl(), 5).unwrap();
    let cfg = VecEnvConfig {
        num_envs: 6,
        task: TaskKind::Track,
        seed: 3,
        ..VecEnvConfig::default()
    };
    let mut env = SimTaskEnv::new(cfg, &bfm.config)
        .unwrap()
        .with_prompt(true)
        .unwrap();
    let spec = env.obs_spec();
    let candle = FrozenBfmPolicy::new(&bfm, &spec).unwrap();
    let mut engine = EnginePolicy::new(&bfm, &spec, 6).unwrap();
    let visible = spec.index(crate::sim_env::TARGET_POSE_VISIBLE).unwrap();
    for step in 0..3 {
        let mut obs = env.observe().unwrap();
        // Hide a different pattern of prompt tokens each step.
        for (k, v) in obs[visible].iter_mut().enumerate() {
            if (k + step) % 3 == 0 {
                *v = 0.0;
            }
        }
        let want: Vec<f32> = candle
            .mean(&spec.tensors(&obs).unwrap())
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let got = engine.mean(&obs).unwrap();
        assert_eq!(got.len(), want.len());
        let worst = got
            .iter()
            .zip(&want)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f32::max);
        assert!(worst < 1e-4, "step {step}: largest difference {worst}");
        env.step(&got).unwrap();
    }
    // Reloaded weights take effect.
    let other = BfmFile::random(BfmConfig::compact_smpl(), 6).unwrap();
    let obs = env.observe().unwrap();
    let before = engine.mean(&obs).unwrap();
    engine.reload(&other).unwrap();
    assert_ne!(before, engine.mean(&obs).unwrap());
}

/// One minibatch of the fine-tune baseline: the hand-written means and gradients (encoder and
/// every BFM weight) of `sum(mu * w)` against autograd's.
#[test]
fn fine_tuning_gradients_of_one_minibatch_agree_with_autograd() {
    let (bfm, enc) = small_bfm();
    let mut env = BfmShapedEnv {
        rng: SplitMix::new(8),
        n: 40,
    };
    let spec = env.obs_spec();
    let obs = env.observe().unwrap();
    let fields = spec.tensors(&obs).unwrap();
    let hand = TaskTokensPolicy::new(&bfm, &enc, &spec, true).unwrap();
    let rows: Vec<u32> = (0..40).rev().step_by(2).collect();
    let (mu, tape) = hand.detached_mean(None, &rows, &fields).unwrap();
    let mut rng = SplitMix::new(9);
    let w: Vec<f32> = (0..mu.len()).map(|_| rng.normal()).collect();
    let store = hand.detached_gradients(tape, &w).unwrap();

    let auto = TaskTokensPolicy::new(&bfm, &enc, &spec, true)
        .unwrap()
        .with_autograd();
    let idx = Tensor::from_slice(&rows, rows.len(), &Device::Cpu).unwrap();
    let f: Vec<Tensor> = fields
        .iter()
        .map(|t| t.index_select(&idx, 0).unwrap())
        .collect();
    let mu_auto = auto.mean(&f).unwrap();
    let want_mu: Vec<f32> = mu_auto.flatten_all().unwrap().to_vec1().unwrap();
    let worst = mu
        .iter()
        .zip(&want_mu)
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max);
    assert!(worst < 1e-5, "means differ by {worst}");
    let wt = Tensor::from_vec(w, mu_auto.dims(), &Device::Cpu).unwrap();
    let grads = (&mu_auto * &wt)
        .unwrap()
        .sum_all()
        .unwrap()
        .backward()
        .unwrap();
    for (a, h) in auto.trainable().iter().zip(hand.trainable()) {
        let Some(want) = grads.get(a.as_tensor()) else {
            assert!(store.get(h.as_tensor()).is_none());
            continue;
        };
        let want: Vec<f32> = want.flatten_all().unwrap().to_vec1().unwrap();
        let got: Vec<f32> = store
            .get(h.as_tensor())
            .expect("a hand-written gradient")
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let scale = want.iter().fold(0f32, |m, v| m.max(v.abs()));
        let worst = got
            .iter()
            .zip(&want)
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        assert!(
            worst <= 1e-3 * scale + 1e-6,
            "{:?}: largest difference {worst} at scale {scale}",
            a.shape()
        );
    }
}
