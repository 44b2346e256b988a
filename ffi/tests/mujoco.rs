//! `examples/mujoco`: the bundled models driving the humanoid in MuJoCo through the C header,
//! built against MuJoCo's shared library and headers as the PyPI wheel ships them and run under
//! AddressSanitizer + UndefinedBehaviorSanitizer for a few seconds per task.
//!
//! Needs `TT_MUJOCO_DIR`, the folder of the `mujoco` Python package (`.ci/run` installs it in a
//! virtual environment and sets it); without it the test says so and passes.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;

use common::{include_dir, lib_dir, repo_root, run_ok, sanitizer_env, scratch};

fn mujoco_dir() -> Option<PathBuf> {
    let dir = PathBuf::from(std::env::var_os("TT_MUJOCO_DIR")?);
    assert!(
        dir.join("include/mujoco/mujoco.h").exists(),
        "TT_MUJOCO_DIR={} holds no include/mujoco/mujoco.h",
        dir.display()
    );
    Some(dir)
}

fn build(mujoco: &Path) -> PathBuf {
    let so = std::fs::read_dir(mujoco)
        .unwrap()
        .filter_map(|e| e.ok())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .find(|n| n.starts_with("libmujoco.so."))
        .expect("libmujoco.so.* in TT_MUJOCO_DIR");
    let exe = scratch("mujoco").join("humanoid_mujoco");
    let lib = lib_dir();
    let o = Command::new(std::env::var("CC").unwrap_or_else(|_| "cc".into()))
        .args(["-std=c99", "-Wall", "-Wextra", "-Werror", "-g", "-O1"])
        .args([
            "-fsanitize=address,undefined",
            "-fno-omit-frame-pointer",
            "-fno-sanitize-recover=all",
        ])
        .arg("-I")
        .arg(include_dir())
        .arg("-I")
        .arg(mujoco.join("include"))
        .arg(repo_root().join("examples/mujoco/humanoid_mujoco.c"))
        .arg("-o")
        .arg(&exe)
        .arg("-L")
        .arg(&lib)
        .arg("-ltasktokens")
        .arg(format!("-Wl,-rpath,{}", lib.display()))
        .arg("-L")
        .arg(mujoco)
        .arg(format!("-l:{so}"))
        .arg(format!("-Wl,-rpath,{}", mujoco.display()))
        .args(["-lpthread", "-ldl", "-lm"])
        .output()
        .expect("running the C compiler");
    assert!(
        o.status.success(),
        "compiling examples/mujoco failed:\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    exe
}

/// The rows of the program's outcome table: task name, then its numbers.
fn outcome_rows(stdout: &str) -> Vec<(String, Vec<f64>)> {
    stdout
        .lines()
        .skip_while(|l| !l.starts_with("task "))
        .skip(1)
        .take(3)
        .map(|l| {
            let mut parts = l.split_whitespace();
            let name = parts.next().unwrap().to_string();
            let numbers = parts.filter_map(|p| p.parse::<f64>().ok()).collect();
            (name, numbers)
        })
        .collect()
}

#[test]
fn the_bundled_models_drive_the_humanoid_in_mujoco() {
    let Some(mujoco) = mujoco_dir() else {
        eprintln!("skipped: TT_MUJOCO_DIR is not set (the folder of the mujoco Python package)");
        return;
    };
    let exe = build(&mujoco);
    let run = |extra: &[&str]| {
        let mut cmd = Command::new(&exe);
        cmd.current_dir(repo_root())
            .args(["--characters", "2", "--seconds", "3"])
            .args(extra);
        String::from_utf8_lossy(&run_ok(sanitizer_env(&mut cmd)).stdout).into_owned()
    };

    // The PD alone holds the rest pose: no falls, always standing, still.
    let idle = run(&["--idle"]);
    let rows = outcome_rows(&idle);
    assert_eq!(rows.len(), 3, "{idle}");
    for (task, n) in &rows {
        // segments, passed, passed %, falls/min, standing %, pelvis m, speed m/s
        assert_eq!(n[3], 0.0, "{task}: the idle character fell\n{idle}");
        assert_eq!(
            n[4], 100.0,
            "{task}: the idle character did not stand\n{idle}"
        );
        assert!(n[6] < 0.05, "{task}: the idle character moves\n{idle}");
    }

    // The models: every task runs, the numbers are finite, the character is mostly up.
    let out = run(&[]);
    let rows = outcome_rows(&out);
    let names: Vec<&str> = rows.iter().map(|(t, _)| t.as_str()).collect();
    assert_eq!(names, ["direction", "steering", "reach"], "{out}");
    for (task, n) in &rows {
        assert!(
            n.len() >= 7 && n.iter().all(|v| v.is_finite()),
            "{task}: {out}"
        );
        assert!(
            n[4] > 50.0,
            "{task}: standing only {}% of the time\n{out}",
            n[4]
        );
        assert!(n[5] > 0.6, "{task}: the pelvis is low\n{out}");
    }
    assert!(out.contains("tt_session_step median"), "{out}");
}
