//! The lean engine against the PyTorch golden fixtures, its determinism across batch sizes and
//! compositions, and its input checks. (The engine against the candle model:
//! `model/tests/engine_vs_candle.rs`.)

mod common;

use common::batch::{bits, golden_batch, golden_case_mu, max_abs_diff, random_batch, Batch};
use common::{fixture, fixture_dir, reference_config};
use tasktokens_runtime::config::{BfmConfig, TokenKind};
use tasktokens_runtime::engine::random::{random_bfm, random_task_encoder};
use tasktokens_runtime::engine::{
    Engine, EngineOptions, GroupInput, Kernel, StepInput, WeightStorage, Workspace,
};
use tasktokens_runtime::{BfmFile, TaskEncoderFile};

const TOLERANCE: f32 = 1e-5;

fn small_config() -> BfmConfig {
    reference_config(&fixture_dir())
}

/// The engine on the converted fixture against the PyTorch reference's action means and latents
/// in every case (the candle model is held to the same reference in `model/tests`).
#[test]
fn golden_fixtures_match_pytorch() {
    let dir = fixture_dir();
    let (bfm, enc) = fixture("test_task");
    assert_eq!(bfm.config, small_config());
    let engine = Engine::new(&bfm, &[&enc]).unwrap();
    let mut workspace = Workspace::new(&engine, 8);
    for case in ["full_task", "masked_task", "full_notask", "masked_notask"] {
        let batch = golden_batch(&dir, &bfm.config, case);
        let ours = batch.run(&engine, &mut workspace);
        let (mu, latent) = golden_case_mu(&dir, case);
        let d_torch = max_abs_diff(&ours, &mu);
        let d_latent = max_abs_diff(workspace.latents(), &latent);
        eprintln!("{case}: vs PyTorch {d_torch:e}, latent {d_latent:e}");
        assert!(
            d_torch <= TOLERANCE,
            "{case}: differs from PyTorch by {d_torch}"
        );
        assert!(
            d_latent <= TOLERANCE,
            "{case}: latent differs by {d_latent}"
        );
    }
}

fn v1_model() -> (BfmFile, Vec<TaskEncoderFile>) {
    let bfm = random_bfm(BfmConfig::masked_mimic_v1(), 7).unwrap();
    let tasks = vec![
        random_task_encoder(&bfm, "direction", 9, &[512, 512, 512], 8).unwrap(),
        random_task_encoder(&bfm, "steering", 12, &[512, 512, 512], 9).unwrap(),
    ];
    (bfm, tasks)
}

#[test]
fn reduced_precision_weights_stay_close() {
    let (bfm, tasks) = v1_model();
    let refs: Vec<&TaskEncoderFile> = tasks.iter().collect();
    let batch = random_batch(&bfm.config, 4, &[9, 12], 200);
    let full = Engine::new(&bfm, &refs).unwrap();
    let mut s = Workspace::new(&full, 4);
    let exact = batch.run(&full, &mut s);
    let scale = exact.iter().fold(0f32, |m, v| m.max(v.abs()));
    for storage in [WeightStorage::F16, WeightStorage::BF16] {
        let e = Engine::with_options(
            &bfm,
            &refs,
            EngineOptions {
                storage,
                kernel: None,
            },
        )
        .unwrap();
        assert!(e.weight_bytes() * 2 <= full.weight_bytes() + 1024);
        let mut s = Workspace::new(&e, 4);
        let d = max_abs_diff(&batch.run(&e, &mut s), &exact);
        eprintln!("{storage:?} weights: max abs diff {d:e} against f32 (largest |mu| {scale})");
        assert!(d < 0.1 * scale.max(1.0), "{storage:?}: {d}");
    }
}

