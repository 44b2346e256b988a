//! Golden tests: the PyTorch reference (`tools/reference/bfm_reference.py`) wrote a small
//! MaskedMimic-v1-named checkpoint and inputs/outputs; the converter and the candle model must
//! reproduce them.

mod common;

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use common::batch::{self, golden_batch, golden_case_mu};
use common::{convert_reference, fixture_dir};
use tasktokens_model::convert::{read_state_dict, Converted};
use tasktokens_model::{Bfm, BfmInputs, TaskEncoder};
use tasktokens_runtime::config::{BfmConfig, TokenKind};
use tasktokens_runtime::engine::{Engine, Workspace};
use tasktokens_runtime::format::read_safetensors;
use tasktokens_runtime::{BfmFile, TaskEncoderFile};

const TOLERANCE: f32 = 1e-5;

fn convert_fixture(dir: &Path) -> Converted {
    convert_reference(dir, "test_task")
}

fn candle_cases(dir: &Path) -> HashMap<String, Tensor> {
    candle_core::safetensors::load(dir.join("cases.safetensors"), &Device::Cpu).unwrap()
}

/// Builds the model inputs of case `c`; `flip` replaces every masked token's contents.
fn inputs_for(
    cases: &HashMap<String, Tensor>,
    c: &str,
    bfm: &BfmFile,
    task: Option<&TaskEncoder>,
    flip: bool,
) -> BfmInputs {
    let get = |f: &str| cases.get(&format!("{c}.{f}")).cloned();
    let mut inputs = BfmInputs::new(get("self_obs").unwrap());
    for (kind, name) in batch::GOLDEN_GROUPS {
        let spec = bfm.config.token(kind).unwrap();
        let mut values = get(name).unwrap();
        if values.rank() == 2 {
            values = values.unsqueeze(1).unwrap();
        }
        let visible = get(&format!("{name}_visible")).map(|v| {
            v.to_dtype(DType::F32)
                .unwrap()
                .reshape((values.dim(0).unwrap(), spec.count))
                .unwrap()
        });
        if flip {
            if let Some(v) = &visible {
                // Masked rows become large noise; visible rows keep their values.
                let noise = values.randn_like(0.0, 100.0).unwrap();
                let keep = v
                    .unsqueeze(2)
                    .unwrap()
                    .broadcast_as(values.shape())
                    .unwrap();
                values = keep.gt(0.5).unwrap().where_cond(&values, &noise).unwrap();
            }
        }
        inputs = inputs.with(kind, values, visible);
    }
    if let (Some(enc), Some(x)) = (task, get("task_input")) {
        inputs = inputs.with(TokenKind::Task, enc.forward(&x).unwrap(), None);
    }
    inputs
}

fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
    (a - b)
        .unwrap()
        .abs()
        .unwrap()
        .flatten_all()
        .unwrap()
        .max(0)
        .unwrap()
        .to_scalar::<f32>()
        .unwrap()
}

/// Converts the reference checkpoint in `dir` and checks action means, latents and
/// log-probabilities of all four cases against the reference outputs.
fn assert_matches_reference(dir: &Path) -> Converted {
    let conv = convert_fixture(dir);
    let enc_file = conv
        .task_encoder
        .as_ref()
        .expect("the checkpoint holds an inversion_obs encoder");
    let model = Bfm::new(&conv.bfm, &Device::Cpu, false).unwrap();
    let enc = TaskEncoder::new(enc_file, &Device::Cpu, false).unwrap();
    let cases = candle_cases(dir);
    for c in ["full_task", "masked_task", "full_notask", "masked_notask"] {
        let task = c.ends_with("_task").then_some(&enc);
        let out = model
            .forward(&inputs_for(&cases, c, &conv.bfm, task, false))
            .unwrap();
        let mu_diff = max_abs_diff(&out.mu, &cases[&format!("{c}.mu")]);
        let z_diff = max_abs_diff(&out.latent, &cases[&format!("{c}.latent")]);
        eprintln!("{c}: max abs diff of action means {mu_diff:e}, of latents {z_diff:e}");
        assert!(
            mu_diff <= TOLERANCE,
            "{c}: action means differ by {mu_diff}"
        );
        assert!(z_diff <= TOLERANCE, "{c}: latents differ by {z_diff}");
        let lp = model
            .log_prob(&cases[&format!("{c}.mu")], &cases[&format!("{c}.action")])
            .unwrap();
        let lp_diff = max_abs_diff(&lp, &cases[&format!("{c}.log_prob")]);
        assert!(
            lp_diff <= 1e-3,
            "{c}: log-probabilities differ by {lp_diff}"
        );
    }
    conv
}

