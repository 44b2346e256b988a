//! C programs built against the static and the shared library: the game-loop and frame-threads
//! examples, the misuse test and the threads test, also under AddressSanitizer + UndefinedBehaviorSanitizer (and
//! valgrind, when `TT_VALGRIND=1`, as `.ci/run` sets).

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

use common::{compile_c, run_ok, sanitizer_env, scratch, write_models, Link, Models};

fn models() -> &'static Models {
    static M: OnceLock<Models> = OnceLock::new();
    M.get_or_init(|| write_models(&scratch("models")))
}

fn example_source() -> PathBuf {
    common::repo_root().join("examples/c/game_loop.c")
}

fn test_source(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/c")
        .join(name)
}

fn build(name: &str, src: PathBuf, link: Link) -> PathBuf {
    let dir = scratch(&format!("{name}-{link:?}"));
    let exe = dir.join(name);
    compile_c(&[src], &exe, link);
    exe
}

fn game_loop_args(cmd: &mut Command) -> &mut Command {
    let m = models();
    cmd.arg(&m.bfm).arg(&m.direction).arg(&m.reach)
}

/// A shorter run for valgrind (which is ~50x slower).
fn short_game_loop_args(cmd: &mut Command) -> &mut Command {
    game_loop_args(cmd).arg(VALGRIND_FRAMES.to_string())
}

const VALGRIND_FRAMES: usize = 8;

fn misuse_args(cmd: &mut Command) -> &mut Command {
    let m = models();
    cmd.arg(&m.bfm)
        .arg(&m.direction)
        .arg(&m.truncated)
        .arg(&m.wrong_shape)
        .arg(&m.other_bfm)
        .arg(&m.bare_bfm)
}

fn threads_args(cmd: &mut Command) -> &mut Command {
    let m = models();
    cmd.arg(&m.bfm).arg(&m.direction).arg("4").arg("12")
}

/// Checks the example's output for a run of `frames` frames.
fn check_game_loop_output(stdout: &[u8], frames: usize) {
    let out = String::from_utf8_lossy(stdout);
    for needle in [
        "BFM: 24 bodies (root Pelvis), 69 actions".to_string(),
        "4 characters at 30 Hz".to_string(),
        format!("frame {}: character 0 switches to task reach", frames / 2),
        format!("frame {:3}: step", frames - 1),
        "restored it into character 1".to_string(),
        format!("step time over {frames} frames, 4 characters: median"),
        "done".to_string(),
    ] {
        assert!(out.contains(&needle), "missing {needle:?} in:\n{out}");
    }
    let lines = out
        .lines()
        .filter(|l| l.starts_with("frame ") && l.contains(" ms,"))
        .count();
    assert_eq!(lines, frames, "one line per frame:\n{out}");
}

#[test]
fn game_loop_example_shared() {
    let exe = build("game_loop", example_source(), Link::Shared);
    let o = run_ok(game_loop_args(&mut Command::new(exe)));
    check_game_loop_output(&o.stdout, 90);
}

#[test]
fn game_loop_example_static() {
    let exe = build("game_loop", example_source(), Link::Static);
    let o = run_ok(game_loop_args(&mut Command::new(exe)));
    check_game_loop_output(&o.stdout, 90);
}

#[test]
fn frame_threads_example_steps_on_several_workers() {
    let src = common::repo_root().join("examples/c/frame_threads.c");
    let exe = build("frame_threads", src, Link::Shared);
    let m = models();
    let o = run_ok(
        Command::new(exe)
            .arg(&m.bfm)
            .arg(&m.direction)
            .args(["6", "4", "1", "2", "4"]),
    );
    let out = String::from_utf8_lossy(&o.stdout);
    for needle in [
        "6 characters, kernel ",
        "| 6 | 1 |",
        "| 6 | 2 |",
        "| 6 | 4 |",
        "done",
    ] {
        assert!(out.contains(needle), "missing {needle:?} in:\n{out}");
    }
}

#[test]
fn misuse_shared() {
    let exe = build("misuse", test_source("misuse.c"), Link::Shared);
    let o = run_ok(misuse_args(&mut Command::new(exe)));
    assert!(String::from_utf8_lossy(&o.stdout).contains(" 0 failures"));
    // The forced panics reached the last error only, not the game's stderr.
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!err.contains("panicked"), "panic printed to stderr:\n{err}");
}

#[test]
fn misuse_static() {
    let exe = build("misuse", test_source("misuse.c"), Link::Static);
    let o = run_ok(misuse_args(&mut Command::new(exe)));
    assert!(String::from_utf8_lossy(&o.stdout).contains(" 0 failures"));
}

#[test]
fn threads_share_one_bfm_bitwise() {
    let exe = build("threads", test_source("threads.c"), Link::Shared);
    let o = run_ok(threads_args(&mut Command::new(exe)));
    assert!(String::from_utf8_lossy(&o.stdout).contains("bitwise equal"));
}

// ---- sanitizers ----

#[test]
fn misuse_under_asan_ubsan() {
    let exe = build("misuse", test_source("misuse.c"), Link::Sanitized);
    let o = run_ok(sanitizer_env(misuse_args(&mut Command::new(exe))));
    assert!(String::from_utf8_lossy(&o.stdout).contains(" 0 failures"));
}

#[test]
fn game_loop_under_asan_ubsan() {
    let exe = build("game_loop", example_source(), Link::Sanitized);
    let o = run_ok(sanitizer_env(game_loop_args(&mut Command::new(exe))));
    check_game_loop_output(&o.stdout, 90);
}

#[test]
fn threads_under_asan_ubsan() {
    let exe = build("threads", test_source("threads.c"), Link::Sanitized);
    let o = run_ok(sanitizer_env(threads_args(&mut Command::new(exe))));
    assert!(String::from_utf8_lossy(&o.stdout).contains("bitwise equal"));
}

/// Runs `exe` under valgrind (memcheck, full leak check, any error fails) when `TT_VALGRIND=1`.
///
/// Definite and indirect leaks fail; "possibly lost" blocks do not: they are the thread stacks of
/// the rayon pool that candle's CPU matrix products start once per process and never join.
fn valgrind(
    name: &str,
    src: PathBuf,
    args: fn(&mut Command) -> &mut Command,
) -> Option<std::process::Output> {
    if std::env::var("TT_VALGRIND").as_deref() != Ok("1") {
        eprintln!("skipping valgrind (set TT_VALGRIND=1; .ci/run does)");
        return None;
    }
    let exe = build(name, src, Link::Shared);
    let mut cmd = Command::new("valgrind");
    cmd.args([
        "--error-exitcode=1",
        "--leak-check=full",
        "--errors-for-leak-kinds=definite,indirect",
        "--quiet",
    ])
    .arg(exe);
    Some(run_ok(args(&mut cmd)))
}

#[test]
fn misuse_under_valgrind() {
    if let Some(o) = valgrind("misuse", test_source("misuse.c"), misuse_args) {
        assert!(String::from_utf8_lossy(&o.stdout).contains(" 0 failures"));
    }
}

#[test]
fn game_loop_under_valgrind() {
    if let Some(o) = valgrind("game_loop", example_source(), short_game_loop_args) {
        check_game_loop_output(&o.stdout, VALGRIND_FRAMES);
    }
}
