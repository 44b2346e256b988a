//! Golden tests: the PyTorch reference (`tools/reference/bfm_reference.py`) wrote a small
//! MaskedMimic-v1-named checkpoint and inputs/outputs; the converter and the candle model must
//! reproduce them.

mod common;

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use common::batch::{self, golden_batch, golden_case_mu};
use common::{convert_reference, fixture_dir};
use tasktokens_model::convert::{
    convert_checkpoint, convert_masked_mimic_v1, read_state_dict, Converted, Hints,
    ProtoMotionsConfig,
};
use tasktokens_model::{Bfm, BfmInputs, TaskEncoder};
use tasktokens_runtime::config::{BfmConfig, TokenKind};
use tasktokens_runtime::engine::{Engine, Workspace};
use tasktokens_runtime::format::read_safetensors;
use tasktokens_runtime::{BfmFile, TaskEncoderFile};

const TOLERANCE: f32 = 1e-5;

fn convert_fixture(dir: &Path) -> Converted {
    convert_reference(dir, "test_task")
}

/// The narrow SMPL reference: v1's token counts and input sizes, a two-head network.
fn narrow_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/bfm_narrow")
}

/// The hints `tasktokens convert` finds beside a reference checkpoint: its `config.yaml`.
fn hints_beside(dir: &Path) -> Hints {
    let yaml = ProtoMotionsConfig::find_beside(&dir.join("checkpoint.safetensors"))
        .expect("the reference writes config.yaml beside the checkpoint");
    Hints {
        heads: None,
        protomotions: Some(ProtoMotionsConfig::read(&yaml).unwrap()),
    }
}

/// Converts the reference checkpoint in `dir` as `tasktokens convert` does without `--config`:
/// sizes from the shapes, heads from `config.yaml`.
fn convert_inferred(dir: &Path) -> Converted {
    let state = read_state_dict(&dir.join("checkpoint.safetensors")).unwrap();
    convert_checkpoint(&state, None, &hints_beside(dir), "test_task").unwrap()
}

/// The reference checkpoint in `dir` with every tensor name passed through `rename`.
fn renamed_state(
    dir: &Path,
    rename: impl Fn(&str) -> String,
) -> tasktokens_runtime::format::Weights {
    let state = read_state_dict(&dir.join("checkpoint.safetensors")).unwrap();
    let mut out = tasktokens_runtime::format::Weights::new();
    for (name, w) in state.iter() {
        out.insert(rename(name), w.clone());
    }
    out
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

/// Checks the converted reference checkpoint of `dir`: action means, latents and
/// log-probabilities of all four cases (the masked ones with visibility varied per token) on the
/// candle model, and action means on the runtime's engine.
fn assert_matches_reference(dir: &Path, conv: &Converted) {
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
    let engine = Engine::new(&conv.bfm, &[enc_file]).unwrap();
    let mut workspace = Workspace::new(&engine, 8);
    for case in ["full_task", "masked_task", "full_notask", "masked_notask"] {
        let ours = golden_batch(dir, &conv.bfm.config, case).run(&engine, &mut workspace);
        let d = batch::max_abs_diff(&ours, &golden_case_mu(dir, case).0);
        eprintln!("{case}: engine vs PyTorch {d:e}");
        assert!(d <= TOLERANCE, "{case}: the engine differs by {d}");
    }
}

#[test]
fn converted_model_matches_pytorch_reference_in_every_case() {
    let dir = fixture_dir();
    assert_matches_reference(&dir, &convert_fixture(&dir));
}

#[test]
fn a_narrow_smpl_checkpoint_converts_from_its_shapes_and_config_yaml() {
    let dir = narrow_dir();
    let conv = convert_inferred(&dir);
    assert_eq!(conv.bfm.config, common::reference_config(&dir));
    assert_eq!(conv.bfm.config.transformer.heads, 2);
    assert_matches_reference(&dir, &conv);
    // Without config.yaml, `--heads` gives what the shapes cannot.
    let state = read_state_dict(&dir.join("checkpoint.safetensors")).unwrap();
    let hints = Hints {
        heads: Some(2),
        protomotions: None,
    };
    let by_flag = convert_checkpoint(&state, None, &hints, "test_task").unwrap();
    assert_eq!(by_flag.bfm.content_hash(), conv.bfm.content_hash());
}

#[test]
fn the_pre_v1_object_name_is_refused_with_the_real_one_named() {
    let dir = narrow_dir();
    let old = |n: &str| n.replace("object_bounding_box_obs", "object_bounding_box");
    let state = renamed_state(&dir, old);
    let e = convert_checkpoint(&state, None, &hints_beside(&dir), "t")
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("extra_input_models.object_bounding_box`")
            && e.contains("did you mean `object_bounding_box_obs`"),
        "{e}"
    );
    // With the configuration given, the missing tensor is named with the closest names the
    // file has.
    let e = convert_masked_mimic_v1(&state, common::reference_config(&dir), "t")
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("object_bounding_box_obs.running_obs_norm.mean")
            && e.contains("closest names in the checkpoint")
            && e.contains("object_bounding_box.running_obs_norm.mean"),
        "{e}"
    );
}

#[test]
fn a_head_count_that_contradicts_config_yaml_is_refused() {
    let dir = narrow_dir();
    let state = read_state_dict(&dir.join("checkpoint.safetensors")).unwrap();
    let mut hints = hints_beside(&dir);
    hints.heads = Some(4);
    let e = convert_checkpoint(&state, None, &hints, "t")
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("4 contradicts") && e.contains("num_heads: 2"),
        "{e}"
    );
    // A full configuration with 4 heads is refused too when config.yaml says 2.
    let mut config = common::reference_config(&dir);
    config.transformer.heads = 4;
    let e = convert_checkpoint(&state, Some(config), &hints_beside(&dir), "t")
        .unwrap_err()
        .to_string();
    assert!(e.contains("4 heads") && e.contains("says 2"), "{e}");
    // With neither config.yaml nor --heads, the error names both ways to give it.
    let e = convert_checkpoint(&state, None, &Hints::default(), "t")
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("--heads N") && e.contains("--protomotions-config"),
        "{e}"
    );
}

#[test]
fn a_config_yaml_of_another_run_is_refused() {
    let dir = narrow_dir();
    let state = read_state_dict(&dir.join("checkpoint.safetensors")).unwrap();
    let yaml = std::fs::read_to_string(dir.join("config.yaml"))
        .unwrap()
        .replace("ff_size: 48", "ff_size: 1024");
    let hints = Hints {
        heads: None,
        protomotions: Some(ProtoMotionsConfig::parse(&yaml, "other/config.yaml").unwrap()),
    };
    let e = convert_checkpoint(&state, None, &hints, "t")
        .unwrap_err()
        .to_string();
    assert!(e.contains("ff_size: 1024") && e.contains("give 48"), "{e}");
}

#[test]
fn a_skeleton_other_than_smpl_asks_for_the_configuration() {
    let dir = fixture_dir();
    let state = read_state_dict(&dir.join("checkpoint.safetensors")).unwrap();
    let e = convert_checkpoint(&state, None, &hints_beside(&dir), "t")
        .unwrap_err()
        .to_string();
    assert!(e.contains("73 values") && e.contains("--config"), "{e}");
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
    // One command, no configuration: the sizes from the shapes, the heads from config.yaml.
    let conv = convert_inferred(&dir);
    assert_eq!(conv.bfm.config, BfmConfig::masked_mimic_v1());
    assert_matches_reference(&dir, &conv);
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