#[test]
fn converted_model_matches_pytorch_reference_in_every_case() {
    assert_matches_reference(&fixture_dir());
}

#[test]
fn task_token_changes_the_output() {
    let dir = fixture_dir();
    let conv = convert_fixture(&dir);
    let model = Bfm::new(&conv.bfm, &Device::Cpu, false).unwrap();
    let enc = TaskEncoder::new(conv.task_encoder.as_ref().unwrap(), &Device::Cpu, false).unwrap();
    let cases = candle_cases(&dir);
    let with = model
        .forward(&inputs_for(
            &cases,
            "full_task",
            &conv.bfm,
            Some(&enc),
            false,
        ))
        .unwrap();
    let without = model
        .forward(&inputs_for(&cases, "full_task", &conv.bfm, None, false))
        .unwrap();
    assert!(max_abs_diff(&with.mu, &without.mu) > 1e-3);
}

#[test]
fn masked_tokens_do_not_change_the_output() {
    let dir = fixture_dir();
    let conv = convert_fixture(&dir);
    let model = Bfm::new(&conv.bfm, &Device::Cpu, false).unwrap();
    let enc = TaskEncoder::new(conv.task_encoder.as_ref().unwrap(), &Device::Cpu, false).unwrap();
    let cases = candle_cases(&dir);
    for c in ["masked_task", "masked_notask"] {
        let task = c.ends_with("_task").then_some(&enc);
        let plain = model
            .forward(&inputs_for(&cases, c, &conv.bfm, task, false))
            .unwrap();
        let flipped_inputs = inputs_for(&cases, c, &conv.bfm, task, true);
        // The flip really changed the inputs...
        let orig = inputs_for(&cases, c, &conv.bfm, task, false);
        let h0 = &orig.groups[&TokenKind::History].values;
        let h1 = &flipped_inputs.groups[&TokenKind::History].values;
        assert!(
            max_abs_diff(h0, h1) > 1.0,
            "{c}: the flip did not change the masked history tokens"
        );
        // ...but not the output, bit for bit.
        let flipped = model.forward(&flipped_inputs).unwrap();
        let a: Vec<f32> = plain.mu.flatten_all().unwrap().to_vec1().unwrap();
        let b: Vec<f32> = flipped.mu.flatten_all().unwrap().to_vec1().unwrap();
        assert_eq!(a, b, "{c}: masked token contents leaked into the action");
    }
}

#[test]
fn pytorch_pickle_and_safetensors_dump_convert_identically() {
    let dir = fixture_dir();
    let from_st = read_state_dict(&dir.join("checkpoint.safetensors")).unwrap();
    let from_pt = read_state_dict(&dir.join("checkpoint.pt")).unwrap();
    assert_eq!(from_st.len(), from_pt.len());
    for (name, w) in from_st.iter() {
        assert_eq!(
            Some(w),
            from_pt.get(name),
            "tensor {name} differs between .pt and .safetensors"
        );
    }
}

