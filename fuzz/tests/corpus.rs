//! The fuzz targets' bodies over their seeds and saved reproducers (`fuzz/regressions/<target>/`,
//! where each finding goes once fixed), and the hostile-file classes found before the fuzzers
//! existed, rebuilt from the micro models, each getting a clear status through the C ABI.

use std::path::Path;
use std::ptr;

use tasktokens::*;
use tasktokens_fuzz::{character_state, last_error, micro_bfm, micro_encoder, seeds};
use tasktokens_runtime::format::META_CONFIG;

fn target(name: &str) -> fn(&[u8]) {
    match name {
        "bfm_file" => tasktokens_fuzz::bfm_file,
        "task_encoder_file" => tasktokens_fuzz::task_encoder_file,
        "character_state" => character_state,
        other => panic!("no fuzz target {other}"),
    }
}

#[test]
fn every_seed_and_saved_reproducer_passes_its_target() {
    let seeds = seeds();
    assert_eq!(seeds.len(), 8);
    for (t, name, bytes) in &seeds {
        println!("seed {t}/{name}");
        target(t)(bytes);
    }
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("regressions");
    let mut replayed = 0;
    for t in ["bfm_file", "task_encoder_file", "character_state"] {
        let Ok(entries) = std::fs::read_dir(dir.join(t)) else {
            continue; // no reproducers for this target yet
        };
        for entry in entries {
            let path = entry.unwrap().path();
            println!("reproducer {}", path.display());
            target(t)(&std::fs::read(&path).unwrap());
            replayed += 1;
        }
    }
    println!("{replayed} reproducers replayed");
}

/// The bundled BFM (`models/bfm.safetensors`, 3.4 MB: too large to be a useful fuzzing seed)
/// through the BFM target's checks (a session, steps, a save and a restore), and each bundled
/// encoder loads for it.
#[test]
fn the_bundled_models_pass_the_targets_checks() {
    let models = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models");
    let bfm_bytes = std::fs::read(models.join("bfm.safetensors")).unwrap();
    tasktokens_fuzz::bfm_file(&bfm_bytes);
    let (st, bfm) = load_bfm(&bfm_bytes);
    assert_eq!(st, TT_OK, "{}", last_error());
    for task in ["direction", "steering", "reach", "strike", "long_jump"] {
        let bytes = std::fs::read(models.join(format!("{task}.safetensors"))).unwrap();
        let mut enc = ptr::null();
        // SAFETY: live BFM; `bytes` holds its length; `enc` writable.
        let st = unsafe { tt_task_encoder_load_memory(bfm, bytes.as_ptr(), bytes.len(), &mut enc) };
        assert_eq!(st, TT_OK, "{task}: {}", last_error());
        // SAFETY: from `tt_task_encoder_load_memory`.
        unsafe { tt_task_encoder_free(enc) }
    }
    // SAFETY: from `tt_bfm_load_memory`.
    unsafe { tt_bfm_free(bfm) }
}

/// Safetensors bytes with the configuration JSON in their metadata edited.
fn edit_config(bytes: &[u8], edit: impl FnOnce(&mut serde_json::Value)) -> Vec<u8> {
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let mut header: serde_json::Value = serde_json::from_slice(&bytes[8..8 + n]).unwrap();
    let meta = header["__metadata__"].as_object_mut().unwrap();
    let mut config: serde_json::Value =
        serde_json::from_str(meta[META_CONFIG].as_str().unwrap()).unwrap();
    edit(&mut config);
    meta.insert(META_CONFIG.into(), config.to_string().into());
    let mut h = serde_json::to_vec(&header).unwrap();
    while !h.len().is_multiple_of(8) {
        h.push(b' ');
    }
    let mut out = (h.len() as u64).to_le_bytes().to_vec();
    out.extend_from_slice(&h);
    out.extend_from_slice(&bytes[8 + n..]);
    out
}

fn load_bfm(bytes: &[u8]) -> (tt_status, *const tt_bfm) {
    let mut bfm = ptr::null();
    // SAFETY: `bytes` holds its length; `bfm` writable.
    let st = unsafe { tt_bfm_load_memory(bytes.as_ptr(), bytes.len(), &mut bfm) };
    (st, bfm)
}

