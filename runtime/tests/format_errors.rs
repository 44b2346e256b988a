//! Bad files produce errors that name the problem.

mod common;

use std::collections::HashMap;

use safetensors::tensor::{Dtype, TensorView};
use tasktokens_runtime::convert::Converted;
use tasktokens_runtime::format::{read_safetensors, META_CONFIG, META_FORMAT, META_VERSION};
use tasktokens_runtime::{BfmFile, Error, TaskEncoderFile};

fn fixture() -> Converted {
    common::convert_reference(&common::fixture_dir(), "t")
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
    (meta.metadata().clone().unwrap(), raw)
}

fn assemble(meta: HashMap<String, String>, raw: &Raw) -> Vec<u8> {
    let views: Vec<(String, TensorView)> = raw
        .iter()
        .map(|(n, d, s, b)| (n.clone(), TensorView::new(*d, s.clone(), b).unwrap()))
        .collect();
    safetensors::serialize(views, Some(meta)).unwrap()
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
    let enc = fixture().task_encoder.unwrap().to_bytes().unwrap();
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
    let mut enc = conv.task_encoder.unwrap();
    enc.config.bfm_hash = "0123456789abcdef".repeat(4);
    let m = enc.check_compatible(&conv.bfm).unwrap_err().to_string();
    assert_mentions(&m, &["task encoder `t`", "trained for BFM 0123456789ab"]);
}

#[test]
fn task_encoder_with_wrong_width_is_refused() {
    let conv = fixture();
    let enc = conv.task_encoder.unwrap();
    let (meta, mut raw) = raw_parts(&enc.to_bytes().unwrap());
    raw.retain(|t| !t.0.starts_with("mlp.1"));
    let m = TaskEncoderFile::from_bytes(&assemble(meta, &raw))
        .unwrap_err()
        .to_string();
    assert_mentions(&m, &["mlp.1.weight", "missing"]);
    let _ = read_safetensors(&enc.to_bytes().unwrap()).unwrap();
}
