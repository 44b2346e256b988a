//! Criterion benchmarks of the lean engine on a randomly initialised MaskedMimic v1 model (one
//! thread): per-step latency at 1, 8, 64 and 256 characters for (a) Task Tokens only and (b) with
//! 2 target-pose tokens, f16 weights, the candle model as a baseline, the bundled (game-size) BFM
//! at 1, 8 and 64 characters, task-switch cost, load time, and the matrix kernel against the
//! `gemm` crate (x86-v4). Every benchmark of our engine carries the name of the kernel it ran
//! (`avx512`, `avx2`, `neon`, `portable`) in its id, so that results from different CPUs are never
//! read as one series.
//!
//! `cargo bench --bench engine` (add `-- step/` etc. to filter).

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

use candle_core::{Device, Tensor};
use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use tasktokens_model::{Bfm, BfmInputs, TaskEncoder};
use tasktokens_runtime::config::{BfmConfig, TokenKind};
use tasktokens_runtime::engine::kernel_bench::Linear;
use tasktokens_runtime::engine::random::{
    random_bfm, random_task_encoder, random_values, RandomBatch,
};
use tasktokens_runtime::engine::{Engine, EngineOptions, Kernel, WeightStorage, Workspace};
use tasktokens_runtime::{BfmFile, TaskEncoderFile};

struct Counting;
static ALLOCS: AtomicU64 = AtomicU64::new(0);

