//! The joint-conditioning prompt observed through the runtime's target-pose tokens and fed to the
//! frozen BFM with its visibility mask.

use candle_core::{Device, Tensor};
use tasktokens_model::{Bfm, BfmInputs};
use tasktokens_runtime::config::{BfmConfig, TokenKind};
use tasktokens_runtime::BfmFile;
use tasktokens_trainer::ppo::policy::mean_prompt_token;
use tasktokens_trainer::ppo::{FrozenBfmPolicy, Policy, VecEnv as _};
use tasktokens_trainer::sim::tasks::TaskKind;
use tasktokens_trainer::sim::vec_env::VecEnvConfig;
use tasktokens_trainer::sim_env::{SimTaskEnv, TARGET_POSE, TARGET_POSE_VISIBLE};

const N: usize = 2;

fn env(task: TaskKind, config: &BfmConfig, prompt: bool) -> SimTaskEnv {
    SimTaskEnv::new(
        VecEnvConfig {
            num_envs: N,
            task,
            seed: 7,
            max_episode_steps: 50,
            ..VecEnvConfig::default()
        },
        config,
    )
    .unwrap()
    .with_prompt(prompt)
    .unwrap()
}

fn tensors(env: &mut SimTaskEnv) -> (Vec<Vec<f32>>, Vec<Tensor>) {
    let spec = env.obs_spec();
    let obs = env.observe().unwrap();
    let t = obs
        .iter()
        .zip(&spec.fields)
        .map(|(f, (_, k))| Tensor::from_slice(f, (N, *k), &Device::Cpu).unwrap())
        .collect();
    (obs, t)
}

fn field<'a>(env: &SimTaskEnv, obs: &'a [Vec<f32>], name: &str) -> &'a [f32] {
    &obs[env.obs_spec().index(name).unwrap()]
}

#[test]
fn direction_prompt_is_visible_and_changes_the_frozen_bfm() {
    let bfm = BfmFile::random(BfmConfig::compact_smpl(), 5).unwrap();
    let tp = bfm.config.token(TokenKind::TargetPose).unwrap().clone();
    let (count, size) = (tp.count, tp.input_size);
    let mut with = env(TaskKind::Direction, &bfm.config, true);
    let mut without = env(TaskKind::Direction, &bfm.config, false);
    assert!(without.obs_spec().index(TARGET_POSE).is_none());
    assert_eq!(
        with.obs_spec().fields[with.obs_spec().index(TARGET_POSE).unwrap()].1,
        count * size
    );
    let p_with = FrozenBfmPolicy::new(&bfm, &with.obs_spec()).unwrap();
    let p_without = FrozenBfmPolicy::new(&bfm, &without.obs_spec()).unwrap();

    for step in 0..2 {
        let (obs, t) = tensors(&mut with);
        let (_, t0) = tensors(&mut without);
        let values = field(&with, &obs, TARGET_POSE);
        let visible = field(&with, &obs, TARGET_POSE_VISIBLE);
        assert_eq!(values.len(), N * count * size);
        for i in 0..N {
            // Direction: a near pose (10 steps ahead) and a far pose (1 s ahead).
            let vis = &visible[i * count..(i + 1) * count];
            assert_eq!(&vis[..2], &[1.0, 1.0], "step {step} env {i}: {vis:?}");
            assert!(vis[2..].iter().all(|v| *v == 0.0), "{vis:?}");
            for k in 0..count {
                let tok = &values[(i * count + k) * size..(i * count + k + 1) * size];
                let nonzero = tok.iter().any(|v| *v != 0.0);
                assert_eq!(nonzero, k < 2, "step {step} env {i} token {k}");
            }
            // The time offsets of the two tokens.
            let t_near = values[(i * count) * size + size - 2];
            let t_far = values[(i * count + 1) * size + size - 2];
            assert!((t_near - 10.0 / 30.0).abs() < 1e-5 && (t_far - 1.0).abs() < 1e-5);
        }
        let mu = p_with.mean(&t).unwrap();
        let mu0 = p_without.mean(&t0).unwrap();
        let diff = (&mu - &mu0)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        // A random BFM responds weakly (1e-5 to 1e-3 here), far above float noise (1e-7).
        assert!(
            diff > 1e-5,
            "step {step}: the prompt does not change the action ({diff})"
        );
        let a: Vec<f32> = mu.flatten_all().unwrap().to_vec1().unwrap();
        with.step(&a).unwrap();
        without.step(&a).unwrap();
    }
}

