//! `examples/mujoco`: the bundled models driving the humanoid in MuJoCo through the C header,
//! built against MuJoCo's shared library and headers as the PyPI wheel ships them and run under
//! AddressSanitizer + UndefinedBehaviorSanitizer for a few seconds per task.
//!
//! Needs `TT_MUJOCO_DIR`, the folder of the `mujoco` Python package (`.ci/run` installs it in a
//! virtual environment and sets it); without it the test says so and passes. With
//! `TT_RENDER_PYTHON` (a Python that imports `mujoco` and `numpy`) and ffmpeg on PATH, the
//! program's recording is also rendered by `tools/render/render.py`.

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

    // The characters start in the bundled BFM's standing pose, and the PD alone holds it: no
    // falls, always standing, still, the pelvis at the pose's height.
    let bfm =
        tasktokens_runtime::BfmFile::load(repo_root().join("models/bfm.safetensors")).unwrap();
    let height = bfm
        .standing_pose()
        .expect("the bundled BFM names its standing pose")
        .pelvis_height;
    let idle = run(&["--idle"]);
    assert!(idle.contains("from the BFM's standing pose"), "{idle}");
    let rows = outcome_rows(&idle);
    assert_eq!(rows.len(), 3, "{idle}");
    for (task, n) in &rows {
        assert!(
            (n[5] - f64::from(height)).abs() < 0.01,
            "{task}: the idle pelvis is not at the standing pose's {height} m\n{idle}"
        );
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

    // The recording of character 0 reads back as the trainer's recording format.
    let recording = scratch("mujoco_recording").join("run.safetensors");
    let out = run(&["--record", recording.to_str().unwrap()]);
    assert!(out.contains("wrote "), "{out}");
    check_recording(&recording, 3 * 90);
    render(&recording);
}

/// Checks the recording's layout (trainer/src/export/recording.rs): the metadata, the tensors'
/// dtypes and shapes, finite states, unit rotations, a parent before each child, one task label
/// per frame and a marker on each Reach frame.
fn check_recording(path: &Path, frames: usize) {
    use safetensors::{Dtype, SafeTensors};
    let bytes = std::fs::read(path).unwrap();
    let (_, header) = SafeTensors::read_metadata(&bytes).expect("a safetensors file");
    let meta = header.metadata().clone().expect("metadata");
    assert_eq!(meta["format"], "tasktokens-recording");
    assert_eq!(meta["version"], "1");
    assert_eq!(meta["frame_time"].parse::<f64>().unwrap(), 1.0 / 30.0);
    let labels: Vec<String> = serde_json::from_str(&meta["labels"]).unwrap();
    assert_eq!(labels, ["direction", "steering", "reach"]);
    let names: Vec<String> = serde_json::from_str(&meta["body_names"]).unwrap();
    assert_eq!(names.len(), 24);
    assert_eq!(names[0], "Pelvis");
    let st = SafeTensors::deserialize(&bytes).unwrap();
    // A tensor's 4-byte values, after checking its dtype and shape.
    let words = |name: &str, dtype: Dtype, shape: &[usize]| -> Vec<[u8; 4]> {
        let t = st.tensor(name).unwrap();
        assert_eq!((t.dtype(), t.shape()), (dtype, shape), "{name}");
        t.data()
            .chunks_exact(4)
            .map(|c| c.try_into().unwrap())
            .collect()
    };
    let f32s = |name: &str, shape: &[usize]| -> Vec<f32> {
        let w = words(name, Dtype::F32, shape);
        w.into_iter().map(f32::from_le_bytes).collect()
    };
    let i32s = |name: &str, shape: &[usize]| -> Vec<i32> {
        let w = words(name, Dtype::I32, shape);
        w.into_iter().map(i32::from_le_bytes).collect()
    };
    for (name, width) in [
        ("position", 3),
        ("rotation", 4),
        ("linear_velocity", 3),
        ("angular_velocity", 3),
    ] {
        let v = f32s(name, &[frames, 24, width]);
        assert!(v.iter().all(|x| x.is_finite()), "{name}");
        if name == "rotation" {
            for q in v.chunks_exact(4) {
                let norm = q.iter().map(|x| x * x).sum::<f32>().sqrt();
                assert!((norm - 1.0).abs() < 1e-4, "rotation norm {norm}");
            }
        }
    }
    let parent = i32s("parent", &[24]);
    assert_eq!(parent[0], -1);
    assert!(parent[1..]
        .iter()
        .enumerate()
        .all(|(i, &p)| p >= 0 && (p as usize) <= i));
    f32s("rest_offset", &[24, 3]);
    f32s("end_site", &[24, 3]);
    let label = i32s("label", &[frames]);
    let reach_frames = label.iter().filter(|&&l| l == 2).count();
    assert_eq!(reach_frames, frames / 3);
    assert!(
        label.windows(2).all(|w| w[0] <= w[1]),
        "the schedule runs in order"
    );
    let marker_frame = i32s("marker_frame", &[reach_frames]);
    assert!(marker_frame.iter().all(|&f| label[f as usize] == 2));
    f32s("marker", &[reach_frames, 3]);
}

/// Renders one second of the recording with tools/render/render.py and checks the three files
/// by their signatures.
fn render(recording: &Path) {
    let Some(python) = std::env::var_os("TT_RENDER_PYTHON") else {
        eprintln!("render skipped: TT_RENDER_PYTHON is not set");
        return;
    };
    let out = recording.parent().unwrap().join("render");
    let o = Command::new(python)
        .arg(repo_root().join("tools/render/render.py"))
        .arg(recording)
        .arg("--out")
        .arg(&out)
        .args(["--seconds", "1", "--width", "160", "--height", "120"])
        .output()
        .expect("running tools/render/render.py");
    assert!(
        o.status.success(),
        "render.py failed:\n{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    let head = |name: &str| -> Vec<u8> {
        let bytes = std::fs::read(out.join(name)).unwrap_or_else(|e| panic!("{name}: {e}"));
        bytes[..12.min(bytes.len())].to_vec()
    };
    assert_eq!(&head("run.gif")[..6], b"GIF89a");
    assert_eq!(&head("run_sheet.png")[..8], b"\x89PNG\r\n\x1a\n");
    assert_eq!(&head("run.mp4")[4..8], b"ftyp");
}
