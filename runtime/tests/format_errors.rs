//! Bad files produce errors that name the problem.

mod common;

use std::collections::HashMap;

use safetensors::tensor::{Dtype, TensorView};
use tasktokens_runtime::format::{
    read_safetensors, StandingPose, META_CONFIG, META_FORMAT, META_STANDING_POSE, META_VERSION,
};
use tasktokens_runtime::{BfmFile, Error, TaskEncoderFile};

/// The converted small fixture.
struct Fixture {
    bfm: BfmFile,
    task_encoder: TaskEncoderFile,
}

fn fixture() -> Fixture {
    let (bfm, task_encoder) = common::fixture("t");
    Fixture { bfm, task_encoder }
}

/// Raw tensors of a file: name -> (dtype, shape, bytes).
type Raw = Vec<(String, Dtype, Vec<usize>, Vec<u8>)>;

fn raw_parts(bytes: &[u8]) -> (HashMap<String, String>, Raw) {
    let st = safetensors::SafeTensors::deserialize(bytes).unwrap();
    let (_, meta) = safetensors::SafeTensors::read_metadata(bytes).unwrap();
    let raw = st
        .iter()
        .map(|(n, v)| {
            (
                n.to_string(),
                v.dtype(),
                v.shape().to_vec(),
                v.data().to_vec(),
            )
        })
        .collect();
    let meta = meta.metadata().iter().flatten();
    (meta.map(|(k, v)| (k.clone(), v.clone())).collect(), raw)
}

fn assemble(meta: HashMap<String, String>, raw: &Raw) -> Vec<u8> {
    let views: Vec<(String, TensorView)> = raw
        .iter()
        .map(|(n, d, s, b)| (n.clone(), TensorView::new(*d, s.clone(), b).unwrap()))
        .collect();
    safetensors::serialize(views, Some(meta.into_iter().collect())).unwrap()
}

fn bfm_error(edit: impl FnOnce(&mut HashMap<String, String>, &mut Raw)) -> String {
    let (mut meta, mut raw) = raw_parts(&fixture().bfm.to_bytes().unwrap());
    edit(&mut meta, &mut raw);
    BfmFile::from_bytes(&assemble(meta, &raw))
        .unwrap_err()
        .to_string()
}

fn assert_mentions(msg: &str, parts: &[&str]) {
    for p in parts {
        assert!(msg.contains(p), "error {msg:?} does not mention {p:?}");
    }
}

#[test]
fn unknown_format_version_is_refused() {
    let m = bfm_error(|meta, _| {
        meta.insert(META_VERSION.into(), "7".into());
    });
    assert_mentions(&m, &["version", "\"7\""]);
}

#[test]
fn missing_metadata_is_refused() {
    let m = bfm_error(|meta, _| meta.clear());
    assert_mentions(&m, &[META_FORMAT, "converted"]);
    let m = bfm_error(|meta, _| {
        meta.remove(META_CONFIG);
    });
    assert_mentions(&m, &[META_CONFIG]);
}

#[test]
fn a_task_encoder_is_not_a_bfm() {
    let enc = fixture().task_encoder.to_bytes().unwrap();
    let m = BfmFile::from_bytes(&enc).unwrap_err().to_string();
    assert_mentions(&m, &["task_encoder", "expected `bfm`"]);
}

#[test]
fn unknown_configuration_fields_are_refused() {
    let m = bfm_error(|meta, _| {
        let mut v: serde_json::Value = serde_json::from_str(&meta[META_CONFIG]).unwrap();
        v["transformer"]["head"] = 4.into();
        meta.insert(META_CONFIG.into(), v.to_string());
    });
    assert_mentions(&m, &["unknown field", "head"]);
}

#[test]
fn inconsistent_configuration_is_refused() {
    let m = bfm_error(|meta, _| {
        let mut v: serde_json::Value = serde_json::from_str(&meta[META_CONFIG]).unwrap();
        v["transformer"]["heads"] = 3.into();
        meta.insert(META_CONFIG.into(), v.to_string());
    });
    assert_mentions(&m, &["d_model 32", "heads 3"]);
}

#[test]
fn wrong_shape_names_tensor_expected_and_found() {
    let m = bfm_error(|_, raw| {
        let t = raw
            .iter_mut()
            .find(|t| t.0 == "trunk.layers.1.ff.0.weight")
            .unwrap();
        t.2 = vec![t.2[1], t.2[0]];
    });
    assert_mentions(
        &m,
        &[
            "trunk.layers.1.ff.0.weight",
            "expected shape [48, 32]",
            "found [32, 48]",
        ],
    );
}

