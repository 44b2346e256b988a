//! The C ABI of the tasktokens runtime: `libtasktokens` (shared and static) and
//! `include/tasktokens.h`, generated from this crate by cbindgen.
//!
//! A thin layer over [`tasktokens_runtime`]: it validates and converts C arguments and nothing
//! else. Conventions (see `docs/C_API.md`):
//!
//! - every symbol is prefixed `tt_` / `TT_`;
//! - every fallible call returns a [`tt_status`] and records a per-thread message
//!   ([`tt_last_error_message`]); every entry point goes through one guard
//!   ([`error::guard`]) that catches panics and maps errors to codes;
//! - the ownership of each opaque type is stated once, by its [`handle::Castable`] impl:
//!   [`tt_bfm`] and [`tt_task_encoder`] are reference-counted and immutable, [`tt_session`] is
//!   owned by one caller and used by one thread at a time;
//! - options structs start with their size and have a `*_default_options()` function.
#![warn(missing_docs)]
#![deny(unsafe_op_in_unsafe_fn)]

mod args;
pub mod error;
mod handle;
pub mod model;
pub mod session;

use std::ffi::c_char;

pub use error::*;
pub use model::*;
pub use session::*;

/// Major version of the header (compare with `tt_version_number()` at run time).
pub const TT_VERSION_MAJOR: u32 = 0;
/// Minor version of the header.
pub const TT_VERSION_MINOR: u32 = 1;
/// Patch version of the header.
pub const TT_VERSION_PATCH: u32 = 0;
/// `TT_VERSION_MAJOR * 10000 + TT_VERSION_MINOR * 100 + TT_VERSION_PATCH`.
pub const TT_VERSION_NUMBER: u32 = 100;

/// --------------------------------------------------------------------------------------------
/// Version and errors
/// --------------------------------------------------------------------------------------------
///
/// The library's version as a static NUL-terminated string, e.g. `"0.1.0"` (never freed).
/// Thread-safety: any thread.
#[no_mangle]
pub extern "C" fn tt_version() -> *const c_char {
    error::guard_value(std::ptr::null(), || {
        concat!(env!("CARGO_PKG_VERSION"), "\0").as_ptr().cast()
    })
}

/// The library's version as `major * 10000 + minor * 100 + patch`; a program checks it against
/// `TT_VERSION_NUMBER` (the header it was compiled with) at start-up.
/// Thread-safety: any thread.
#[no_mangle]
pub extern "C" fn tt_version_number() -> u32 {
    error::guard_value(0, || {
        let p = |s: &str| s.parse::<u32>().unwrap_or(0);
        p(env!("CARGO_PKG_VERSION_MAJOR")) * 10000
            + p(env!("CARGO_PKG_VERSION_MINOR")) * 100
            + p(env!("CARGO_PKG_VERSION_PATCH"))
    })
}

/// The name of a status code as a static NUL-terminated string (`"TT_OK"`,
/// `"TT_ERROR_NULL_ARGUMENT"`, ...; `"TT_UNKNOWN_STATUS"` for other values). Never freed.
/// Thread-safety: any thread.
#[no_mangle]
pub extern "C" fn tt_status_name(status: tt_status) -> *const c_char {
    error::guard_value(c"TT_UNKNOWN_STATUS".as_ptr(), || {
        status_name_c(status).as_ptr()
    })
}

/// Copies the message of the calling thread's most recent call into `buf` (at most `buf_len`
/// bytes, NUL-terminated, truncated if needed) and returns its full length without the NUL. The
/// message names the function, the status and what was wrong; it is empty after a call that
/// succeeded. `buf` may be NULL (with any `buf_len`) to query the length. Reading it does not
/// change it.
/// Thread-safety: any thread; each thread has its own message.
///
/// # Safety
/// `buf` is NULL or holds `buf_len` writable bytes.
#[no_mangle]
pub unsafe extern "C" fn tt_last_error_message(buf: *mut c_char, buf_len: usize) -> usize {
    error::guard_value(0, || error::copy_last_error(buf, buf_len))
}

/// A test-only entry point (not in the header; only with the `test-hooks` feature, which only
/// this crate's tests enable): panics inside the guard, to show that a panic becomes
/// `TT_ERROR_PANIC` and the process lives.
#[cfg(feature = "test-hooks")]
#[doc(hidden)]
#[no_mangle]
pub extern "C" fn tt_test_force_panic() -> tt_status {
    guard("tt_test_force_panic", || {
        panic!("forced panic for testing the boundary")
    })
}
