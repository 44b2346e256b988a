//! Shared by the integration tests: the golden fixture written by
//! `tools/reference/bfm_reference.py`, converted the way a user converts a v1 checkpoint.
#![allow(dead_code)]

use std::path::{Path, PathBuf};

use tasktokens_model::convert::{convert_masked_mimic_v1, read_state_dict, Converted};
use tasktokens_runtime::config::BfmConfig;

/// The committed small fixture (`runtime/tests/fixtures/bfm_small`; this module is shared with
/// the model crate's tests, whose crate sits beside the runtime's).
pub fn fixture_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../runtime/tests/fixtures/bfm_small")
}

/// The configuration stored next to a reference checkpoint in `dir`.
pub fn reference_config(dir: &Path) -> BfmConfig {
    serde_json::from_str(&std::fs::read_to_string(dir.join("config.json")).unwrap()).unwrap()
}

/// Converts the reference checkpoint in `dir`, naming its task encoder `task`.
pub fn convert_reference(dir: &Path, task: &str) -> Converted {
    let state = read_state_dict(&dir.join("checkpoint.safetensors")).unwrap();
    convert_masked_mimic_v1(&state, reference_config(dir), task).unwrap()
}