#[test]
fn missing_and_extra_tensors_are_named() {
    let m = bfm_error(|_, raw| raw.retain(|t| t.0 != "prior.mlp.2.bias"));
    assert_mentions(&m, &["prior.mlp.2.bias", "missing"]);
    let m =
        bfm_error(|_, raw| raw.push(("prior.mlp.3.bias".into(), Dtype::F32, vec![1], vec![0; 4])));
    assert_mentions(&m, &["prior.mlp.3.bias", "not part of this configuration"]);
}

#[test]
fn wrong_dtype_is_named() {
    let m = bfm_error(|_, raw| {
        let t = raw
            .iter_mut()
            .find(|t| t.0 == "decoder.mlp.0.bias")
            .unwrap();
        t.1 = Dtype::I32;
    });
    assert_mentions(&m, &["decoder.mlp.0.bias", "I32"]);
}

#[test]
fn non_finite_weights_are_refused() {
    for bad in [f32::NAN, f32::INFINITY] {
        let m = bfm_error(|_, raw| {
            let t = raw
                .iter_mut()
                .find(|t| t.0 == "tokens.history.mlp.0.weight")
                .unwrap();
            t.3[8..12].copy_from_slice(&bad.to_le_bytes());
        });
        assert_mentions(
            &m,
            &["tokens.history.mlp.0.weight", "non-finite", "flat index 2"],
        );
    }
}

#[test]
fn truncated_files_are_refused() {
    let bytes = fixture().bfm.to_bytes().unwrap();
    for cut in [0, 7, 100, bytes.len() / 2, bytes.len() - 1] {
        let err = BfmFile::from_bytes(&bytes[..cut]).unwrap_err();
        assert!(matches!(err, Error::Safetensors(_)), "cut at {cut}: {err}");
        assert!(err.to_string().contains("not a valid safetensors file"));
    }
}

#[test]
fn missing_file_names_the_path() {
    let m = BfmFile::load("/nonexistent/bfm.safetensors")
        .unwrap_err()
        .to_string();
    assert_mentions(&m, &["/nonexistent/bfm.safetensors"]);
}

#[test]
fn task_encoder_for_another_bfm_is_refused() {
    let conv = fixture();
    let mut enc = conv.task_encoder;
    enc.config.bfm_hash = "0123456789abcdef".repeat(4);
    let m = enc.check_compatible(&conv.bfm).unwrap_err().to_string();
    assert_mentions(&m, &["task encoder `t`", "trained for BFM 0123456789ab"]);
}

#[test]
fn task_encoder_with_wrong_width_is_refused() {
    let conv = fixture();
    let enc = conv.task_encoder;
    let (meta, mut raw) = raw_parts(&enc.to_bytes().unwrap());
    raw.retain(|t| !t.0.starts_with("mlp.1"));
    let m = TaskEncoderFile::from_bytes(&assemble(meta, &raw))
        .unwrap_err()
        .to_string();
    assert_mentions(&m, &["mlp.1.weight", "missing"]);
    let _ = read_safetensors(&enc.to_bytes().unwrap()).unwrap();
}

/// The BFM fixture with its configuration JSON edited by `edit`: the error of loading it.
fn bfm_config_error(edit: impl FnOnce(&mut serde_json::Value)) -> String {
    bfm_error(|meta, _| {
        let mut c: serde_json::Value = serde_json::from_str(&meta[META_CONFIG]).unwrap();
        edit(&mut c);
        meta.insert(META_CONFIG.into(), c.to_string());
    })
}

/// The token group of `kind` in a configuration JSON.
fn group<'a>(c: &'a mut serde_json::Value, kind: &str) -> &'a mut serde_json::Value {
    c["tokens"]
        .as_array_mut()
        .unwrap()
        .iter_mut()
        .find(|t| t["kind"] == kind)
        .unwrap_or_else(|| panic!("the fixture has a `{kind}` group"))
}