/// Each class of hostile BFM file found by hand and by the earlier mutation fuzzer: sizes that
/// aborted the host (terabyte allocations), sizes that hung the loader or the first step, and
/// fields that led to panics or infinite samples. Each is refused at load with
/// `TT_ERROR_INVALID_FILE` and a message naming the field, and leaves no BFM behind.
#[test]
fn hostile_bfm_files_are_refused_at_load_naming_the_field() {
    let good = micro_bfm().to_bytes().unwrap();
    assert_eq!(load_bfm(&good).0, TT_OK, "{}", last_error());
    type Edit = fn(&mut serde_json::Value);
    let cases: [(&str, Edit, &str); 9] = [
        (
            "history of 8e9 frames",
            |c| c["history_frames"] = 8_000_000_000u64.into(),
            "history_frames",
        ),
        (
            "1e18 layers",
            |c| c["transformer"]["layers"] = 1_000_000_000_000_000_000u64.into(),
            "layers",
        ),
        (
            "2.5e11 layers",
            |c| c["transformer"]["layers"] = 250_000_000_000u64.into(),
            "layers",
        ),
        (
            "1e9 text tokens",
            |c| set_count(c, "text", 1_000_000_000),
            "count",
        ),
        (
            "1e6 terrain tokens",
            |c| set_count(c, "terrain", 1_000_000),
            "count",
        ),
        (
            "2^62 object tokens",
            |c| set_count(c, "object", 1 << 62),
            "count",
        ),
        (
            "sigma of e^88.8",
            |c| c["action_log_sigma"] = 88.8.into(),
            "action_log_sigma",
        ),
        (
            "control_dt 0",
            |c| c["control_dt"] = 0.0.into(),
            "control_dt",
        ),
        (
            "a negative clamp",
            |c| c["obs_clamp"] = (-1.0).into(),
            "obs_clamp",
        ),
    ];
    for (what, edit, field) in cases {
        let bytes = edit_config(&good, edit);
        let (st, bfm) = load_bfm(&bytes);
        assert_eq!(st, TT_ERROR_INVALID_FILE, "{what}: {}", last_error());
        assert!(bfm.is_null(), "{what}");
        let m = last_error();
        assert!(m.contains(field), "{what}: {m}");
    }
}

fn set_count(c: &mut serde_json::Value, kind: &str, count: u64) {
    let t = c["tokens"]
        .as_array_mut()
        .unwrap()
        .iter_mut()
        .find(|t| t["kind"] == kind)
        .unwrap();
    t["count"] = count.into();
}

/// Hostile task-encoder files: a negative clamp (every step panicked), a multi-byte `bfm_hash`
/// (the loader panicked slicing it for its message) and a 2^40-value input.
#[test]
fn hostile_encoder_files_are_refused_at_load_naming_the_field() {
    let bfm_file = micro_bfm();
    let (st, bfm) = load_bfm(&bfm_file.to_bytes().unwrap());
    assert_eq!(st, TT_OK);
    let good = micro_encoder(&bfm_file).to_bytes().unwrap();
    type Edit = fn(&mut serde_json::Value);
    let cases: [(&str, Edit, &str); 3] = [
        (
            "a negative clamp",
            |c| c["obs_clamp"] = (-2.0).into(),
            "obs_clamp",
        ),
        (
            "a multi-byte hash",
            |c| c["bfm_hash"] = "é".repeat(40).into(),
            "bfm_hash",
        ),
        (
            "a 2^40-value input",
            |c| c["input_size"] = (1u64 << 40).into(),
            "input size",
        ),
    ];
    for (what, edit, field) in cases {
        let bytes = edit_config(&good, edit);
        let mut enc = ptr::null();
        // SAFETY: live BFM; `bytes` holds its length; `enc` writable.
        let st = unsafe { tt_task_encoder_load_memory(bfm, bytes.as_ptr(), bytes.len(), &mut enc) };
        assert_eq!(st, TT_ERROR_INVALID_FILE, "{what}: {}", last_error());
        assert!(enc.is_null());
        assert!(last_error().contains(field), "{what}: {}", last_error());
    }
    // SAFETY: from `tt_bfm_load_memory`.
    unsafe { tt_bfm_free(bfm) }
}
