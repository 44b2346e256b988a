//! Loaded models: the BFM and task encoders (immutable, shared between threads).

use std::ffi::c_char;
use std::sync::Arc;

use tasktokens_runtime::config::TokenKind;
use tasktokens_runtime::controller::{LoadedBfm, LoadedTaskEncoder};
use tasktokens_runtime::{BfmFile, TaskEncoderFile};

use crate::args::{
    in_slice, in_str, out_ptr, out_slice_opt, write_sized, write_string, SizedStruct,
};
use crate::error::{
    guard, tt_status, FfiError, FfiResult, TT_ERROR_BUFFER_TOO_SMALL, TT_ERROR_NOT_PRESENT,
};
use crate::handle::{arc_free, arc_into_raw, arc_ref, Castable, OwnershipArc};

/// A loaded behavior foundation model: immutable, reference-counted, safe to use from many
/// threads at once.
#[allow(non_camel_case_types)]
pub struct tt_bfm {
    _private: [u8; 0],
}

impl Castable for tt_bfm {
    type Ownership = OwnershipArc;
    type RustType = LoadedBfm;
}

/// A loaded task encoder (one task), checked against the BFM it was loaded for: immutable,
/// reference-counted, safe to use from many threads at once.
#[allow(non_camel_case_types)]
pub struct tt_task_encoder {
    _private: [u8; 0],
}

impl Castable for tt_task_encoder {
    type Ownership = OwnershipArc;
    type RustType = LoadedTaskEncoder;
}

/// Sizes of a BFM, filled by `tt_bfm_get_info`.
#[allow(non_camel_case_types)]
#[repr(C)]
#[derive(Clone, Copy, Debug, Default)]
pub struct tt_bfm_info {
    /// Set by the caller to `sizeof(tt_bfm_info)` before the call.
    pub size: u32,
    /// Values per action (the character's degrees of freedom): the row width of every step
    /// output.
    pub action_size: u32,
    /// Bodies of the skeleton: the length of every body-state array.
    pub body_count: u32,
    /// Size of the self observation the model computes from the body states.
    pub self_obs_size: u32,
    /// Most targets a joint-conditioning prompt can hold (0: the model takes no prompt).
    pub max_prompt_targets: u32,
    /// Bodies a prompt target can constrain (see `tt_bfm_conditioning_body`).
    pub conditioning_body_count: u32,
    /// Length of a text embedding (0: the model takes no text).
    pub text_size: u32,
    /// Past frames the history holds (at the control rate).
    pub history_frames: u32,
    /// Width of a token; a task encoder must output this.
    pub d_model: u32,
    /// 1 when the model has a task-token slot (can take task encoders), else 0.
    pub has_task_slot: u32,
    /// Control period the model was trained at (s), e.g. 1/30.
    pub control_dt: f32,
    /// Standard deviation of sampled actions around the means.
    pub action_sigma: f32,
}

// SAFETY: repr(C), starts with `size: u32`, plain integers and floats only.
unsafe impl SizedStruct for tt_bfm_info {
    const NAME: &'static str = "tt_bfm_info";
}

/// Sizes of a task encoder, filled by `tt_task_encoder_get_info`.
#[allow(non_camel_case_types)]
#[repr(C)]
#[derive(Clone, Copy, Debug, Default)]
pub struct tt_task_encoder_info {
    /// Set by the caller to `sizeof(tt_task_encoder_info)` before the call.
    pub size: u32,
    /// Length of the task observation a character with this task supplies each step.
    pub obs_size: u32,
    /// Length of the encoder's input: the task observation followed by the current-pose values
    /// the library appends from the body states (6 root and head coordinates for the paper's
    /// encoders; the file's `pose_input`, docs/FORMAT.md).
    pub input_size: u32,
}

// SAFETY: repr(C), starts with `size: u32`, plain integers only.
unsafe impl SizedStruct for tt_task_encoder_info {
    const NAME: &'static str = "tt_task_encoder_info";
}

fn as_u32(v: usize) -> u32 {
    u32::try_from(v).unwrap_or(u32::MAX)
}

