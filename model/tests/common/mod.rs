//! Shared by the model crate's tests: the runtime tests' fixtures and batches
//! (`runtime/tests/common`), plus the converter run on the reference checkpoint.
#![allow(dead_code)]

#[path = "../../../runtime/tests/common/mod.rs"]
mod runtime_common;

use std::path::Path;

pub use runtime_common::*;
use tasktokens_model::convert::{convert_masked_mimic_v1, read_state_dict, Converted};

/// Converts the reference checkpoint in `dir`, naming its task encoder `task`.
pub fn convert_reference(dir: &Path, task: &str) -> Converted {
    let state = read_state_dict(&dir.join("checkpoint.safetensors")).unwrap();
    convert_masked_mimic_v1(&state, reference_config(dir), task).unwrap()
}