/// Each character alone, all together, reversed, and mixed with others: the same bits.
fn check_determinism(
    bfm: &BfmFile,
    tasks: &[TaskEncoderFile],
    sizes: &[usize],
    b: usize,
    options: EngineOptions,
) {
    let refs: Vec<&TaskEncoderFile> = tasks.iter().collect();
    let engine = Engine::with_options(bfm, &refs, options).unwrap();
    let c = &bfm.config;
    let a = c.action_size;
    let batch = random_batch(c, b, sizes, 300);
    let mut workspace = Workspace::new(&engine, 2 * b);
    let alone: Vec<Vec<u32>> = (0..b)
        .map(|r| bits(&batch.select(c, &[r]).run(&engine, &mut workspace)))
        .collect();
    let all = bits(&batch.run(&engine, &mut workspace));
    for r in 0..b {
        assert_eq!(
            alone[r],
            all[r * a..(r + 1) * a],
            "row {r}: batch of {b} differs from batch of 1"
        );
    }
    let reversed: Vec<usize> = (0..b).rev().collect();
    let rev = bits(&batch.select(c, &reversed).run(&engine, &mut workspace));
    for (i, &r) in reversed.iter().enumerate() {
        assert_eq!(
            alone[r],
            rev[i * a..(i + 1) * a],
            "row {r} at position {i} of the reversed batch"
        );
    }
    // Interleave with other characters, some repeated.
    let mixed: Vec<usize> = (0..2 * b).map(|i| (i * 7 + 3) % b).collect();
    let out = bits(&batch.select(c, &mixed).run(&engine, &mut workspace));
    for (i, &r) in mixed.iter().enumerate() {
        assert_eq!(
            alone[r],
            out[i * a..(i + 1) * a],
            "row {r} at position {i} of a mixed batch"
        );
    }
}

#[test]
fn deterministic_across_batch_size_and_composition_v1() {
    let (bfm, tasks) = v1_model();
    check_determinism(&bfm, &tasks, &[9, 12], 8, EngineOptions::default());
}

/// Every kernel this CPU supports (the portable one always).
fn supported_kernels() -> Vec<Kernel> {
    Kernel::ALL.into_iter().filter(|k| k.supported()).collect()
}

#[test]
fn every_kernel_and_storage_gives_the_same_bits_as_the_portable_path() {
    let bfm = random_bfm(small_config(), 21).unwrap();
    let tasks = [random_task_encoder(&bfm, "a", 7, &[32], 22).unwrap()];
    let refs: Vec<&TaskEncoderFile> = tasks.iter().collect();
    let batch = random_batch(&bfm.config, 9, &[7], 23);
    let kernels = supported_kernels();
    eprintln!(
        "kernels on this CPU: {kernels:?}, detected {}",
        Kernel::detect()
    );
    for storage in [WeightStorage::F32, WeightStorage::F16, WeightStorage::BF16] {
        let run = |kernel| {
            let e = Engine::with_options(
                &bfm,
                &refs,
                EngineOptions {
                    storage,
                    kernel: Some(kernel),
                },
            )
            .unwrap();
            assert_eq!(e.kernel(), kernel);
            bits(&batch.run(&e, &mut Workspace::new(&e, 9)))
        };
        let reference = run(Kernel::Portable);
        for &k in &kernels {
            assert_eq!(run(k), reference, "{k} kernel, {storage:?} weights");
        }
    }
}

#[test]
fn every_kernel_is_deterministic_across_batch_size_and_composition() {
    let bfm = random_bfm(small_config(), 11).unwrap();
    let tasks = vec![
        random_task_encoder(&bfm, "a", 7, &[32], 12).unwrap(),
        random_task_encoder(&bfm, "b", 6, &[24, 40], 13).unwrap(),
    ];
    for kernel in supported_kernels() {
        let options = EngineOptions {
            storage: WeightStorage::F32,
            kernel: Some(kernel),
        };
        check_determinism(&bfm, &tasks, &[7, 5], 13, options);
    }
}

#[test]
fn a_kernel_the_cpu_lacks_is_refused_by_name() {
    let bfm = random_bfm(small_config(), 21).unwrap();
    for kernel in Kernel::ALL.into_iter().filter(|k| !k.supported()) {
        let options = EngineOptions {
            storage: WeightStorage::F32,
            kernel: Some(kernel),
        };
        let err = Engine::with_options(&bfm, &[], options)
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("kernel") && err.contains(kernel.name()),
            "{err}"
        );
    }
}

#[test]
fn masked_token_contents_do_not_matter() {
    let bfm = random_bfm(small_config(), 31).unwrap();
    let engine = Engine::new(&bfm, &[]).unwrap();
    let mut workspace = Workspace::new(&engine, 8);
    let batch = random_batch(&bfm.config, 8, &[], 32);
    let plain = bits(&batch.run(&engine, &mut workspace));
    let mut flipped = batch.clone();
    for (_, values, visible) in flipped.groups.iter_mut() {
        if let Some(vis) = visible {
            let per = values.len() / vis.len();
            for (i, v) in vis.iter().enumerate() {
                if *v == 0 {
                    values[i * per..(i + 1) * per]
                        .iter_mut()
                        .for_each(|x| *x = 1e6);
                }
            }
        }
    }
    assert_eq!(plain, bits(&flipped.run(&engine, &mut workspace)));
    // Leaving a fully masked group out is the same as listing it.
    let mut dropped = batch.clone();
    dropped
        .groups
        .retain(|(k, _, _)| *k != TokenKind::Object && *k != TokenKind::Text);
    for r in 0..8 {
        if r % 4 >= 2 {
            continue; // these rows have text and object visible
        }
        let one = bits(
            &dropped
                .select(&bfm.config, &[r])
                .run(&engine, &mut workspace),
        );
        let a = bfm.config.action_size;
        assert_eq!(one, plain[r * a..(r + 1) * a], "row {r}");
    }
}