/// Checks the out pointer, sets it to NULL, runs `load` and publishes its result.
fn publish<C: Castable<Ownership = OwnershipArc>>(
    out: *mut *const C,
    name: &'static str,
    load: impl FnOnce() -> FfiResult<Arc<C::RustType>>,
) -> FfiResult {
    let out = out_ptr(out, name)?;
    *out = std::ptr::null();
    *out = arc_into_raw(load()?);
    Ok(())
}

/// --------------------------------------------------------------------------------------------
/// Loading the BFM
/// --------------------------------------------------------------------------------------------
///
/// Loads a BFM file (UTF-8 `path`) and builds its model.
///
/// On success `*out_bfm` holds a new reference that the caller releases with `tt_bfm_free`; on
/// failure it is set to NULL. The library keeps no pointer to `path`.
/// Thread-safety: may be called from any thread.
///
/// # Safety
/// `path` is NULL or a NUL-terminated string; `out_bfm` is NULL or writable.
#[no_mangle]
pub unsafe extern "C" fn tt_bfm_load_file(
    path: *const c_char,
    out_bfm: *mut *const tt_bfm,
) -> tt_status {
    guard("tt_bfm_load_file", || {
        publish(out_bfm, "out_bfm", || {
            let path = in_str(path, "path")?;
            Ok(LoadedBfm::new(BfmFile::load(path)?)?)
        })
    })
}

/// Loads a BFM from `len` bytes of a file's contents in memory (e.g. from the engine's asset
/// system).
///
/// The bytes are copied: the caller may free `data` when the call returns. Ownership of
/// `*out_bfm` as for `tt_bfm_load_file`.
/// Thread-safety: may be called from any thread.
///
/// # Safety
/// `data` is NULL or holds `len` readable bytes; `out_bfm` is NULL or writable.
#[no_mangle]
pub unsafe extern "C" fn tt_bfm_load_memory(
    data: *const u8,
    len: usize,
    out_bfm: *mut *const tt_bfm,
) -> tt_status {
    guard("tt_bfm_load_memory", || {
        publish(out_bfm, "out_bfm", || {
            if data.is_null() {
                return Err(FfiError::Null("data"));
            }
            let bytes = in_slice(data, len, "data")?;
            Ok(LoadedBfm::new(BfmFile::from_bytes(bytes)?)?)
        })
    })
}

/// Releases the caller's reference to a BFM; NULL is a no-op.
///
/// Sessions and task encoders made from the BFM hold their own references, so it may be released
/// while they are still in use; the model is freed with the last reference.
/// Thread-safety: may be called from any thread, but not while another call uses this same
/// reference.
///
/// # Safety
/// `bfm` is NULL or came from `tt_bfm_load_*` and is not used after this call.
#[no_mangle]
pub unsafe extern "C" fn tt_bfm_free(bfm: *const tt_bfm) {
    crate::error::guard_value((), || unsafe { arc_free(bfm) })
}

/// --------------------------------------------------------------------------------------------
/// Querying the BFM
/// --------------------------------------------------------------------------------------------
///
/// Fills `*out_info` with the BFM's sizes. The caller sets `out_info->size` to
/// `sizeof(tt_bfm_info)` first; on failure `*out_info` is unchanged.
/// Thread-safety: any thread, concurrently with any other call on the BFM.
///
/// # Safety
/// `bfm` is NULL or a live BFM; `out_info` is NULL or writable.
#[no_mangle]
pub unsafe extern "C" fn tt_bfm_get_info(
    bfm: *const tt_bfm,
    out_info: *mut tt_bfm_info,
) -> tt_status {
    guard("tt_bfm_get_info", || {
        let bfm = unsafe { arc_ref(bfm, "bfm") }?;
        let out = write_sized(out_info, "out_info")?;
        let c = &bfm.file().config;
        let size = |k: TokenKind| c.token(k).map_or(0, |t| t.input_size);
        *out = tt_bfm_info {
            size: out.size,
            action_size: as_u32(c.action_size),
            body_count: as_u32(c.skeleton.num_bodies()),
            self_obs_size: as_u32(c.self_obs_size()),
            max_prompt_targets: as_u32(c.token(TokenKind::TargetPose).map_or(0, |t| t.count)),
            conditioning_body_count: as_u32(c.skeleton.conditioning_bodies.len()),
            text_size: as_u32(size(TokenKind::Text)),
            history_frames: as_u32(c.history_frames),
            d_model: as_u32(c.transformer.d_model),
            has_task_slot: u32::from(c.token(TokenKind::Task).is_some()),
            control_dt: c.control_dt,
            action_sigma: c.action_log_sigma.exp(),
        };
        Ok(())
    })
}