/// Sizes that no tensor shape checks (the ones a hostile file used to turn into an abort at the
/// first allocation, or a loader that never returns) are refused at load, naming the field.
#[test]
fn hostile_sizes_are_refused_at_load_naming_the_field() {
    // history: 8e9 frames at a stride that still gives the 15 tokens.
    let m = bfm_config_error(|c| {
        c["history_frames"] = 8_000_000_000u64.into();
        c["history_stride"] = 533_333_333u64.into();
    });
    assert_mentions(&m, &["history_frames", "8000000000", "limit"]);
    let m = bfm_config_error(|c| group(c, "text")["count"] = 1_000_000_000u64.into());
    assert_mentions(&m, &["token `text`", "count", "limit"]);
    let m = bfm_config_error(|c| group(c, "terrain")["count"] = 1_000_000u64.into());
    assert_mentions(&m, &["token `terrain`", "count"]);
    let m = bfm_config_error(|c| group(c, "object")["count"] = (1u64 << 62).into());
    assert_mentions(&m, &["token `object`", "count"]);
    for layers in [1_000_000_000_000_000_000u64, 250_000_000_000] {
        let m = bfm_config_error(|c| c["transformer"]["layers"] = layers.into());
        assert_mentions(&m, &["transformer.layers", &layers.to_string()]);
    }
    let m = bfm_config_error(|c| c["transformer"]["d_model"] = (1u64 << 62).into());
    assert_mentions(&m, &["transformer.d_model"]);
    let m = bfm_config_error(|c| c["decoder_widths"] = serde_json::json!([256, 1u64 << 40]));
    assert_mentions(&m, &["decoder", "width 1"]);
    let m = bfm_config_error(|c| c["action_size"] = 100_000u64.into());
    assert_mentions(&m, &["action_size"]);
}

#[test]
fn out_of_range_fields_are_refused_at_load() {
    let m = bfm_config_error(|c| c["action_log_sigma"] = 88.8.into());
    assert_mentions(&m, &["action_log_sigma", "88.8"]);
    for dt in [0.0, -0.1, 5.0] {
        let m = bfm_config_error(|c| c["control_dt"] = dt.into());
        assert_mentions(&m, &["control_dt"]);
    }
    let m = bfm_config_error(|c| c["obs_clamp"] = (-1.0).into());
    assert_mentions(&m, &["obs_clamp"]);
    for h in [0.0, -1.0, 1e9] {
        let m = bfm_config_error(|c| c["prompt_horizon"] = h.into());
        assert_mentions(&m, &["prompt_horizon"]);
    }
}

/// `prompt_horizon` is written only when it differs from the default, so a file made before the
/// field existed serialises, and hashes, as it did.
#[test]
fn the_default_prompt_horizon_leaves_the_file_as_it_was() {
    let bfm = fixture().bfm;
    let json = serde_json::to_string(&bfm.config).unwrap();
    assert!(!json.contains("prompt_horizon"), "{json}");
    let mut c = bfm.config.clone();
    c.prompt_horizon = 4.0;
    let json = serde_json::to_string(&c).unwrap();
    assert!(json.contains("\"prompt_horizon\":4.0"), "{json}");
    let back: tasktokens_runtime::config::BfmConfig = serde_json::from_str(&json).unwrap();
    assert_eq!(back.prompt_horizon, 4.0);
}

/// The task encoder fixture with its configuration JSON edited: the error of loading it.
fn encoder_config_error(edit: impl FnOnce(&mut serde_json::Value)) -> String {
    let enc = fixture().task_encoder;
    let (mut meta, raw) = raw_parts(&enc.to_bytes().unwrap());
    let mut c: serde_json::Value = serde_json::from_str(&meta[META_CONFIG]).unwrap();
    edit(&mut c);
    meta.insert(META_CONFIG.into(), c.to_string());
    TaskEncoderFile::from_bytes(&assemble(meta, &raw))
        .unwrap_err()
        .to_string()
}

#[test]
fn task_encoder_fields_are_validated_at_load() {
    let m = encoder_config_error(|c| c["obs_clamp"] = (-2.0).into());
    assert_mentions(&m, &["obs_clamp", "-2"]);
    // Multi-byte UTF-8 where a hex digest belongs: an error, not a panic while slicing it.
    let m = encoder_config_error(|c| c["bfm_hash"] = "é".repeat(40).into());
    assert_mentions(&m, &["bfm_hash", "64 lowercase hex"]);
    let m = encoder_config_error(|c| c["bfm_hash"] = "ABC".into());
    assert_mentions(&m, &["bfm_hash"]);
    let m = encoder_config_error(|c| c["input_size"] = (1u64 << 40).into());
    assert_mentions(&m, &["task encoder: input size", "limit"]);
}

