//! Fallible allocation of buffers whose sizes come from a model file and a character count:
//! a size that cannot be reserved is an [`Error::OutOfMemory`] naming the buffer, never an
//! abort of the host.

use crate::error::{Error, Result};

/// `len` copies of `value`, reserved fallibly.
pub(crate) fn filled<T: Clone>(len: usize, value: T, what: &str) -> Result<Vec<T>> {
    let mut v = Vec::new();
    v.try_reserve_exact(len)
        .map_err(|_| out_of_memory::<T>(len, what))?;
    v.resize(len, value);
    Ok(v)
}

/// An empty vector with room for `len` values, reserved fallibly.
pub(crate) fn with_capacity<T>(len: usize, what: &str) -> Result<Vec<T>> {
    let mut v = Vec::new();
    v.try_reserve_exact(len)
        .map_err(|_| out_of_memory::<T>(len, what))?;
    Ok(v)
}

/// The error for `len` values of `T` that could not be reserved.
pub(crate) fn out_of_memory<T>(len: usize, what: &str) -> Error {
    Error::OutOfMemory {
        what: what.to_string(),
        bytes: len.saturating_mul(size_of::<T>()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_impossible_size_is_an_error_naming_the_buffer() {
        let e = filled(usize::MAX / 2, 0.0f32, "the test buffer").unwrap_err();
        assert!(
            matches!(&e, Error::OutOfMemory { what, bytes } if what == "the test buffer" && *bytes == usize::MAX),
            "{e}"
        );
        let e = with_capacity::<u64>(1 << 61, "another").unwrap_err();
        assert!(e.to_string().contains("another"), "{e}");
        assert_eq!(filled(3, 7u8, "small").unwrap(), vec![7, 7, 7]);
    }
}