#[test]
fn every_task_builds_its_prompt_tokens_and_long_jump_is_all_masked() {
    let bfm = BfmFile::random(BfmConfig::compact_smpl(), 5).unwrap();
    let count = bfm.config.token(TokenKind::TargetPose).unwrap().count;
    let mut lj = env(TaskKind::LongJump, &bfm.config, true);
    let (obs, t) = tensors(&mut lj);
    assert!(field(&lj, &obs, TARGET_POSE).iter().all(|v| *v == 0.0));
    assert!(field(&lj, &obs, TARGET_POSE_VISIBLE)
        .iter()
        .all(|v| *v == 0.0));
    // All-masked target poses: the same actions as no prompt fields at all.
    let mut plain = env(TaskKind::LongJump, &bfm.config, false);
    let (_, t0) = tensors(&mut plain);
    let a = FrozenBfmPolicy::new(&bfm, &lj.obs_spec())
        .unwrap()
        .mean(&t)
        .unwrap();
    let b = FrozenBfmPolicy::new(&bfm, &plain.obs_spec())
        .unwrap()
        .mean(&t0)
        .unwrap();
    let d = (&a - &b)
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    assert!(d < 1e-5, "{d}");

    // Steering: near steps 4..10 and a far pose, 8 tokens.
    let mut st = env(TaskKind::Steering, &bfm.config, true);
    let (obs, _) = tensors(&mut st);
    let vis = field(&st, &obs, TARGET_POSE_VISIBLE);
    for i in 0..N {
        let v = &vis[i * count..(i + 1) * count];
        assert_eq!(v.iter().filter(|x| **x == 1.0).count(), 8, "{v:?}");
    }

    // Reach (R_Hand far pose) and Strike build their tokens too.
    for task in [TaskKind::Reach, TaskKind::Strike] {
        let mut e = env(task, &bfm.config, true);
        let (obs, _) = tensors(&mut e);
        let vis = field(&e, &obs, TARGET_POSE_VISIBLE);
        assert!(vis.iter().all(|v| *v == 0.0 || *v == 1.0), "{task:?}");
        if task == TaskKind::Reach {
            assert_eq!(vis.iter().sum::<f32>(), N as f32, "{vis:?}");
        }
    }
}

#[test]
fn the_mean_prompt_token_averages_the_visible_embedded_prompt_tokens() {
    let file = BfmFile::random(BfmConfig::compact_smpl(), 3).unwrap();
    let mut e = env(TaskKind::Reach, &file.config, true);
    let spec = e.obs_spec();
    let (obs, t) = tensors(&mut e);
    let anchor = mean_prompt_token(&file, &spec, &obs).unwrap().unwrap();
    // Independently: embed the prompt alone (state token first, then the prompt's rows).
    let pose = file.config.token(TokenKind::TargetPose).unwrap();
    let values = t[spec.index(TARGET_POSE).unwrap()]
        .reshape((N, pose.count, pose.input_size))
        .unwrap();
    let visible = field(&e, &obs, TARGET_POSE_VISIBLE).to_vec();
    // (The terrain token, never masked, comes after the prompt's.)
    let terrain = t[spec.index("terrain").unwrap()]
        .reshape((N, 1, 256))
        .unwrap();
    let inputs = BfmInputs::new(t[spec.index("self_obs").unwrap()].clone())
        .with(
            TokenKind::TargetPose,
            values,
            Some(Tensor::from_slice(&visible, (N, pose.count), &Device::Cpu).unwrap()),
        )
        .with(TokenKind::Terrain, terrain, None);
    let bfm = Bfm::new(&file, &Device::Cpu, false).unwrap();
    let tokens = bfm.context(&inputs).unwrap().tokens;
    let d = file.config.transformer.d_model;
    let mut want = vec![0f32; d];
    let mut count = 0;
    for i in 0..N {
        for k in 0..pose.count {
            if visible[i * pose.count + k] > 0.5 {
                let row: Vec<f32> = tokens
                    .get(i)
                    .unwrap()
                    .get(1 + k)
                    .unwrap()
                    .to_vec1()
                    .unwrap();
                want.iter_mut().zip(row).for_each(|(w, x)| *w += x);
                count += 1;
            }
        }
    }
    assert!(
        count > 0 && count < N * pose.count,
        "Reach shows some tokens, not all"
    );
    for (a, w) in anchor.iter().zip(&want) {
        assert!(
            (a - w / count as f32).abs() < 1e-5,
            "{a} vs {}",
            w / count as f32
        );
    }
    // Long Jump's prompt is empty: no anchor.
    let mut lj = env(TaskKind::LongJump, &file.config, true);
    let obs = lj.observe().unwrap();
    assert!(mean_prompt_token(&file, &lj.obs_spec(), &obs)
        .unwrap()
        .is_none());
}