// SAFETY: forwards to the system allocator.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        ALLOCS.fetch_add(1, Ordering::Relaxed);
        unsafe { System.alloc(l) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        unsafe { System.dealloc(p, l) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

fn allocations_of(mut f: impl FnMut()) -> u64 {
    f();
    let before = ALLOCS.load(Ordering::Relaxed);
    f();
    ALLOCS.load(Ordering::Relaxed) - before
}

const BATCHES: [usize; 4] = [1, 8, 64, 256];

fn model() -> (BfmFile, TaskEncoderFile, TaskEncoderFile) {
    let bfm = random_bfm(BfmConfig::masked_mimic_v1(), 0).unwrap();
    let t0 = random_task_encoder(&bfm, "direction", 9, &[512, 512, 512], 1).unwrap();
    let t1 = random_task_encoder(&bfm, "steering", 9, &[512, 512, 512], 3).unwrap();
    (bfm, t0, t1)
}

fn configure(g: &mut criterion::BenchmarkGroup<'_, criterion::measurement::WallTime>) {
    g.sample_size(20)
        .warm_up_time(Duration::from_millis(500))
        .measurement_time(Duration::from_secs(3));
}

fn steps(c: &mut Criterion) {
    let (bfm, t0, _) = model();
    let config = bfm.config.clone();
    for (label, storage) in [
        ("ours_f32", WeightStorage::F32),
        ("ours_f16", WeightStorage::F16),
    ] {
        let engine = Engine::with_options(
            &bfm,
            &[&t0],
            EngineOptions {
                storage,
                kernel: None,
            },
        )
        .unwrap();
        let mut workspace = Workspace::new(&engine, 256);
        let kernel = engine.kernel();
        let mut g = c.benchmark_group("step");
        configure(&mut g);
        for (case, targets) in [("a", 0), ("b", 2)] {
            let full = RandomBatch::new(&config, 256, targets, Some((0, 9)), 2);
            for b in BATCHES {
                if storage == WeightStorage::F16 && b > 8 {
                    continue;
                }
                let batch = full.first_rows(&config, b);
                let groups = batch.groups();
                let input = batch.input(&groups);
                let mut out = vec![0f32; b * config.action_size];
                let allocs = allocations_of(|| workspace.step(&engine, &input, &mut out).unwrap());
                eprintln!("{label} ({kernel}) case {case} B={b}: {allocs} allocations per step");
                g.bench_with_input(
                    BenchmarkId::new(format!("{label}_{kernel}/{case}"), b),
                    &b,
                    |bench, _| bench.iter(|| workspace.step(&engine, &input, &mut out).unwrap()),
                );
            }
        }
        g.finish();
    }
}

/// The candle model as the controller runs it: task encoder, then the full masked sequence.
fn candle_baseline(c: &mut Criterion) {
    let (bfm, t0, _) = model();
    let config = bfm.config.clone();
    let dev = Device::Cpu;
    let model = Bfm::new(&bfm, &dev, false).unwrap();
    let enc = TaskEncoder::new(&t0, &dev, false).unwrap();
    let mut g = c.benchmark_group("step");
    configure(&mut g);
    g.sample_size(10);
    for (case, targets) in [("a", 0), ("b", 2)] {
        for b in [1, 8, 64] {
            let batch = RandomBatch::new(&config, b, targets, Some((0, 9)), 2);
            let mut inputs = BfmInputs::new(
                Tensor::from_vec(batch.self_obs.clone(), (b, config.self_obs_size()), &dev)
                    .unwrap(),
            );
            for (kind, values, vis) in &batch.groups {
                let spec = config.token(*kind).unwrap();
                let v = Tensor::from_vec(values.clone(), (b, spec.count, spec.input_size), &dev)
                    .unwrap();
                let m = vis.as_ref().map(|m| {
                    Tensor::from_vec(
                        m.iter().map(|&x| x as f32).collect::<Vec<_>>(),
                        (b, spec.count),
                        &dev,
                    )
                    .unwrap()
                });
                inputs = inputs.with(*kind, v, m);
            }
            let task_x = Tensor::from_vec(batch.task_inputs.clone(), (b, 9), &dev).unwrap();
            let run = |inputs: &BfmInputs| {
                let token = enc.forward(&task_x).unwrap();
                let mut i = inputs.clone();
                i.groups.insert(
                    TokenKind::Task,
                    tasktokens_model::GroupInput {
                        values: token,
                        visible: None,
                    },
                );
                model
                    .forward(&i)
                    .unwrap()
                    .mu
                    .flatten_all()
                    .unwrap()
                    .to_vec1::<f32>()
                    .unwrap()
            };
            let allocs = allocations_of(|| {
                run(&inputs);
            });
            eprintln!("candle case {case} B={b}: {allocs} allocations per step");
            g.bench_with_input(
                BenchmarkId::new(format!("candle/{case}"), b),
                &b,
                |bench, _| bench.iter(|| run(&inputs)),
            );
        }
    }
    g.finish();
}

/// The bundled BFM and Direction encoder (case a: Task Tokens only), the size a game runs.
fn bundled(c: &mut Criterion) {
    let root = env!("CARGO_MANIFEST_DIR");
    let bfm = BfmFile::load(format!("{root}/models/bfm.safetensors")).unwrap();
    let task = TaskEncoderFile::load(format!("{root}/models/direction.safetensors")).unwrap();
    let config = bfm.config.clone();
    let engine = Engine::new(&bfm, &[&task]).unwrap();
    let kernel = engine.kernel();
    let mut workspace = Workspace::new(&engine, 64);
    let mut g = c.benchmark_group("step_bundled");
    configure(&mut g);
    let full = RandomBatch::new(&config, 64, 0, Some((0, task.config.input_size)), 2);
    for b in [1, 8, 64] {
        let batch = full.first_rows(&config, b);
        let groups = batch.groups();
        let input = batch.input(&groups);
        let mut out = vec![0f32; b * config.action_size];
        g.bench_with_input(
            BenchmarkId::new(format!("ours_f32_{kernel}/a"), b),
            &b,
            |bench, _| bench.iter(|| workspace.step(&engine, &input, &mut out).unwrap()),
        );
    }
    g.finish();
}

fn task_switch(c: &mut Criterion) {
    let (bfm, t0, t1) = model();
    let config = bfm.config.clone();
    let engine = Engine::new(&bfm, &[&t0, &t1]).unwrap();
    let mut workspace = Workspace::new(&engine, 8);
    let mut g = c.benchmark_group("task_switch");
    configure(&mut g);
    for b in [1, 8] {
        let batch0 = RandomBatch::new(&config, b, 0, Some((0, 9)), 2);
        let mut batch1 = batch0.clone();
        batch1.tasks.iter_mut().for_each(|t| *t = Some(1));
        let (g0, g1) = (batch0.groups(), batch1.groups());
        let (i0, i1) = (batch0.input(&g0), batch1.input(&g1));
        let mut out = vec![0f32; b * config.action_size];
        g.bench_with_input(
            BenchmarkId::new("two_steps_same_task", b),
            &b,
            |bench, _| {
                bench.iter(|| {
                    workspace.step(&engine, &i0, &mut out).unwrap();
                    workspace.step(&engine, &i0, &mut out).unwrap();
                })
            },
        );
        g.bench_with_input(
            BenchmarkId::new("two_steps_switching_task", b),
            &b,
            |bench, _| {
                bench.iter(|| {
                    workspace.step(&engine, &i0, &mut out).unwrap();
                    workspace.step(&engine, &i1, &mut out).unwrap();
                })
            },
        );
    }
    g.bench_function("add_task_encoder", |bench| {
        bench.iter(|| {
            let mut e = engine.clone();
            e.add_task(&bfm, &t1).unwrap()
        })
    });
    g.finish();
}

fn load(c: &mut Criterion) {
    let (bfm, t0, _) = model();
    let bytes = bfm.to_bytes().unwrap();
    let mut g = c.benchmark_group("load");
    configure(&mut g);
    g.sample_size(10);
    g.bench_function("bfm_file_from_bytes", |b| {
        b.iter(|| BfmFile::from_bytes(&bytes).unwrap())
    });
    g.bench_function("engine_new_f32", |b| {
        b.iter(|| Engine::new(&bfm, &[&t0]).unwrap())
    });
    g.bench_function("engine_new_f16", |b| {
        b.iter(|| {
            Engine::with_options(
                &bfm,
                &[&t0],
                EngineOptions {
                    storage: WeightStorage::F16,
                    kernel: None,
                },
            )
            .unwrap()
        })
    });
    let engine = Engine::new(&bfm, &[&t0]).unwrap();
    g.bench_function("workspace_new_256", |b| {
        b.iter(|| Workspace::new(&engine, 256))
    });
    g.finish();
}

/// The kernel behind every product (512 -> 1536, the packed q/k/v projection) against `gemm`.
fn kernel(c: &mut Criterion) {
    let (n, k) = (1536, 512);
    let w = random_values(n * k, 5);
    let bias = random_values(n, 6);
    let ours = Linear::new(&w, &bias, n, k, WeightStorage::F32);
    let ours_id = format!("ours_{}", Kernel::detect());
    // gemm wants W^T [k, n] (row-major) for x W^T.
    let mut wt = vec![0f32; k * n];
    for o in 0..n {
        for i in 0..k {
            wt[i * n + o] = w[o * k + i];
        }
    }
    let mut g = c.benchmark_group("linear_512x1536");
    configure(&mut g);
    for m in [18, 144, 1152] {
        let x = random_values(m * k, 7);
        let mut out = vec![0f32; m * n];
        let gemm_call = |out: &mut [f32]| unsafe {
            for r in 0..m {
                out[r * n..(r + 1) * n].copy_from_slice(&bias);
            }
            gemm::gemm(
                m,
                n,
                k,
                out.as_mut_ptr(),
                1,
                n as isize,
                true,
                x.as_ptr(),
                1,
                k as isize,
                wt.as_ptr(),
                1,
                n as isize,
                1.0f32,
                1.0f32,
                false,
                false,
                false,
                gemm::Parallelism::None,
            );
        };
        let a_ours = allocations_of(|| ours.forward(&x, m, false, &mut out));
        let a_gemm = allocations_of(|| gemm_call(&mut out));
        eprintln!("linear 512x1536 M={m}: ours {a_ours} allocations per call, gemm {a_gemm}");
        g.bench_with_input(BenchmarkId::new(&ours_id, m), &m, |b, _| {
            b.iter(|| ours.forward(&x, m, false, &mut out))
        });
        g.bench_with_input(BenchmarkId::new("gemm_x86v4", m), &m, |b, _| {
            b.iter(|| gemm_call(&mut out))
        });
    }
    g.finish();
}

criterion_group!(
    benches,
    steps,
    candle_baseline,
    bundled,
    task_switch,
    load,
    kernel
);
criterion_main!(benches);