/// Copies the name of the matrix kernel this BFM runs on this CPU into `buf`, following the
/// string convention below: `avx512`, `avx2` (AVX2 + FMA + F16C), `neon` or `portable`. The
/// kernel is chosen from the CPU's features when the BFM is loaded; every kernel computes the
/// same actions, bit for bit, at different speeds.
/// Thread-safety: any thread, concurrently with any other call on the BFM.
///
/// # Safety
/// `bfm` is NULL or a live BFM; `buf` is NULL or holds `buf_len` writable bytes; `out_len` is
/// NULL or writable.
#[no_mangle]
pub unsafe extern "C" fn tt_bfm_kernel_name(
    bfm: *const tt_bfm,
    buf: *mut c_char,
    buf_len: usize,
    out_len: *mut usize,
) -> tt_status {
    guard("tt_bfm_kernel_name", || {
        let bfm = unsafe { arc_ref(bfm, "bfm") }?;
        write_string(bfm.kernel().name(), buf, buf_len, out_len, "buf")
    })
}

/// Copies the name of body `body` (skeleton order) into `buf` as a NUL-terminated UTF-8 string.
///
/// String convention (all `*_name` and `*_hash` queries): `*out_len` (may be NULL) receives the
/// length without the NUL; `buf` NULL with `buf_len` 0 is a size query that succeeds; a shorter
/// buffer receives a NUL-terminated prefix and the call returns `TT_ERROR_BUFFER_TOO_SMALL`.
/// Thread-safety: any thread, concurrently with any other call on the BFM.
///
/// # Safety
/// `bfm` is NULL or a live BFM; `buf` is NULL or holds `buf_len` writable bytes; `out_len` is
/// NULL or writable.
#[no_mangle]
pub unsafe extern "C" fn tt_bfm_body_name(
    bfm: *const tt_bfm,
    body: u32,
    buf: *mut c_char,
    buf_len: usize,
    out_len: *mut usize,
) -> tt_status {
    guard("tt_bfm_body_name", || {
        let bfm = unsafe { arc_ref(bfm, "bfm") }?;
        let bodies = &bfm.file().config.skeleton.bodies;
        let b = bodies.get(body as usize).ok_or_else(|| {
            FfiError::range(format!("body {body} (the skeleton has {})", bodies.len()))
        })?;
        write_string(&b.name, buf, buf_len, out_len, "buf")
    })
}

/// Looks up a body by name: `*out_body` receives its skeleton index. An unknown name returns
/// `TT_ERROR_OUT_OF_RANGE` and leaves `*out_body` unchanged.
/// Thread-safety: any thread, concurrently with any other call on the BFM.
///
/// # Safety
/// `bfm` is NULL or a live BFM; `name` is NULL or NUL-terminated; `out_body` is NULL or
/// writable.
#[no_mangle]
pub unsafe extern "C" fn tt_bfm_body_index(
    bfm: *const tt_bfm,
    name: *const c_char,
    out_body: *mut u32,
) -> tt_status {
    guard("tt_bfm_body_index", || {
        let bfm = unsafe { arc_ref(bfm, "bfm") }?;
        let name = in_str(name, "name")?;
        let out = out_ptr(out_body, "out_body")?;
        let i = bfm
            .file()
            .config
            .skeleton
            .body_index(name)
            .ok_or_else(|| FfiError::range(format!("no body named {name:?}")))?;
        *out = as_u32(i);
        Ok(())
    })
}

