//! Status codes, the per-thread error message, and the one guard every entry point goes through.

use std::any::Any;
use std::cell::{Cell, RefCell};
use std::ffi::{c_char, CStr};
use std::fmt::Write as _;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::Once;

use tasktokens_runtime::Error;

/// Status of a fallible call: `TT_OK` (0) or one of the `TT_ERROR_*` codes. Codes are only ever
/// appended, never renumbered.
#[allow(non_camel_case_types)]
pub type tt_status = i32;

/// The call succeeded.
pub const TT_OK: tt_status = 0;
/// A required pointer argument was NULL.
pub const TT_ERROR_NULL_ARGUMENT: tt_status = 1;
/// An argument is invalid (wrong length, non-finite value, bad flag, invalid UTF-8, misaligned
/// array, ...).
pub const TT_ERROR_INVALID_ARGUMENT: tt_status = 2;
/// An options or info struct's `size` field is not one this library knows.
pub const TT_ERROR_STRUCT_SIZE: tt_status = 3;
/// A character slot, task index, body index or enum value is out of range.
pub const TT_ERROR_OUT_OF_RANGE: tt_status = 4;
/// A caller buffer is too small; the message says how large it must be.
pub const TT_ERROR_BUFFER_TOO_SMALL: tt_status = 5;
/// A file could not be read.
pub const TT_ERROR_IO: tt_status = 6;
/// A model file is invalid: truncated, corrupt, wrong kind or version, or tensors that do not
/// match its configuration.
pub const TT_ERROR_INVALID_FILE: tt_status = 7;
/// A task encoder does not belong to this BFM (it was trained for another, or its output width
/// does not fit). A saved character state of another BFM is `TT_ERROR_INVALID_ARGUMENT`.
pub const TT_ERROR_INCOMPATIBLE: tt_status = 8;
/// The session already holds its maximum number of characters.
pub const TT_ERROR_SESSION_FULL: tt_status = 9;
/// A character was not given its input (`tt_session_set_input`) before `tt_session_step`.
pub const TT_ERROR_MISSING_INPUT: tt_status = 10;
/// The model failed internally (a bug: please report it with the message).
pub const TT_ERROR_INTERNAL: tt_status = 11;
/// A panic was caught inside the library (a bug: please report it with the message). The object
/// the call was given may hold partial changes and should be destroyed.
pub const TT_ERROR_PANIC: tt_status = 12;

/// The model produced a NaN or an infinity for a character (a bug, or a state or input that
/// drives the model out of range); nothing was written. `tt_session_failed_character` names
/// the character.
pub const TT_ERROR_NON_FINITE_OUTPUT: tt_status = 13;
/// Memory could not be reserved for a buffer whose size comes from a model file and the
/// session's character count.
pub const TT_ERROR_OUT_OF_MEMORY: tt_status = 14;
/// The model file does not carry the optional part asked for (a standing pose,
/// `tt_bfm_standing_pose`); nothing was written.
pub const TT_ERROR_NOT_PRESENT: tt_status = 15;

