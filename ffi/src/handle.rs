//! Ownership of the opaque C types, stated once per type (the rustls-ffi pattern).
//!
//! Every opaque C type implements [`Castable`], naming the Rust type behind the pointer and how the
//! C side holds it: [`OwnershipArc`] (`Arc::into_raw`, shared and immutable: the BFM and task
//! encoders) or [`OwnershipBox`] (`Box::into_raw`, exclusively owned and mutable: sessions). The
//! helpers below only accept a pointer whose type has the matching ownership, so the compiler
//! checks that, say, a session is never released as an `Arc`.

use std::sync::Arc;

use crate::error::FfiError;

/// Marker: the C pointer came from `Arc::into_raw` and is released with `Arc::from_raw`.
pub(crate) struct OwnershipArc;
/// Marker: the C pointer came from `Box::into_raw` and is released with `Box::from_raw`.
pub(crate) struct OwnershipBox;

/// An opaque C type standing for a Rust type held with a given ownership.
pub(crate) trait Castable {
    /// [`OwnershipArc`] or [`OwnershipBox`].
    type Ownership;
    /// The Rust type behind the pointer.
    type RustType;
}

/// Hands an `Arc` to C.
pub(crate) fn arc_into_raw<C>(value: Arc<C::RustType>) -> *const C
where
    C: Castable<Ownership = OwnershipArc>,
{
    Arc::into_raw(value).cast()
}

/// Borrows the value behind an `Arc` pointer for the duration of a call.
///
/// # Safety
/// `ptr` is NULL or came from [`arc_into_raw`] for `C` and has not been released.
pub(crate) unsafe fn arc_ref<'a, C>(
    ptr: *const C,
    name: &'static str,
) -> Result<&'a C::RustType, FfiError>
where
    C: Castable<Ownership = OwnershipArc>,
{
    // SAFETY: by the contract above the pointer is NULL or a live `Arc`'s data pointer.
    unsafe { ptr.cast::<C::RustType>().as_ref() }.ok_or(FfiError::Null(name))
}

/// A new strong reference to the value behind an `Arc` pointer.
///
/// # Safety
/// As for [`arc_ref`].
pub(crate) unsafe fn arc_clone<C>(
    ptr: *const C,
    name: &'static str,
) -> Result<Arc<C::RustType>, FfiError>
where
    C: Castable<Ownership = OwnershipArc>,
{
    if ptr.is_null() {
        return Err(FfiError::Null(name));
    }
    let ptr = ptr.cast::<C::RustType>();
    // SAFETY: `ptr` came from `Arc::into_raw` and is live, so its strong count is at least 1.
    unsafe {
        Arc::increment_strong_count(ptr);
        Ok(Arc::from_raw(ptr))
    }
}

/// Releases the C side's reference; NULL is a no-op.
///
/// # Safety
/// As for [`arc_ref`]; the pointer is not used again.
pub(crate) unsafe fn arc_free<C>(ptr: *const C)
where
    C: Castable<Ownership = OwnershipArc>,
{
    if !ptr.is_null() {
        // SAFETY: the pointer came from `Arc::into_raw` and this is the C side's one release.
        drop(unsafe { Arc::from_raw(ptr.cast::<C::RustType>()) });
    }
}

/// Hands a `Box` to C.
pub(crate) fn box_into_raw<C>(value: C::RustType) -> *mut C
where
    C: Castable<Ownership = OwnershipBox>,
{
    Box::into_raw(Box::new(value)).cast()
}

/// Borrows the value behind a `Box` pointer mutably for the duration of a call.
///
/// # Safety
/// `ptr` is NULL or came from [`box_into_raw`] for `C`, has not been released, and no other call
/// uses it at the same time (the documented one-thread-at-a-time rule of sessions).
pub(crate) unsafe fn box_mut<'a, C>(
    ptr: *mut C,
    name: &'static str,
) -> Result<&'a mut C::RustType, FfiError>
where
    C: Castable<Ownership = OwnershipBox>,
{
    // SAFETY: by the contract above.
    unsafe { ptr.cast::<C::RustType>().as_mut() }.ok_or(FfiError::Null(name))
}

/// Borrows the value behind a `Box` pointer immutably.
///
/// # Safety
/// As for [`box_mut`].
pub(crate) unsafe fn box_ref<'a, C>(
    ptr: *const C,
    name: &'static str,
) -> Result<&'a C::RustType, FfiError>
where
    C: Castable<Ownership = OwnershipBox>,
{
    // SAFETY: by the contract of `box_mut`.
    unsafe { ptr.cast::<C::RustType>().as_ref() }.ok_or(FfiError::Null(name))
}

/// Releases a `Box`; NULL is a no-op.
///
/// # Safety
/// As for [`box_mut`]; the pointer is not used again.
pub(crate) unsafe fn box_free<C>(ptr: *mut C)
where
    C: Castable<Ownership = OwnershipBox>,
{
    if !ptr.is_null() {
        // SAFETY: the pointer came from `Box::into_raw` and this is its one release.
        drop(unsafe { Box::from_raw(ptr.cast::<C::RustType>()) });
    }
}

/// The thread-safety the header promises, checked at compile time: the shared objects are
/// `Send + Sync` (used from many threads at once), a session is `Send` (it may move between
/// threads between calls).
const _: () = {
    const fn shared<T: Send + Sync>() {}
    const fn movable<T: Send>() {}
    shared::<<crate::model::tt_bfm as Castable>::RustType>();
    shared::<<crate::model::tt_task_encoder as Castable>::RustType>();
    movable::<<crate::session::tt_session as Castable>::RustType>();
};