/// `*out_body` receives the skeleton index of the `k`-th conditioning body (the bodies a prompt
/// target may constrain, `k < conditioning_body_count`).
/// Thread-safety: any thread, concurrently with any other call on the BFM.
///
/// # Safety
/// `bfm` is NULL or a live BFM; `out_body` is NULL or writable.
#[no_mangle]
pub unsafe extern "C" fn tt_bfm_conditioning_body(
    bfm: *const tt_bfm,
    k: u32,
    out_body: *mut u32,
) -> tt_status {
    guard("tt_bfm_conditioning_body", || {
        let bfm = unsafe { arc_ref(bfm, "bfm") }?;
        let out = out_ptr(out_body, "out_body")?;
        let s = &bfm.file().config.skeleton;
        let name = s.conditioning_bodies.get(k as usize).ok_or_else(|| {
            FfiError::range(format!(
                "conditioning body {k} (the model has {})",
                s.conditioning_bodies.len()
            ))
        })?;
        *out = as_u32(s.body_index(name).expect("validated on load"));
        Ok(())
    })
}

/// Copies the BFM's content hash (64 lowercase hex characters; task encoders record the hash of
/// the BFM they were trained for) into `buf`; string convention as for `tt_bfm_body_name`.
/// Thread-safety: any thread, concurrently with any other call on the BFM.
///
/// # Safety
/// As for `tt_bfm_body_name`.
#[no_mangle]
pub unsafe extern "C" fn tt_bfm_content_hash(
    bfm: *const tt_bfm,
    buf: *mut c_char,
    buf_len: usize,
    out_len: *mut usize,
) -> tt_status {
    guard("tt_bfm_content_hash", || {
        let bfm = unsafe { arc_ref(bfm, "bfm") }?;
        write_string(bfm.file().content_hash(), buf, buf_len, out_len, "buf")
    })
}

/// The pose to place a character in before `tt_session_add_character` (and on a reset): the
/// pose the BFM was trained to start from. A BFM distilled from motion capture has seen people
/// stand, never the character file's rest pose (a T-pose for the SMPL humanoid), and may fall
/// from it.
///
/// `joint_angles` receives `action_size` angles in radians, in action order (`len`, its length
/// in floats, at least `action_size`, else `TT_ERROR_BUFFER_TOO_SMALL`): the PD targets that
/// hold the pose and the hinge positions that make it; a body with hinges x, y, z takes the
/// rotation `Rx(a0) Ry(a1) Rz(a2)`, as a ball joint. `*out_pelvis_height` receives the height
/// of the pelvis (the root body's origin) above the ground in metres, the pelvis upright as in
/// the character file, its heading the caller's. A file without a standing pose returns
/// `TT_ERROR_NOT_PRESENT`: use the character file's rest pose. On failure nothing is written.
/// Thread-safety: any thread, concurrently with any other call on the BFM.
///
/// # Safety
/// `bfm` is NULL or a live BFM; `joint_angles` is NULL or holds `len` writable floats;
/// `out_pelvis_height` is NULL or writable.
#[no_mangle]
pub unsafe extern "C" fn tt_bfm_standing_pose(
    bfm: *const tt_bfm,
    joint_angles: *mut f32,
    len: u32,
    out_pelvis_height: *mut f32,
) -> tt_status {
    guard("tt_bfm_standing_pose", || {
        let bfm = unsafe { arc_ref(bfm, "bfm") }?;
        let angles = out_slice_opt(joint_angles, len as usize, "joint_angles")?
            .ok_or(FfiError::Null("joint_angles"))?;
        let height = out_ptr(out_pelvis_height, "out_pelvis_height")?;
        let pose = bfm.file().standing_pose().ok_or_else(|| {
            FfiError::new(
                TT_ERROR_NOT_PRESENT,
                "the BFM file carries no standing pose: start from the character file's rest pose",
            )
        })?;
        let n = pose.joint_angles.len();
        if angles.len() < n {
            return Err(FfiError::new(
                TT_ERROR_BUFFER_TOO_SMALL,
                format!("`len` is {len}, the pose has action_size = {n} angles"),
            ));
        }
        angles[..n].copy_from_slice(&pose.joint_angles);
        *height = pose.pelvis_height;
        Ok(())
    })
}