/// An error on its way to the C caller: a status code and a message.
#[derive(Debug)]
pub(crate) enum FfiError {
    /// A NULL pointer argument.
    Null(&'static str),
    /// Any other failure.
    Status(tt_status, String),
}

impl FfiError {
    pub(crate) fn new(code: tt_status, msg: impl Into<String>) -> Self {
        FfiError::Status(code, msg.into())
    }
    pub(crate) fn invalid(msg: impl Into<String>) -> Self {
        Self::new(TT_ERROR_INVALID_ARGUMENT, msg)
    }
    pub(crate) fn range(msg: impl Into<String>) -> Self {
        Self::new(TT_ERROR_OUT_OF_RANGE, msg)
    }
}

impl From<Error> for FfiError {
    fn from(e: Error) -> Self {
        let code = match e.cause() {
            Error::Io { .. } => TT_ERROR_IO,
            Error::Safetensors(_)
            | Error::Metadata(_)
            | Error::Config(_)
            | Error::Tensor { .. } => TT_ERROR_INVALID_FILE,
            Error::Incompatible { .. } => TT_ERROR_INCOMPATIBLE,
            Error::Argument { .. } => TT_ERROR_INVALID_ARGUMENT,
            Error::NonFiniteOutput { .. } => TT_ERROR_NON_FINITE_OUTPUT,
            Error::MissingInput => TT_ERROR_MISSING_INPUT,
            Error::OutOfMemory { .. } => TT_ERROR_OUT_OF_MEMORY,
            Error::Character { .. } => TT_ERROR_INTERNAL,
        };
        FfiError::Status(code, e.to_string())
    }
}

/// Result of an entry point's body.
pub(crate) type FfiResult<T = ()> = Result<T, FfiError>;

thread_local! {
    /// The message of the most recent call on this thread (empty after a success). Clearing and
    /// rewriting it reuses its allocation.
    static LAST_ERROR: RefCell<String> = const { RefCell::new(String::new()) };
}

fn set_last_error(function: &str, code: tt_status, detail: &dyn std::fmt::Display) {
    LAST_ERROR.with(|m| {
        if let Ok(mut m) = m.try_borrow_mut() {
            m.clear();
            let _ = write!(m, "{function}: {}: {detail}", status_name(code));
        }
    });
}

fn clear_last_error() {
    LAST_ERROR.with(|m| {
        if let Ok(mut m) = m.try_borrow_mut() {
            m.clear();
        }
    });
}

/// Copies the current thread's last error message into `buf` (see `tt_last_error_message`).
pub(crate) fn copy_last_error(buf: *mut c_char, buf_len: usize) -> usize {
    LAST_ERROR.with(|m| match m.try_borrow() {
        Ok(m) => copy_c_string(&m, buf, buf_len),
        Err(_) => 0,
    })
}

/// Copies `s` and a NUL into `buf` (at most `buf_len` bytes, truncating at a UTF-8 boundary)
/// and returns `s.len()`. Writes nothing when `buf` is NULL or `buf_len` is 0.
pub(crate) fn copy_c_string(s: &str, buf: *mut c_char, buf_len: usize) -> usize {
    if !buf.is_null() && buf_len > 0 {
        let mut n = s.len().min(buf_len - 1);
        while !s.is_char_boundary(n) {
            n -= 1;
        }
        // SAFETY: the caller promises `buf` holds `buf_len` bytes; `n + 1 <= buf_len`.
        unsafe {
            std::ptr::copy_nonoverlapping(s.as_ptr(), buf.cast::<u8>(), n);
            *buf.add(n) = 0;
        }
    }
    s.len()
}

/// The name of a status code, e.g. `"TT_ERROR_NULL_ARGUMENT"` (NUL-terminated, static).
pub(crate) fn status_name_c(code: tt_status) -> &'static CStr {
    match code {
        TT_OK => c"TT_OK",
        TT_ERROR_NULL_ARGUMENT => c"TT_ERROR_NULL_ARGUMENT",
        TT_ERROR_INVALID_ARGUMENT => c"TT_ERROR_INVALID_ARGUMENT",
        TT_ERROR_STRUCT_SIZE => c"TT_ERROR_STRUCT_SIZE",
        TT_ERROR_OUT_OF_RANGE => c"TT_ERROR_OUT_OF_RANGE",
        TT_ERROR_BUFFER_TOO_SMALL => c"TT_ERROR_BUFFER_TOO_SMALL",
        TT_ERROR_IO => c"TT_ERROR_IO",
        TT_ERROR_INVALID_FILE => c"TT_ERROR_INVALID_FILE",
        TT_ERROR_INCOMPATIBLE => c"TT_ERROR_INCOMPATIBLE",
        TT_ERROR_SESSION_FULL => c"TT_ERROR_SESSION_FULL",
        TT_ERROR_MISSING_INPUT => c"TT_ERROR_MISSING_INPUT",
        TT_ERROR_INTERNAL => c"TT_ERROR_INTERNAL",
        TT_ERROR_PANIC => c"TT_ERROR_PANIC",
        TT_ERROR_NON_FINITE_OUTPUT => c"TT_ERROR_NON_FINITE_OUTPUT",
        TT_ERROR_OUT_OF_MEMORY => c"TT_ERROR_OUT_OF_MEMORY",
        TT_ERROR_NOT_PRESENT => c"TT_ERROR_NOT_PRESENT",
        _ => c"TT_UNKNOWN_STATUS",
    }
}

