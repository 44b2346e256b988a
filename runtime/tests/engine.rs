//! The lean engine against the candle model and the PyTorch golden fixtures, its determinism
//! across batch sizes and compositions, and its input checks.

mod common;

use std::path::Path;

use candle_core::{DType, Device, Tensor};
use common::{convert_reference, fixture_dir, reference_config};
use tasktokens_model::convert::Converted;
use tasktokens_model::{Bfm, BfmInputs, TaskEncoder};
use tasktokens_runtime::config::{BfmConfig, TokenKind};
use tasktokens_runtime::engine::random::{random_bfm, random_task_encoder, random_values};
use tasktokens_runtime::engine::{
    Engine, EngineOptions, GroupInput, Kernel, StepInput, WeightStorage, Workspace,
};
use tasktokens_runtime::{BfmFile, TaskEncoderFile};

const TOLERANCE: f32 = 1e-5;

/// Owned inputs of a batch, viewable as a [`StepInput`].
#[derive(Clone, Debug)]
struct Batch {
    batch: usize,
    self_obs: Vec<f32>,
    groups: Vec<(TokenKind, Vec<f32>, Option<Vec<u8>>)>,
    tasks: Vec<Option<usize>>,
    task_inputs: Vec<f32>,
    stride: usize,
}

impl Batch {
    fn run(&self, engine: &Engine, workspace: &mut Workspace) -> Vec<f32> {
        let groups: Vec<GroupInput<'_>> = self
            .groups
            .iter()
            .map(|(kind, values, visible)| GroupInput {
                kind: *kind,
                values,
                visible: visible.as_deref(),
            })
            .collect();
        let input = StepInput {
            batch: self.batch,
            self_obs: &self.self_obs,
            groups: &groups,
            tasks: &self.tasks,
            task_inputs: &self.task_inputs,
            task_input_stride: self.stride,
        };
        let mut out = vec![f32::NAN; self.batch * engine.action_size()];
        workspace.step(engine, &input, &mut out).unwrap();
        out
    }

    /// The rows `rows` (in that order) as a new batch.
    fn select(&self, bfm: &BfmConfig, rows: &[usize]) -> Batch {
        let s = bfm.self_obs_size();
        let pick = |v: &[f32], w: usize| {
            rows.iter()
                .flat_map(|&r| v[r * w..(r + 1) * w].to_vec())
                .collect::<Vec<_>>()
        };
        let groups = self
            .groups
            .iter()
            .map(|(kind, values, visible)| {
                let spec = bfm.token(*kind).unwrap();
                let vis = visible.as_ref().map(|v| {
                    rows.iter()
                        .flat_map(|&r| v[r * spec.count..(r + 1) * spec.count].to_vec())
                        .collect()
                });
                (*kind, pick(values, spec.count * spec.input_size), vis)
            })
            .collect();
        Batch {
            batch: rows.len(),
            self_obs: pick(&self.self_obs, s),
            groups,
            tasks: if self.tasks.is_empty() {
                vec![]
            } else {
                rows.iter().map(|&r| self.tasks[r]).collect()
            },
            task_inputs: pick(&self.task_inputs, self.stride),
            stride: self.stride,
        }
    }

