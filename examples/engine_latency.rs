//! Per-step latency of the lean engine, one thread, zero allocations per step: on a randomly
//! initialised MaskedMimic v1 model by default, or on given model files (`--bfm` and `--encoder`,
//! e.g. the bundled ones). `tools/compare/compare.py` runs it to time our engine in the same run
//! as ONNX Runtime and PyTorch, on the same weights and inputs.
//!
//! ```text
//! cargo run --release --example engine_latency -- [--json] [--batches 1,8,64,256]
//!     [--cases a,b] [--storage f32|f16|bf16] [--kernel avx512|avx2|neon|portable]
//!     [--budget-s 3] [--write DIR] [--bfm FILE --encoder FILE]
//! ```
//!
//! The kernel the engine runs (detected, or `--kernel`) is printed with every result.
//!
//! Case `a`: Task Tokens only (state + 15 history + task + terrain, which v1 never masks);
//! case `b`: the same + 2 target-pose tokens. `--write DIR` saves the model files, the inputs
//! (256 characters; smaller batches take the first rows) and our action means per case and batch.

use std::collections::HashMap;
use std::time::Instant;

use tasktokens_runtime::config::BfmConfig;
use tasktokens_runtime::engine::random::{random_bfm, random_task_encoder, RandomBatch};
use tasktokens_runtime::engine::{Engine, EngineOptions, Kernel, WeightStorage, Workspace};
use tasktokens_runtime::{BfmFile, TaskEncoderFile};

/// Seeds shared with `tools/compare` (which reads the files written with `--write`).
const BFM_SEED: u64 = 0;
const TASK_SEED: u64 = 1;
const INPUT_SEED: u64 = 2;
const TASK_INPUT: usize = 9;