/// --------------------------------------------------------------------------------------------
/// Task encoders
/// --------------------------------------------------------------------------------------------
///
/// Loads a task-encoder file (UTF-8 `path`) for `bfm`, checking that it was trained for this BFM
/// (content hash, token width, input size).
///
/// On success `*out_encoder` holds a new reference that the caller releases with
/// `tt_task_encoder_free`; on failure it is set to NULL (`TT_ERROR_INCOMPATIBLE` for an encoder
/// of another BFM, `TT_ERROR_INVALID_FILE` for a corrupt or inconsistent file). The encoder does
/// not refer to `bfm`: either may be released first.
/// Thread-safety: may be called from any thread.
///
/// # Safety
/// `bfm` is NULL or a live BFM; `path` is NULL or NUL-terminated; `out_encoder` is NULL or
/// writable.
#[no_mangle]
pub unsafe extern "C" fn tt_task_encoder_load_file(
    bfm: *const tt_bfm,
    path: *const c_char,
    out_encoder: *mut *const tt_task_encoder,
) -> tt_status {
    guard("tt_task_encoder_load_file", || {
        publish(out_encoder, "out_encoder", || {
            let bfm = unsafe { arc_ref(bfm, "bfm") }?;
            let path = in_str(path, "path")?;
            Ok(LoadedTaskEncoder::new(bfm, TaskEncoderFile::load(path)?)?)
        })
    })
}

/// Loads a task encoder for `bfm` from `len` bytes in memory (copied: the caller may free `data`
/// when the call returns). Otherwise as `tt_task_encoder_load_file`.
///
/// # Safety
/// `bfm` is NULL or a live BFM; `data` is NULL or holds `len` readable bytes; `out_encoder` is
/// NULL or writable.
#[no_mangle]
pub unsafe extern "C" fn tt_task_encoder_load_memory(
    bfm: *const tt_bfm,
    data: *const u8,
    len: usize,
    out_encoder: *mut *const tt_task_encoder,
) -> tt_status {
    guard("tt_task_encoder_load_memory", || {
        publish(out_encoder, "out_encoder", || {
            let bfm = unsafe { arc_ref(bfm, "bfm") }?;
            if data.is_null() {
                return Err(FfiError::Null("data"));
            }
            let bytes = in_slice(data, len, "data")?;
            Ok(LoadedTaskEncoder::new(
                bfm,
                TaskEncoderFile::from_bytes(bytes)?,
            )?)
        })
    })
}

/// Releases the caller's reference to a task encoder; NULL is a no-op. Sessions that added the
/// encoder hold their own reference.
/// Thread-safety: any thread, but not while another call uses this same reference.
///
/// # Safety
/// `encoder` is NULL or came from `tt_task_encoder_load_*` and is not used after this call.
#[no_mangle]
pub unsafe extern "C" fn tt_task_encoder_free(encoder: *const tt_task_encoder) {
    crate::error::guard_value((), || unsafe { arc_free(encoder) })
}

/// Fills `*out_info` with the encoder's sizes; the caller sets `out_info->size` to
/// `sizeof(tt_task_encoder_info)` first. On failure `*out_info` is unchanged.
/// Thread-safety: any thread, concurrently with any other call on the encoder.
///
/// # Safety
/// `encoder` is NULL or a live encoder; `out_info` is NULL or writable.
#[no_mangle]
pub unsafe extern "C" fn tt_task_encoder_get_info(
    encoder: *const tt_task_encoder,
    out_info: *mut tt_task_encoder_info,
) -> tt_status {
    guard("tt_task_encoder_get_info", || {
        let enc = unsafe { arc_ref(encoder, "encoder") }?;
        let out = write_sized(out_info, "out_info")?;
        out.obs_size = as_u32(enc.obs_size());
        out.input_size = as_u32(enc.file().config.input_size);
        Ok(())
    })
}

/// Copies the encoder's task name (e.g. `"direction"`) into `buf`; string convention as for
/// `tt_bfm_body_name`.
/// Thread-safety: any thread, concurrently with any other call on the encoder.
///
/// # Safety
/// `encoder` is NULL or a live encoder; `buf` is NULL or holds `buf_len` writable bytes;
/// `out_len` is NULL or writable.
#[no_mangle]
pub unsafe extern "C" fn tt_task_encoder_name(
    encoder: *const tt_task_encoder,
    buf: *mut c_char,
    buf_len: usize,
    out_len: *mut usize,
) -> tt_status {
    guard("tt_task_encoder_name", || {
        let enc = unsafe { arc_ref(encoder, "encoder") }?;
        write_string(enc.task(), buf, buf_len, out_len, "buf")
    })
}