    /// The same batch through the candle model.
    fn candle(&self, model: &Bfm, encoders: &[TaskEncoder]) -> Vec<f32> {
        let dev = Device::Cpu;
        let c = model.config();
        let b = self.batch;
        let mut inputs = BfmInputs::new(
            Tensor::from_vec(self.self_obs.clone(), (b, c.self_obs_size()), &dev).unwrap(),
        );
        for (kind, values, visible) in &self.groups {
            let spec = c.token(*kind).unwrap();
            let v =
                Tensor::from_vec(values.clone(), (b, spec.count, spec.input_size), &dev).unwrap();
            let vis = visible.as_ref().map(|m| {
                Tensor::from_vec(
                    m.iter().map(|&x| x as f32).collect::<Vec<_>>(),
                    (b, spec.count),
                    &dev,
                )
                .unwrap()
            });
            inputs = inputs.with(*kind, v, vis);
        }
        if self.tasks.iter().any(Option::is_some) {
            let d = c.transformer.d_model;
            let mut token = vec![0f32; b * d];
            let mut vis = vec![0f32; b];
            for (r, t) in self.tasks.iter().enumerate() {
                if let Some(t) = t {
                    let n = encoders[*t].config().input_size;
                    let x = Tensor::from_vec(
                        self.task_inputs[r * self.stride..r * self.stride + n].to_vec(),
                        (1, n),
                        &dev,
                    )
                    .unwrap();
                    let out: Vec<f32> = encoders[*t]
                        .forward(&x)
                        .unwrap()
                        .flatten_all()
                        .unwrap()
                        .to_vec1()
                        .unwrap();
                    token[r * d..(r + 1) * d].copy_from_slice(&out);
                    vis[r] = 1.0;
                }
            }
            inputs = inputs.with(
                TokenKind::Task,
                Tensor::from_vec(token, (b, 1, d), &dev).unwrap(),
                Some(Tensor::from_vec(vis, (b, 1), &dev).unwrap()),
            );
        }
        model
            .forward(&inputs)
            .unwrap()
            .mu
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap()
    }
}

fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

/// A random batch: per row a visibility pattern chosen by `row % 4` (0: case (a) = history +
/// task; 1: + 2 target poses; 2: text and object, no task; 3: everything visible, task 1 when
/// there are two tasks), with random values everywhere (masked tokens included).
fn random_batch(c: &BfmConfig, b: usize, tasks: &[usize], seed: u64) -> Batch {
    let mut seed = seed;
    let mut next = |n: usize| {
        seed += 1;
        random_values(n, seed)
    };
    let mut groups = Vec::new();
    for spec in &c.tokens {
        if matches!(spec.kind, TokenKind::State | TokenKind::Task) {
            continue;
        }
        let values = next(b * spec.count * spec.input_size);
        let visible = spec.maskable.then(|| {
            (0..b)
                .flat_map(|r| {
                    (0..spec.count).map(move |t| {
                        let p = r % 4;
                        let vis = match spec.kind {
                            TokenKind::History => p != 2 || t % 2 == 0,
                            TokenKind::TargetPose => (p == 1 && t < 2) || p == 3,
                            TokenKind::Text | TokenKind::Object => p >= 2,
                            _ => true,
                        };
                        vis as u8
                    })
                })
                .collect()
        });
        groups.push((spec.kind, values, visible));
    }
    let stride = tasks.iter().copied().max().unwrap_or(0);
    let task_of = |r: usize| match (r % 4, tasks.len()) {
        (_, 0) | (2, _) => None,
        (3, n) if n > 1 => Some(1),
        _ => Some(0),
    };
    Batch {
        batch: b,
        self_obs: next(b * c.self_obs_size()),
        groups,
        tasks: (0..b).map(task_of).collect(),
        task_inputs: next(b * stride.max(1)),
        stride: stride.max(1),
    }
}

fn small_config() -> BfmConfig {
    reference_config(&fixture_dir())
}

fn convert_fixture(dir: &Path) -> Converted {
    convert_reference(dir, "test_task")
}

/// Case `case` of a golden `cases.safetensors` as a batch (task 0 when the case has a task).
fn golden_batch(dir: &Path, bfm: &BfmConfig, case: &str) -> Batch {
    let cases =
        candle_core::safetensors::load(dir.join("cases.safetensors"), &Device::Cpu).unwrap();
    let get = |f: &str| cases.get(&format!("{case}.{f}")).cloned();
    let f32s = |t: Tensor| -> Vec<f32> { t.flatten_all().unwrap().to_vec1().unwrap() };
    let self_obs = get("self_obs").unwrap();
    let b = self_obs.dim(0).unwrap();
    let mut groups = Vec::new();
    for (kind, name) in [
        (TokenKind::History, "history"),
        (TokenKind::TargetPose, "target_pose"),
        (TokenKind::Text, "text"),
        (TokenKind::Object, "object"),
        (TokenKind::Terrain, "terrain"),
    ] {
        assert!(bfm.token(kind).is_some());
        let vis = get(&format!("{name}_visible")).map(|v| {
            v.to_dtype(DType::U8)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1::<u8>()
                .unwrap()
        });
        groups.push((kind, f32s(get(name).unwrap()), vis));
    }
    let (tasks, task_inputs, stride) = match get("task_input").filter(|_| case.ends_with("_task")) {
        Some(t) => {
            let n = t.dim(1).unwrap();
            (vec![Some(0); b], f32s(t), n)
        }
        None => (vec![], vec![], 0),
    };
    Batch {
        batch: b,
        self_obs: f32s(self_obs),
        groups,
        tasks,
        task_inputs,
        stride,
    }
}