fn status_name(code: tt_status) -> &'static str {
    status_name_c(code).to_str().unwrap_or("TT_UNKNOWN_STATUS")
}

fn panic_message(payload: &(dyn Any + Send)) -> &str {
    if let Some(s) = payload.downcast_ref::<&str>() {
        s
    } else if let Some(s) = payload.downcast_ref::<String>() {
        s
    } else {
        "(no message)"
    }
}

thread_local! {
    /// Depth of library entry points on this thread (the panic hook stays quiet inside them).
    static IN_LIBRARY: Cell<u32> = const { Cell::new(0) };
    /// Where the last panic inside the library happened, for the error message.
    static PANIC_LOCATION: RefCell<Option<String>> = const { RefCell::new(None) };
}

/// Installs, once per process, a panic hook that keeps panics inside the library's entry points
/// off the host's stderr: their message and location go to the thread's last error instead (set
/// `TT_PANIC_STDERR=1` to also print them). Panics anywhere else go to the hook that was there.
fn install_panic_hook() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        let previous = std::panic::take_hook();
        let print = std::env::var_os("TT_PANIC_STDERR").is_some();
        std::panic::set_hook(Box::new(move |info| {
            if IN_LIBRARY.with(Cell::get) > 0 {
                let at = info
                    .location()
                    .map(|l| format!("{}:{}", l.file(), l.line()));
                PANIC_LOCATION.with(|p| *p.borrow_mut() = at);
                if !print {
                    return;
                }
            }
            previous(info)
        }));
    });
}

/// Runs `body` with the panic hook quiet on this thread; catches any panic.
fn run_quietly<T>(body: impl FnOnce() -> T) -> std::thread::Result<T> {
    install_panic_hook();
    IN_LIBRARY.with(|d| d.set(d.get() + 1));
    let result = catch_unwind(AssertUnwindSafe(body));
    IN_LIBRARY.with(|d| d.set(d.get() - 1));
    result
}

/// The boundary of every fallible entry point: runs `body`, catches any panic, maps the result to
/// a status code and records the message of a failure in the thread's last error (a success
/// clears it). `function` is the entry point's C name, for the message.
pub(crate) fn guard(function: &'static str, body: impl FnOnce() -> FfiResult) -> tt_status {
    match run_quietly(body) {
        Ok(Ok(())) => {
            clear_last_error();
            TT_OK
        }
        Ok(Err(FfiError::Null(name))) => {
            set_last_error(
                function,
                TT_ERROR_NULL_ARGUMENT,
                &format_args!("`{name}` is NULL"),
            );
            TT_ERROR_NULL_ARGUMENT
        }
        Ok(Err(FfiError::Status(code, msg))) => {
            set_last_error(function, code, &msg);
            code
        }
        Err(payload) => {
            let at = PANIC_LOCATION
                .with(|p| p.borrow_mut().take())
                .map_or_else(String::new, |l| format!(" (at {l})"));
            set_last_error(
                function,
                TT_ERROR_PANIC,
                &format_args!("panic: {}{at}", panic_message(&*payload)),
            );
            TT_ERROR_PANIC
        }
    }
}

/// The boundary of the infallible entry points (queries returning a value): catches any panic
/// and returns `on_panic` instead. Leaves the last error untouched.
pub(crate) fn guard_value<T>(on_panic: T, body: impl FnOnce() -> T) -> T {
    run_quietly(body).unwrap_or(on_panic)
}