#[test]
fn converter_reports_unused_tensors_and_reads_log_sigma() {
    let conv = convert_fixture(&fixture_dir());
    assert!(
        conv.unused
            .iter()
            .any(|n| n.contains("sequence_pos_encoder")),
        "{:?}",
        conv.unused
    );
    assert!(!conv.unused.iter().any(|n| n.contains("inversion_obs")));
    assert!((conv.bfm.config.action_log_sigma - -2.9).abs() < 1e-6);
    let enc = conv.task_encoder.unwrap();
    let expected: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(fixture_dir().join("task_encoder.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(
        enc.config.input_size as u64,
        expected["input_size"].as_u64().unwrap()
    );
    assert_eq!(
        serde_json::to_value(&enc.config.widths).unwrap(),
        expected["widths"]
    );
    assert_eq!(enc.config.bfm_hash, conv.bfm.content_hash());
}

#[test]
fn files_round_trip_through_bytes_and_disk() {
    let conv = convert_fixture(&fixture_dir());
    let bytes = conv.bfm.to_bytes().unwrap();
    let back = BfmFile::from_bytes(&bytes).unwrap();
    assert_eq!(back.config, conv.bfm.config);
    assert_eq!(back.weights, conv.bfm.weights);
    assert_eq!(back.content_hash(), conv.bfm.content_hash());

    let tmp = tempfile::tempdir().unwrap();
    let enc = conv.task_encoder.unwrap();
    enc.save(tmp.path().join("task.safetensors")).unwrap();
    conv.bfm.save(tmp.path().join("bfm.safetensors")).unwrap();
    let enc_back = TaskEncoderFile::load(tmp.path().join("task.safetensors")).unwrap();
    assert_eq!(enc_back.config, enc.config);
    enc_back
        .check_compatible(&BfmFile::load(tmp.path().join("bfm.safetensors")).unwrap())
        .unwrap();
    // Only the two final files exist: no temporary left behind.
    assert_eq!(std::fs::read_dir(tmp.path()).unwrap().count(), 2);
}

/// Opt-in v1-sized check: set `TASKTOKENS_V1_REFERENCE` to a folder written by
/// `python tools/reference/bfm_reference.py --config v1 --out DIR`.
#[test]
fn v1_sized_reference_when_requested() {
    let Ok(dir) = std::env::var("TASKTOKENS_V1_REFERENCE") else {
        eprintln!("skipped: TASKTOKENS_V1_REFERENCE is not set");
        return;
    };
    let dir = PathBuf::from(dir);
    let conv = assert_matches_reference(&dir);
    assert_eq!(conv.bfm.config, BfmConfig::masked_mimic_v1());
    // The lean engine on the same converted files (the small fixture's engine check is
    // `runtime/tests/engine.rs`).
    let enc = conv.task_encoder.as_ref().unwrap();
    let engine = Engine::new(&conv.bfm, &[enc]).unwrap();
    let mut workspace = Workspace::new(&engine, 8);
    for case in ["full_task", "masked_task", "full_notask", "masked_notask"] {
        let ours = golden_batch(&dir, &conv.bfm.config, case).run(&engine, &mut workspace);
        let d = batch::max_abs_diff(&ours, &golden_case_mu(&dir, case).0);
        eprintln!("{case}: engine vs PyTorch {d:e}");
        assert!(d <= TOLERANCE, "{case}: the engine differs by {d}");
    }
}

/// The runtime's tests read the small fixture in the runtime's format
/// (`runtime/tests/fixtures/bfm_small/converted`) so that they build without candle; those files
/// must hold what the converter writes today: the same metadata and the same tensors, bit for
/// bit (the header's key order is not fixed by the safetensors writer, so bytes are not compared).
/// `TT_BLESS_FIXTURES=1` rewrites them.
#[test]
fn the_runtime_fixture_is_the_converted_checkpoint() {
    let conv = convert_fixture(&fixture_dir());
    let dir = common::converted_dir(&fixture_dir());
    let files = [
        ("bfm.safetensors", conv.bfm.to_bytes().unwrap()),
        (
            "task_encoder.safetensors",
            conv.task_encoder.unwrap().to_bytes().unwrap(),
        ),
    ];
    let bless = std::env::var_os("TT_BLESS_FIXTURES").is_some();
    for (name, bytes) in files {
        let path = dir.join(name);
        if bless {
            std::fs::create_dir_all(&dir).unwrap();
            std::fs::write(&path, &bytes).unwrap();
        }
        let committed = std::fs::read(&path).unwrap_or_default();
        let same = read_safetensors(&committed)
            .map(|committed| committed == read_safetensors(&bytes).unwrap())
            .unwrap_or(false);
        assert!(
            same,
            "{} is not what the converter writes now; rerun with TT_BLESS_FIXTURES=1 and commit it",
            path.display()
        );
    }
}
