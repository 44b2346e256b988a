//! Validation and conversion of C arguments: pointers, arrays, strings, sized structs.

use std::ffi::{c_char, CStr};

use crate::error::{
    copy_c_string, FfiError, FfiResult, TT_ERROR_BUFFER_TOO_SMALL, TT_ERROR_STRUCT_SIZE,
};

/// A required output pointer, checked for NULL and alignment.
pub(crate) fn out_ptr<'a, T>(ptr: *mut T, name: &'static str) -> FfiResult<&'a mut T> {
    if ptr.is_null() {
        return Err(FfiError::Null(name));
    }
    if !ptr.is_aligned() {
        return Err(FfiError::invalid(format!("`{name}` is misaligned")));
    }
    // SAFETY: non-NULL and aligned; the caller promises it points to a writable `T`.
    Ok(unsafe { &mut *ptr })
}

/// A required input pointer, checked for NULL and alignment.
pub(crate) fn in_ref<'a, T>(ptr: *const T, name: &'static str) -> FfiResult<&'a T> {
    if ptr.is_null() {
        return Err(FfiError::Null(name));
    }
    if !ptr.is_aligned() {
        return Err(FfiError::invalid(format!("`{name}` is misaligned")));
    }
    // SAFETY: non-NULL and aligned; the caller promises it points to a readable `T`.
    Ok(unsafe { &*ptr })
}

/// An input array of `len` elements; NULL is allowed only when `len` is 0.
pub(crate) fn in_slice<'a, T>(ptr: *const T, len: usize, name: &'static str) -> FfiResult<&'a [T]> {
    if len == 0 {
        return Ok(&[]);
    }
    if ptr.is_null() {
        return Err(FfiError::Null(name));
    }
    if !ptr.is_aligned() {
        return Err(FfiError::invalid(format!("`{name}` is misaligned")));
    }
    if len
        .checked_mul(size_of::<T>())
        .is_none_or(|b| b > isize::MAX as usize)
    {
        return Err(FfiError::invalid(format!(
            "`{name}`: length {len} is too large"
        )));
    }
    // SAFETY: non-NULL, aligned, size in range; the caller promises `len` readable elements.
    Ok(unsafe { std::slice::from_raw_parts(ptr, len) })
}

/// An optional output array of `len` elements (NULL = not requested).
pub(crate) fn out_slice_opt<'a, T>(
    ptr: *mut T,
    len: usize,
    name: &'static str,
) -> FfiResult<Option<&'a mut [T]>> {
    if ptr.is_null() {
        return Ok(None);
    }
    if !ptr.is_aligned() {
        return Err(FfiError::invalid(format!("`{name}` is misaligned")));
    }
    if len
        .checked_mul(size_of::<T>())
        .is_none_or(|b| b > isize::MAX as usize)
    {
        return Err(FfiError::invalid(format!(
            "`{name}`: length {len} is too large"
        )));
    }
    // SAFETY: non-NULL, aligned, size in range; the caller promises `len` writable elements.
    Ok(Some(unsafe { std::slice::from_raw_parts_mut(ptr, len) }))
}

/// A NUL-terminated UTF-8 string argument.
pub(crate) fn in_str<'a>(ptr: *const c_char, name: &'static str) -> FfiResult<&'a str> {
    if ptr.is_null() {
        return Err(FfiError::Null(name));
    }
    // SAFETY: the caller promises a NUL-terminated string.
    unsafe { CStr::from_ptr(ptr) }
        .to_str()
        .map_err(|e| FfiError::invalid(format!("`{name}` is not valid UTF-8: {e}")))
}

/// A 0/1 flag field of a C struct.
pub(crate) fn flag(v: u8, name: &str) -> FfiResult<bool> {
    match v {
        0 => Ok(false),
        1 => Ok(true),
        _ => Err(FfiError::invalid(format!(
            "`{name}` must be 0 or 1, found {v}"
        ))),
    }
}

/// A C struct whose first field is its size in bytes (`uint32_t size`).
///
/// # Safety
/// Implementors are `#[repr(C)]`, start with a `u32` size field, and are valid for any bytes.
pub(crate) unsafe trait SizedStruct {
    /// The C name, for messages.
    const NAME: &'static str;
}

/// Reads the `size` field of a sized struct and checks that it is this library's size.
///
/// Version 1 of every struct: the size must be exactly `sizeof` in this library; when fields are
/// appended, older sizes will be accepted and the missing fields take their defaults.
fn checked_size<T: SizedStruct>(size: u32) -> FfiResult<()> {
    if size as usize != size_of::<T>() {
        return Err(FfiError::new(
            TT_ERROR_STRUCT_SIZE,
            format!(
                "{}.size is {size}, this library's {} is {} bytes (initialise it with its \
                 default/init function)",
                T::NAME,
                T::NAME,
                size_of::<T>()
            ),
        ));
    }
    Ok(())
}

/// Copies an input options struct after checking its size.
pub(crate) fn read_sized<T: SizedStruct + Copy>(ptr: *const T, name: &'static str) -> FfiResult<T> {
    let size = in_ref(ptr.cast::<u32>(), name)?;
    checked_size::<T>(*size)?;
    // SAFETY: aligned (checked via its first field, and T's alignment is that of u32 or
    // checked below) and of T's size by the caller's `size`.
    let r = in_ref(ptr, name)?;
    Ok(*r)
}

/// An output info struct after checking the size the caller set.
pub(crate) fn write_sized<'a, T: SizedStruct>(
    ptr: *mut T,
    name: &'static str,
) -> FfiResult<&'a mut T> {
    let size = in_ref(ptr.cast_const().cast::<u32>(), name)?;
    checked_size::<T>(*size)?;
    out_ptr(ptr, name)
}

/// Copies `s` into a caller buffer with the string convention of the API: `*out_len` (if not
/// NULL) gets the length without the NUL; `buf` NULL with `buf_len` 0 is a size query; a buffer
/// shorter than `len + 1` gets a NUL-terminated prefix and `TT_ERROR_BUFFER_TOO_SMALL`.
pub(crate) fn write_string(
    s: &str,
    buf: *mut c_char,
    buf_len: usize,
    out_len: *mut usize,
    name: &'static str,
) -> FfiResult {
    if buf.is_null() && buf_len != 0 {
        return Err(FfiError::Null(name));
    }
    if !out_len.is_null() {
        *out_ptr(out_len, "out_len")? = s.len();
    }
    copy_c_string(s, buf, buf_len);
    if !buf.is_null() && buf_len < s.len() + 1 {
        return Err(FfiError::new(
            TT_ERROR_BUFFER_TOO_SMALL,
            format!("`{name}` holds {buf_len} bytes, {} are needed", s.len() + 1),
        ));
    }
    Ok(())
}
