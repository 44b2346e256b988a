//! The runtime's lean engine against the candle model: on the golden fixture's converted files
//! and on a random MaskedMimic-v1-sized model with two task encoders.

mod common;

use candle_core::{Device, Tensor};
use common::batch::{golden_batch, max_abs_diff, random_batch, Batch};
use common::{fixture, fixture_dir};
use tasktokens_model::{Bfm, BfmInputs, TaskEncoder};
use tasktokens_runtime::config::{BfmConfig, TokenKind};
use tasktokens_runtime::engine::random::{random_bfm, random_task_encoder};
use tasktokens_runtime::engine::{Engine, Workspace};
use tasktokens_runtime::TaskEncoderFile;

const TOLERANCE: f32 = 1e-5;

/// The action means of `batch` through the candle model, each row's task token from
/// `encoders[task]`.
fn candle_forward(batch: &Batch, model: &Bfm, encoders: &[TaskEncoder]) -> Vec<f32> {
    let dev = Device::Cpu;
    let c = model.config();
    let b = batch.batch;
    let tensor = |v: Vec<f32>, shape: &[usize]| Tensor::from_vec(v, shape, &dev).unwrap();
    let mut inputs = BfmInputs::new(tensor(batch.self_obs.clone(), &[b, c.self_obs_size()]));
    for (kind, values, visible) in &batch.groups {
        let spec = c.token(*kind).unwrap();
        let v = tensor(values.clone(), &[b, spec.count, spec.input_size]);
        let vis = visible
            .as_ref()
            .map(|m| tensor(m.iter().map(|&x| x as f32).collect(), &[b, spec.count]));
        inputs = inputs.with(*kind, v, vis);
    }
    if batch.tasks.iter().any(Option::is_some) {
        let d = c.transformer.d_model;
        let mut token = vec![0f32; b * d];
        let mut vis = vec![0f32; b];
        for (r, t) in batch.tasks.iter().enumerate() {
            let Some(t) = t else { continue };
            let n = encoders[*t].config().input_size;
            let x = tensor(
                batch.task_inputs[r * batch.stride..r * batch.stride + n].to_vec(),
                &[1, n],
            );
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
        inputs = inputs.with(
            TokenKind::Task,
            tensor(token, &[b, 1, d]),
            Some(tensor(vis, &[b, 1])),
        );
    }
    let mu = model.forward(&inputs).unwrap().mu;
    mu.flatten_all().unwrap().to_vec1().unwrap()
}

#[test]
fn golden_cases_agree_with_candle() {
    let dir = fixture_dir();
    let (bfm, enc_file) = fixture("test_task");
    let engine = Engine::new(&bfm, &[&enc_file]).unwrap();
    let model = Bfm::new(&bfm, &Device::Cpu, false).unwrap();
    let enc = TaskEncoder::new(&enc_file, &Device::Cpu, false).unwrap();
    let mut workspace = Workspace::new(&engine, 8);
    for case in ["full_task", "masked_task", "full_notask", "masked_notask"] {
        let batch = golden_batch(&dir, &bfm.config, case);
        let ours = batch.run(&engine, &mut workspace);
        let theirs = candle_forward(&batch, &model, std::slice::from_ref(&enc));
        let d = max_abs_diff(&ours, &theirs);
        eprintln!("{case}: engine vs candle {d:e}");
        assert!(d <= TOLERANCE, "{case}: differs from candle by {d}");
    }
}

#[test]
fn random_v1_model_matches_candle() {
    let bfm = random_bfm(BfmConfig::masked_mimic_v1(), 7).unwrap();
    let tasks = [
        random_task_encoder(&bfm, "direction", 9, &[512, 512, 512], 8).unwrap(),
        random_task_encoder(&bfm, "steering", 12, &[512, 512, 512], 9).unwrap(),
    ];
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
    let theirs = candle_forward(&batch, &model, &encs);
    let d = max_abs_diff(&ours, &theirs);
    let scale = theirs.iter().fold(0f32, |m, v| m.max(v.abs()));
    eprintln!("random v1: max abs diff {d:e} (largest |mu| {scale})");
    assert!(d <= TOLERANCE, "differs from candle by {d}");
}
