//! The committed header is what the pinned cbindgen generates, compiles alone as C99 and C++
//! with every warning an error, and carries the crate's version.

mod common;

use std::path::Path;
use std::process::Command;

use common::{include_dir, repo_root, scratch};

fn generate() -> String {
    let crate_dir = env!("CARGO_MANIFEST_DIR");
    let config = cbindgen::Config::from_file(Path::new(crate_dir).join("cbindgen.toml"))
        .expect("reading ffi/cbindgen.toml");
    let mut out = Vec::new();
    cbindgen::Builder::new()
        .with_crate(crate_dir)
        .with_config(config)
        .generate()
        .expect("cbindgen")
        .write(&mut out);
    String::from_utf8(out).unwrap()
}

#[test]
fn header_is_up_to_date() {
    let path = include_dir().join("tasktokens.h");
    let fresh = generate();
    if std::env::var_os("TT_BLESS_HEADER").is_some() {
        std::fs::write(&path, &fresh).unwrap();
        return;
    }
    let committed = std::fs::read_to_string(&path).unwrap_or_default();
    if committed != fresh {
        let diff = committed
            .lines()
            .zip(fresh.lines())
            .enumerate()
            .find(|(_, (a, b))| a != b)
            .map(|(i, (a, b))| format!("first difference at line {}:\n- {a}\n+ {b}", i + 1))
            .unwrap_or_else(|| "the files differ in length".into());
        panic!(
            "include/tasktokens.h is stale; regenerate it with\n  TT_BLESS_HEADER=1 cargo test -p \
             tasktokens-ffi --test header\n{diff}"
        );
    }
}

fn compile_alone(compiler: &str, std: &str, ext: &str) {
    let dir = scratch(&format!("header-{compiler}"));
    let src = dir.join(format!("alone.{ext}"));
    // The header first, so that it cannot lean on an earlier include.
    std::fs::write(
        &src,
        "#include \"tasktokens.h\"\nint main(void) { return tt_version_number() == TT_VERSION_NUMBER ? 0 : 1; }\n",
    )
    .unwrap();
    let o = Command::new(compiler)
        .args([
            std,
            "-Wall",
            "-Wextra",
            "-Wpedantic",
            "-Werror",
            "-fsyntax-only",
        ])
        .arg("-I")
        .arg(include_dir())
        .arg(&src)
        .output()
        .unwrap_or_else(|e| panic!("running {compiler}: {e}"));
    assert!(
        o.status.success(),
        "{compiler} {std} rejects the header:\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
}

#[test]
fn header_compiles_alone_as_c99() {
    compile_alone("gcc", "-std=c99", "c");
}

#[test]
fn header_compiles_alone_as_cxx() {
    compile_alone("g++", "-std=c++11", "cpp");
}

#[test]
fn header_compiles_alone_with_clang_if_present() {
    if Command::new("clang").arg("--version").output().is_ok() {
        compile_alone("clang", "-std=c99", "c");
    }
}

#[test]
fn version_macros_match_cargo_toml() {
    let h = std::fs::read_to_string(include_dir().join("tasktokens.h")).unwrap();
    let define = |name: &str| -> u32 {
        h.lines()
            .find_map(|l| l.strip_prefix(&format!("#define {name} ")))
            .unwrap_or_else(|| panic!("no #define {name}"))
            .trim()
            .parse()
            .unwrap()
    };
    let v = |s: &str| s.parse::<u32>().unwrap();
    let (ma, mi, pa) = (
        v(env!("CARGO_PKG_VERSION_MAJOR")),
        v(env!("CARGO_PKG_VERSION_MINOR")),
        v(env!("CARGO_PKG_VERSION_PATCH")),
    );
    assert_eq!(define("TT_VERSION_MAJOR"), ma);
    assert_eq!(define("TT_VERSION_MINOR"), mi);
    assert_eq!(define("TT_VERSION_PATCH"), pa);
    assert_eq!(define("TT_VERSION_NUMBER"), ma * 10000 + mi * 100 + pa);
    assert_eq!(tasktokens::tt_version_number(), ma * 10000 + mi * 100 + pa);
    // SAFETY: a static NUL-terminated string.
    let s = unsafe { std::ffi::CStr::from_ptr(tasktokens::tt_version()) };
    assert_eq!(s.to_str().unwrap(), env!("CARGO_PKG_VERSION"));
    let _ = repo_root();
}