#[test]
fn bad_inputs_are_rejected() {
    let bfm = random_bfm(small_config(), 41).unwrap();
    let task = random_task_encoder(&bfm, "a", 7, &[32], 42).unwrap();
    let engine = Engine::new(&bfm, &[&task]).unwrap();
    let mut workspace = Workspace::new(&engine, 4);
    let good = random_batch(&bfm.config, 4, &[7], 43);
    let try_run = |b: &Batch, workspace: &mut Workspace| {
        let groups: Vec<GroupInput<'_>> = b
            .groups
            .iter()
            .map(|(k, v, m)| GroupInput {
                kind: *k,
                values: v,
                visible: m.as_deref(),
            })
            .collect();
        let input = StepInput {
            batch: b.batch,
            self_obs: &b.self_obs,
            groups: &groups,
            tasks: &b.tasks,
            task_inputs: &b.task_inputs,
            task_input_stride: b.stride,
        };
        let mut out = vec![0.0; b.batch * bfm.config.action_size];
        workspace
            .step(&engine, &input, &mut out)
            .map_err(|e| e.to_string())
    };
    assert!(try_run(&good, &mut workspace).is_ok());
    let mut b = good.clone();
    b.self_obs.pop();
    assert!(try_run(&b, &mut workspace)
        .unwrap_err()
        .contains("self_obs"));
    let mut b = good.clone();
    b.groups.retain(|(k, _, _)| *k != TokenKind::Terrain);
    assert!(try_run(&b, &mut workspace)
        .unwrap_err()
        .contains("never masked"));
    let mut b = good.clone();
    b.tasks[0] = Some(3);
    assert!(try_run(&b, &mut workspace)
        .unwrap_err()
        .contains("no task 3"));
    let mut b = good.clone();
    let dup = b.groups[0].clone();
    b.groups.push(dup);
    assert!(try_run(&b, &mut workspace).unwrap_err().contains("twice"));
    let big = good.select(&bfm.config, &[0, 1, 2, 3, 0]);
    assert!(try_run(&big, &mut workspace)
        .unwrap_err()
        .contains("at most 4"));
    let mut b = good.clone();
    let t = b
        .groups
        .iter_mut()
        .find(|g| g.0 == TokenKind::Terrain)
        .unwrap();
    t.2 = Some(vec![1; 4]);
    assert!(try_run(&b, &mut workspace)
        .unwrap_err()
        .contains("never be masked"));
    // A workspace belongs to one engine.
    let other = Engine::new(&bfm, &[&task]).unwrap();
    let groups: Vec<GroupInput<'_>> = good
        .groups
        .iter()
        .map(|(k, v, m)| GroupInput {
            kind: *k,
            values: v,
            visible: m.as_deref(),
        })
        .collect();
    let input = StepInput {
        batch: 4,
        self_obs: &good.self_obs,
        groups: &groups,
        tasks: &good.tasks,
        task_inputs: &good.task_inputs,
        task_input_stride: good.stride,
    };
    let mut out = vec![0.0; 4 * bfm.config.action_size];
    assert!(workspace.step(&other, &input, &mut out).is_err());
}

#[test]
fn engine_is_send_and_sync_and_shares_across_threads() {
    fn assert_send_sync<T: Send + Sync>() {}
    assert_send_sync::<Engine>();
    assert_send_sync::<Workspace>();
    let bfm = random_bfm(small_config(), 51).unwrap();
    let engine = std::sync::Arc::new(Engine::new(&bfm, &[]).unwrap());
    let batch = random_batch(&bfm.config, 4, &[], 52);
    let here = batch.run(&engine, &mut Workspace::new(&engine, 4));
    let handles: Vec<_> = (0..2)
        .map(|_| {
            let (e, b) = (engine.clone(), batch.clone());
            std::thread::spawn(move || b.run(&e, &mut Workspace::new(&e, 4)))
        })
        .collect();
    for h in handles {
        assert_eq!(bits(&h.join().unwrap()), bits(&here));
    }
}