/// A group's token count multiplies the memory of every character slot without adding a tensor
/// to the file; the configuration's per-character values are bounded at load.
#[test]
fn per_character_memory_is_bounded_at_load() {
    use tasktokens_runtime::config::{limits, BfmConfig, TokenKind};
    let v1 = BfmConfig::masked_mimic_v1();
    v1.validate().unwrap();
    let per_character = v1.values_per_character();
    assert!(
        per_character > 50_000 && per_character < limits::VALUES_PER_CHARACTER / 10,
        "{per_character}"
    );
    // 256 object tokens through a 65536-wide hidden layer: about 0.3 M weights for the object
    // encoder's first layer, but 50 M values for each character.
    let mut hostile = v1.clone();
    let object = hostile
        .tokens
        .iter_mut()
        .find(|t| t.kind == TokenKind::Object)
        .unwrap();
    object.count = 256;
    object.widths = vec![65_536, 512];
    let e = hostile.validate().unwrap_err().to_string();
    assert!(e.contains("per character") && e.contains("limit"), "{e}");
}

/// A standing pose for the fixture: every angle 0.1 rad, the pelvis at 0.9 m.
fn standing_pose(bfm: &BfmFile) -> StandingPose {
    StandingPose {
        pelvis_height: 0.9,
        joint_angles: vec![0.1; bfm.config.action_size],
    }
}

#[test]
fn a_standing_pose_survives_a_round_trip_and_keeps_the_hash() {
    let Fixture {
        mut bfm,
        task_encoder,
    } = fixture();
    assert_eq!(bfm.standing_pose(), None);
    let hash = bfm.content_hash().to_string();
    let pose = standing_pose(&bfm);
    bfm.set_standing_pose(Some(pose.clone())).unwrap();
    let back = BfmFile::from_bytes(&bfm.to_bytes().unwrap()).unwrap();
    assert_eq!(back.standing_pose(), Some(&pose));
    assert_eq!(back.content_hash(), hash);
    assert!(!back.extra_metadata.contains_key(META_STANDING_POSE));
    task_encoder.check_compatible(&back).unwrap();
    // Removing it removes the key.
    let mut none = back.clone();
    none.set_standing_pose(None).unwrap();
    let (meta, _) = raw_parts(&none.to_bytes().unwrap());
    assert!(!meta.contains_key(META_STANDING_POSE));
}

#[test]
fn a_malformed_standing_pose_is_refused_naming_the_problem() {
    let bfm = fixture().bfm;
    let n = bfm.config.action_size;
    let with = |json: String| {
        bfm_error(|meta, _| {
            meta.insert(META_STANDING_POSE.into(), json);
        })
    };
    let m = with(format!(
        r#"{{"pelvis_height":0.9,"joint_angles":{:?}}}"#,
        vec![0.0f32; n - 1]
    ));
    assert_mentions(
        &m,
        &[
            META_STANDING_POSE,
            &format!("{} values", n - 1),
            &format!("{n} actions"),
        ],
    );
    let mut angles = vec![0.0f32; n];
    angles[2] = 40.0;
    let m = with(format!(
        r#"{{"pelvis_height":0.9,"joint_angles":{angles:?}}}"#
    ));
    assert_mentions(&m, &["joint_angles[2]", "40"]);
    let m = with(format!(
        r#"{{"pelvis_height":-1,"joint_angles":{:?}}}"#,
        vec![0.0f32; n]
    ));
    assert_mentions(&m, &["pelvis_height", "-1"]);
    let m = with(r#"{"pelvis_height":0.9}"#.into());
    assert_mentions(&m, &[META_STANDING_POSE, "joint_angles"]);
    let m = with("[1, 2".into());
    assert_mentions(&m, &[META_STANDING_POSE, "not a standing pose"]);
    // Setting a bad one in memory is refused too.
    let mut bfm = bfm;
    let mut pose = standing_pose(&bfm);
    pose.joint_angles[0] = f32::NAN;
    let e = bfm.set_standing_pose(Some(pose)).unwrap_err().to_string();
    assert_mentions(&e, &["joint_angles[0]", "NaN"]);
    assert_eq!(bfm.standing_pose(), None);
}
