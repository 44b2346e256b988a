//! Shared by the integration tests: the golden fixture written by
//! `tools/reference/bfm_reference.py` (`runtime/tests/fixtures/bfm_small`), its checkpoint
//! converted to the runtime's files (`converted/`, kept equal to the converter's output by
//! `model/tests/golden.rs`), and batches of engine inputs.
//!
//! The runtime's tests read only the runtime's own formats, so they build without candle; the
//! model crate's tests include this module too (by path) and add the converter and the candle
//! model.
#![allow(dead_code)]

pub mod batch;

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use safetensors::tensor::Dtype;
use tasktokens_runtime::config::BfmConfig;
use tasktokens_runtime::{BfmFile, TaskEncoderFile};

/// The committed small fixture (`runtime/tests/fixtures/bfm_small`; this module is shared with
/// the model crate's tests, whose crate sits beside the runtime's).
pub fn fixture_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../runtime/tests/fixtures/bfm_small")
}

/// The configuration stored next to a reference checkpoint in `dir`.
pub fn reference_config(dir: &Path) -> BfmConfig {
    serde_json::from_str(&std::fs::read_to_string(dir.join("config.json")).unwrap()).unwrap()
}

/// Where the runtime files converted from the checkpoint in `dir` are kept.
pub fn converted_dir(dir: &Path) -> PathBuf {
    dir.join("converted")
}

/// The small fixture's BFM and task encoder in the runtime's format, the encoder named `task`.
pub fn fixture(task: &str) -> (BfmFile, TaskEncoderFile) {
    let dir = converted_dir(&fixture_dir());
    let bfm = BfmFile::load(dir.join("bfm.safetensors")).unwrap();
    let mut enc = TaskEncoderFile::load(dir.join("task_encoder.safetensors")).unwrap();
    enc.config.task = task.into();
    (bfm, enc)
}

/// The tensors of a reference's `cases.safetensors` as f32 values with their shapes (the file
/// holds f32 inputs and outputs and u8 visibility masks).
pub fn cases(dir: &Path) -> HashMap<String, (Vec<usize>, Vec<f32>)> {
    let bytes = std::fs::read(dir.join("cases.safetensors")).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    st.iter()
        .map(|(name, view)| {
            let values = match view.dtype() {
                Dtype::F32 => view
                    .data()
                    .chunks_exact(4)
                    .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
                    .collect(),
                Dtype::U8 => view.data().iter().map(|&b| b as f32).collect(),
                other => panic!("{name}: unexpected dtype {other:?} in cases.safetensors"),
            };
            (name.to_string(), (view.shape().to_vec(), values))
        })
        .collect()
}
