//! Shared helpers of the C tests: where the header and the built libraries are, compiling and
//! running C programs, and writing small test models.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use tasktokens_runtime::config::BfmConfig;
use tasktokens_runtime::format::StandingPose;
use tasktokens_runtime::{BfmFile, TaskEncoderFile};

/// The workspace root.
pub fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .unwrap()
        .to_path_buf()
}

/// `include/`.
pub fn include_dir() -> PathBuf {
    repo_root().join("include")
}

/// The directory holding `libtasktokens.so` and `libtasktokens.a` as built for this test binary:
/// `cargo test` leaves them next to it in `<target>/<profile>/deps` (a `cargo build` copies them
/// up to `<target>/<profile>`), so CARGO_TARGET_DIR and the profile are respected.
pub fn lib_dir() -> PathBuf {
    let exe = std::env::current_exe().unwrap();
    let deps = exe.parent().unwrap();
    let candidates = [deps.to_path_buf(), deps.parent().unwrap().to_path_buf()];
    candidates
        .iter()
        .find(|d| d.join("libtasktokens.so").exists() && d.join("libtasktokens.a").exists())
        .unwrap_or_else(|| {
            panic!("libtasktokens.so and libtasktokens.a not found in {candidates:?}")
        })
        .clone()
}

/// A scratch directory for one test, under the target's tmp dir.
pub fn scratch(name: &str) -> PathBuf {
    let d = Path::new(env!("CARGO_TARGET_TMPDIR"))
        .join("tt-ffi")
        .join(name);
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// How a C program is linked.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Link {
    /// Against `libtasktokens.so` (with an rpath).
    Shared,
    /// Against `libtasktokens.a` and the system libraries Rust's std needs.
    Static,
    /// Against the shared library, built with `-fsanitize=address,undefined`.
    Sanitized,
}

/// Compiles C sources into `out` with `-std=c99 -Wall -Wextra -Wpedantic -Werror`.
pub fn compile_c(sources: &[PathBuf], out: &Path, link: Link) {
    let lib = lib_dir();
    let mut cmd = Command::new(std::env::var("CC").unwrap_or_else(|_| "cc".into()));
    cmd.args([
        "-std=c99",
        "-Wall",
        "-Wextra",
        "-Wpedantic",
        "-Werror",
        "-g",
        "-O1",
    ])
    .arg("-D_POSIX_C_SOURCE=200809L")
    .arg("-I")
    .arg(include_dir())
    .args(sources)
    .arg("-o")
    .arg(out);
    match link {
        Link::Shared | Link::Sanitized => {
            if link == Link::Sanitized {
                cmd.args([
                    "-fsanitize=address,undefined",
                    "-fno-omit-frame-pointer",
                    "-fno-sanitize-recover=all",
                ]);
            }
            cmd.arg("-L")
                .arg(&lib)
                .arg("-ltasktokens")
                .arg(format!("-Wl,-rpath,{}", lib.display()));
        }
        Link::Static => {
            cmd.arg(lib.join("libtasktokens.a"));
        }
    }
    cmd.args(["-lpthread", "-ldl", "-lm"]);
    if link == Link::Static {
        cmd.args(["-lgcc_s", "-lutil", "-lrt", "-lc"]);
    }
    let o = cmd.output().expect("running the C compiler");
    assert!(
        o.status.success(),
        "compiling {sources:?} failed:\n{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
}

/// Runs a program and returns its output, failing the test (with the output) on a non-zero exit.
pub fn run_ok(cmd: &mut Command) -> Output {
    // `cargo test` puts <target>/<profile> on LD_LIBRARY_PATH, where an earlier `cargo build`
    // may have left an older libtasktokens.so that would win over the program's RUNPATH (the
    // library this test binary was built with).
    cmd.env_remove("LD_LIBRARY_PATH");
    let o = cmd.output().expect("running the program");
    let text = format!(
        "{cmd:?} exited with {}\n--- stdout\n{}\n--- stderr\n{}",
        o.status,
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(o.status.success(), "{text}");
    o
}

/// Environment for sanitized runs: stop at the first error, report leaks.
pub fn sanitizer_env(cmd: &mut Command) -> &mut Command {
    cmd.env(
        "ASAN_OPTIONS",
        "detect_leaks=1:halt_on_error=1:abort_on_error=0:exitcode=23",
    )
    .env(
        "UBSAN_OPTIONS",
        "halt_on_error=1:print_stacktrace=1:exitcode=24",
    )
    .env("LSAN_OPTIONS", "exitcode=25")
}

/// Paths of the test models written by [`write_models`].
pub struct Models {
    /// A compact SMPL BFM.
    pub bfm: PathBuf,
    /// Task encoder `direction` (3 observation values).
    pub direction: PathBuf,
    /// Task encoder `reach` (3 observation values).
    pub reach: PathBuf,
    /// The first 1000 bytes of `direction`.
    pub truncated: PathBuf,
    /// An encoder whose metadata says one more input than its tensors have.
    pub wrong_shape: PathBuf,
    /// A `direction` encoder trained for another BFM.
    pub other_bfm: PathBuf,
    /// `bfm` without its standing pose (the same content hash).
    pub bare_bfm: PathBuf,
}

/// The BFM file the tests use (compact SMPL configuration, seeded).
pub fn test_bfm() -> BfmFile {
    BfmFile::random(BfmConfig::compact_smpl(), 7).unwrap()
}

/// The standing pose of the test models' `bfm`: angle k is k / 100 rad, the pelvis at 0.93 m
/// (`ffi/tests/c/misuse.c` checks these values).
pub fn test_standing_pose(bfm: &BfmFile) -> StandingPose {
    StandingPose {
        pelvis_height: 0.93,
        joint_angles: (0..bfm.config.action_size)
            .map(|k| k as f32 / 100.0)
            .collect(),
    }
}

/// Writes the test models into `dir`.
pub fn write_models(dir: &Path) -> Models {
    let bfm = test_bfm();
    let direction = TaskEncoderFile::random(&bfm, "direction", 3 + 6, &[64, 64], 1).unwrap();
    let reach = TaskEncoderFile::random(&bfm, "reach", 3 + 6, &[64, 64], 2).unwrap();
    let m = Models {
        bfm: dir.join("bfm.safetensors"),
        direction: dir.join("direction.safetensors"),
        reach: dir.join("reach.safetensors"),
        truncated: dir.join("truncated.safetensors"),
        wrong_shape: dir.join("wrong_shape.safetensors"),
        other_bfm: dir.join("other_bfm.safetensors"),
        bare_bfm: dir.join("bare_bfm.safetensors"),
    };
    bfm.save(&m.bare_bfm).unwrap();
    let mut posed = bfm.clone();
    posed
        .set_standing_pose(Some(test_standing_pose(&bfm)))
        .unwrap();
    posed.save(&m.bfm).unwrap();
    direction.save(&m.direction).unwrap();
    reach.save(&m.reach).unwrap();
    let bytes = direction.to_bytes().unwrap();
    std::fs::write(&m.truncated, &bytes[..1000]).unwrap();
    let mut wrong = direction.clone();
    wrong.config.input_size += 1;
    std::fs::write(&m.wrong_shape, wrong.to_bytes().unwrap()).unwrap();
    let other = BfmFile::random(BfmConfig::compact_smpl(), 8).unwrap();
    TaskEncoderFile::random(&other, "direction", 3 + 6, &[64, 64], 1)
        .unwrap()
        .save(&m.other_bfm)
        .unwrap();
    m
}