fn arg(args: &[String], name: &str) -> Option<String> {
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1).cloned())
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    let i = ((sorted.len() as f64 - 1.0) * q).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let json = args.iter().any(|a| a == "--json");
    let batches: Vec<usize> = arg(&args, "--batches")
        .unwrap_or_else(|| "1,8,64,256".into())
        .split(',')
        .map(|s| s.parse())
        .collect::<Result<_, _>>()?;
    let cases: Vec<String> = arg(&args, "--cases")
        .unwrap_or_else(|| "a,b".into())
        .split(',')
        .map(String::from)
        .collect();
    let storage = match arg(&args, "--storage").as_deref() {
        None | Some("f32") => WeightStorage::F32,
        Some("f16") => WeightStorage::F16,
        Some("bf16") => WeightStorage::BF16,
        Some(s) => return Err(format!("unknown storage {s}").into()),
    };
    let budget: f64 = arg(&args, "--budget-s").map_or(Ok(3.0), |s| s.parse())?;
    let write = arg(&args, "--write");

    let kernel = match arg(&args, "--kernel") {
        None => None,
        Some(name) => Some(
            Kernel::ALL
                .into_iter()
                .find(|k| k.name() == name)
                .ok_or_else(|| format!("unknown kernel {name}"))?,
        ),
    };
    let (bfm, task) = match (arg(&args, "--bfm"), arg(&args, "--encoder")) {
        (None, None) => {
            let bfm = random_bfm(BfmConfig::masked_mimic_v1(), BFM_SEED)?;
            let task =
                random_task_encoder(&bfm, "direction", TASK_INPUT, &[512, 512, 512], TASK_SEED)?;
            (bfm, task)
        }
        (Some(b), Some(t)) => (BfmFile::load(b)?, TaskEncoderFile::load(t)?),
        _ => return Err("--bfm and --encoder go together".into()),
    };
    let config = bfm.config.clone();
    let task_input = task.config.input_size;
    let engine = Engine::with_options(&bfm, &[&task], EngineOptions { storage, kernel })?;
    let kernel = engine.kernel();
    let max_b = batches.iter().copied().max().unwrap_or(1);
    let mut workspace = Workspace::new(&engine, max_b);
    let mut outputs: HashMap<String, Vec<f32>> = HashMap::new();
    if let Some(dir) = &write {
        std::fs::create_dir_all(dir)?;
        bfm.save(format!("{dir}/bfm.safetensors"))?;
        task.save(format!("{dir}/task.safetensors"))?;
    }
    for case in &cases {
        let targets = match case.as_str() {
            "a" => 0,
            "b" => 2,
            other => return Err(format!("unknown case {other}").into()),
        };
        let full = RandomBatch::new(&config, max_b, targets, Some((0, task_input)), INPUT_SEED);
        if let Some(dir) = &write {
            write_inputs(&format!("{dir}/inputs_{case}.safetensors"), &config, &full)?;
        }
        for &b in &batches {
            let batch = full.first_rows(&config, b);
            let groups = batch.groups();
            let input = batch.input(&groups);
            let mut actions = vec![0f32; b * engine.action_size()];
            for _ in 0..3 {
                workspace.step(&engine, &input, &mut actions)?;
            }
            let t0 = Instant::now();
            workspace.step(&engine, &input, &mut actions)?;
            let est = t0.elapsed().as_secs_f64();
            let iters = ((budget / est.max(1e-6)) as usize).clamp(10, 2000);
            let mut times = Vec::with_capacity(iters);
            for _ in 0..iters {
                let t = Instant::now();
                workspace.step(&engine, &input, &mut actions)?;
                times.push(t.elapsed().as_secs_f64() * 1e3);
            }
            times.sort_by(|a, b| a.total_cmp(b));
            let (median, p99) = (percentile(&times, 0.5), percentile(&times, 0.99));
            let tokens = batch.visible_tokens(&config);
            if json {
                println!(
                    "{{\"impl\":\"ours\",\"kernel\":\"{kernel}\",\"case\":\"{case}\",\"storage\":\"{storage:?}\",\"batch\":{b},\"tokens\":{tokens},\"median_ms\":{median:.4},\"p99_ms\":{p99:.4},\"iters\":{iters}}}"
                );
            } else {
                println!("case {case} B={b:<4} tokens/char {tokens}  median {median:9.3} ms  p99 {p99:9.3} ms  ({iters} steps, {storage:?}, {kernel} kernel)");
            }
            outputs.insert(format!("{case}.mu.{b}"), actions);
        }
    }
    if let Some(dir) = &write {
        let bytes: Vec<(String, Vec<usize>, Vec<u8>)> = outputs
            .iter()
            .map(|(k, v)| {
                (
                    k.clone(),
                    vec![v.len() / engine.action_size(), engine.action_size()],
                    le_bytes(v),
                )
            })
            .collect();
        save(&format!("{dir}/ours.safetensors"), &bytes)?;
    }
    Ok(())
}

fn le_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

fn save(
    path: &str,
    tensors: &[(String, Vec<usize>, Vec<u8>)],
) -> Result<(), Box<dyn std::error::Error>> {
    use safetensors::tensor::{Dtype, TensorView};
    let views = tensors
        .iter()
        .map(|(n, shape, data)| {
            let dtype = if data.len() == shape.iter().product::<usize>() {
                Dtype::U8
            } else {
                Dtype::F32
            };
            Ok((n.clone(), TensorView::new(dtype, shape.clone(), data)?))
        })
        .collect::<Result<Vec<_>, safetensors::SafeTensorError>>()?;
    std::fs::write(path, safetensors::serialize(views, None)?)?;
    Ok(())
}

/// The inputs as full tensors (every group, with visibility), as the Python side reads them.
fn write_inputs(
    path: &str,
    config: &BfmConfig,
    b: &RandomBatch,
) -> Result<(), Box<dyn std::error::Error>> {
    let n = b.batch;
    let mut t = vec![
        (
            "self_obs".to_string(),
            vec![n, config.self_obs_size()],
            le_bytes(&b.self_obs),
        ),
        (
            "task_input".to_string(),
            vec![n, b.task_input_stride],
            le_bytes(&b.task_inputs),
        ),
    ];
    for (kind, values, vis) in &b.groups {
        let spec = config.token(*kind).expect("group");
        t.push((
            kind.as_str().to_string(),
            vec![n, spec.count, spec.input_size],
            le_bytes(values),
        ));
        if let Some(v) = vis {
            t.push((
                format!("{}_visible", kind.as_str()),
                vec![n, spec.count],
                v.clone(),
            ));
        }
    }
    save(path, &t)
}