fn golden_case_mu(dir: &Path, case: &str) -> (Vec<f32>, Vec<f32>) {
    let cases =
        candle_core::safetensors::load(dir.join("cases.safetensors"), &Device::Cpu).unwrap();
    let v = |f: &str| -> Vec<f32> {
        cases[&format!("{case}.{f}")]
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap()
    };
    (v("mu"), v("latent"))
}

fn check_golden(dir: &Path, expect_config: Option<BfmConfig>) {
    let conv = convert_fixture(dir);
    if let Some(c) = expect_config {
        assert_eq!(conv.bfm.config, c);
    }
    let enc_file = conv.task_encoder.as_ref().unwrap();
    let engine = Engine::new(&conv.bfm, &[enc_file]).unwrap();
    let model = Bfm::new(&conv.bfm, &Device::Cpu, false).unwrap();
    let enc = TaskEncoder::new(enc_file, &Device::Cpu, false).unwrap();
    let mut workspace = Workspace::new(&engine, 8);
    for case in ["full_task", "masked_task", "full_notask", "masked_notask"] {
        let batch = golden_batch(dir, &conv.bfm.config, case);
        let ours = batch.run(&engine, &mut workspace);
        let (mu, latent) = golden_case_mu(dir, case);
        let candle = batch.candle(&model, std::slice::from_ref(&enc));
        let d_torch = max_abs_diff(&ours, &mu);
        let d_candle = max_abs_diff(&ours, &candle);
        let d_latent = max_abs_diff(workspace.latents(), &latent);
        eprintln!("{case}: vs PyTorch {d_torch:e}, vs candle {d_candle:e}, latent {d_latent:e}");
        assert!(
            d_torch <= TOLERANCE,
            "{case}: differs from PyTorch by {d_torch}"
        );
        assert!(
            d_candle <= TOLERANCE,
            "{case}: differs from candle by {d_candle}"
        );
        assert!(
            d_latent <= TOLERANCE,
            "{case}: latent differs by {d_latent}"
        );
    }
}

#[test]
fn golden_fixtures_match_pytorch_and_candle() {
    check_golden(&fixture_dir(), None);
}

/// Opt-in: set `TASKTOKENS_V1_REFERENCE` to a folder written by
/// `python tools/reference/bfm_reference.py --config v1 --out DIR`.
#[test]
fn v1_reference_when_requested() {
    let Ok(dir) = std::env::var("TASKTOKENS_V1_REFERENCE") else {
        eprintln!("skipped: TASKTOKENS_V1_REFERENCE is not set");
        return;
    };
    check_golden(Path::new(&dir), Some(BfmConfig::masked_mimic_v1()));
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
fn random_v1_model_matches_candle() {
    let (bfm, tasks) = v1_model();
    let refs: Vec<&TaskEncoderFile> = tasks.iter().collect();
    let engine = Engine::new(&bfm, &refs).unwrap();
    let model = Bfm::new(&bfm, &Device::Cpu, false).unwrap();
    let encs: Vec<TaskEncoder> = tasks
        .iter()
        .map(|t| TaskEncoder::new(t, &Device::Cpu, false).unwrap())
        .collect();
    let batch = random_batch(&bfm.config, 5, &[9, 12], 100);
    let mut workspace = Workspace::new(&engine, 5);
    let ours = batch.run(&engine, &mut workspace);
    let candle = batch.candle(&model, &encs);
    let d = max_abs_diff(&ours, &candle);
    let scale = candle.iter().fold(0f32, |m, v| m.max(v.abs()));
    eprintln!("random v1: max abs diff {d:e} (largest |mu| {scale})");
    assert!(d <= TOLERANCE, "differs from candle by {d}");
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
