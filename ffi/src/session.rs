//! Sessions: one per worker thread. The C types and argument checks; the staging of inputs and
//! the step itself are the runtime controller's (`Controller::set_input`, `step_fed`).

use std::ffi::c_char;

use tasktokens_runtime::config::TokenKind;
use tasktokens_runtime::controller::{
    check_body_states, pd_targets, CharacterId, Controller, HistoryMasking, Prompt, PromptTarget,
    TaskId,
};
use tasktokens_runtime::observation::{BodyState, JointTarget};

use crate::args::{flag, in_slice, in_str, out_ptr, out_slice_opt, read_sized, SizedStruct};
use crate::error::{
    guard, guard_value, tt_status, FfiError, FfiResult, TT_ERROR_BUFFER_TOO_SMALL,
    TT_ERROR_NON_FINITE_OUTPUT, TT_ERROR_SESSION_FULL,
};
use crate::handle::{arc_clone, box_free, box_into_raw, box_mut, box_ref, Castable, OwnershipBox};
use crate::model::{tt_bfm, tt_task_encoder};

/// World-frame state of one rigid body, as the engine's physics reports it (z up, metres,
/// radians). Same layout as the runtime's `BodyState`.
#[allow(non_camel_case_types)]
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct tt_body_state {
    /// World position (m).
    pub position: [f32; 3],
    /// World rotation as a unit quaternion, stored x, y, z, w.
    pub rotation: [f32; 4],
    /// World linear velocity (m/s).
    pub linear_velocity: [f32; 3],
    /// World angular velocity (rad/s).
    pub angular_velocity: [f32; 3],
}

impl From<&tt_body_state> for BodyState {
    fn from(b: &tt_body_state) -> Self {
        BodyState {
            position: b.position,
            rotation: b.rotation,
            linear_velocity: b.linear_velocity,
            angular_velocity: b.angular_velocity,
        }
    }
}

/// Which actions `tt_session_step` converts to PD targets (an enum: one of `TT_PD_FROM_*`).
#[allow(non_camel_case_types)]
pub type tt_pd_source = i32;
/// PD targets from the action means (deterministic control; the default).
pub const TT_PD_FROM_MEANS: tt_pd_source = 0;
/// PD targets from the sampled actions (stochastic control, as in training).
pub const TT_PD_FROM_SAMPLED: tt_pd_source = 1;

/// Which of a character's history tokens the model sees (an enum: one of `TT_HISTORY_*`).
#[allow(non_camel_case_types)]
pub type tt_history_masking = i32;
/// Every history token is visible, also right after a reset when the past frames are copies of
/// the reset pose (as Task Tokens' environments; the default).
pub const TT_HISTORY_SHOW_ALL: tt_history_masking = 0;
/// A history token is hidden until the frame it reads (`1 + stride * i` steps ago) was fed after
/// the character's last reset (as MaskedMimic's environments).
pub const TT_HISTORY_MASK_INVALID: tt_history_masking = 1;

/// The `task` argument of `tt_session_set_task` that clears a character's task.
pub const TT_NO_TASK: i32 = -1;
/// The largest `max_characters` a session accepts.
pub const TT_MAX_CHARACTERS: u32 = 4096;

/// Options of `tt_session_create`; initialise with `tt_session_default_options()`.
#[allow(non_camel_case_types)]
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct tt_session_options {
    /// `sizeof(tt_session_options)`, set by `tt_session_default_options()`.
    pub size: u32,
    /// Character slots of the session, 1 to `TT_MAX_CHARACTERS` (default 16). Slots are numbered
    /// `0 .. max_characters - 1`; step outputs have one row per slot.
    pub max_characters: u32,
}

// SAFETY: repr(C), starts with `size: u32`, plain integers only.
unsafe impl SizedStruct for tt_session_options {
    const NAME: &'static str = "tt_session_options";
}

/// Options of `tt_session_step`; initialise with `tt_step_default_options()`.
#[allow(non_camel_case_types)]
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct tt_step_options {
    /// `sizeof(tt_step_options)`, set by `tt_step_default_options()`.
    pub size: u32,
    /// Which actions become PD targets: `TT_PD_FROM_MEANS` (default) or `TT_PD_FROM_SAMPLED`.
    pub pd_source: tt_pd_source,
    /// 1: characters without input this frame are skipped (their output rows are untouched and
    /// their history does not advance); 0 (default): they make the step fail with
    /// `TT_ERROR_MISSING_INPUT`.
    pub skip_unfed: u8,
}

// SAFETY: repr(C), starts with `size: u32`, plain integers only.
unsafe impl SizedStruct for tt_step_options {
    const NAME: &'static str = "tt_step_options";
}

/// One body constraint of a prompt target.
#[allow(non_camel_case_types)]
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct tt_joint_target {
    /// Skeleton index of the body, or -1 to name it with `body_name`. It must be one of the
    /// model's conditioning bodies (`tt_bfm_conditioning_body`), at most once per target.
    pub body: i32,
    /// NUL-terminated UTF-8 body name, read only when `body` is -1 (not kept after the call).
    pub body_name: *const c_char,
    /// Target world position (m), read when `has_position` is 1.
    pub position: [f32; 3],
    /// Target world rotation (x, y, z, w; normalised by the library), read when `has_rotation`
    /// is 1.
    pub rotation: [f32; 4],
    /// 1: the position is constrained; 0: masked.
    pub has_position: u8,
    /// 1: the rotation is constrained; 0: masked.
    pub has_rotation: u8,
}

/// One future pose of a joint-conditioning prompt. A target that constrains nothing is masked.
#[allow(non_camel_case_types)]
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct tt_pose_target {
    /// Seconds from now until the pose should be reached.
    pub time_offset: f32,
    /// Target root yaw about world z (rad), read when `has_root_heading` is 1.
    pub root_heading: f32,
    /// Target root velocity in the world xy plane (m/s), read when `has_root_velocity` is 1.
    pub root_velocity: [f32; 2],
    /// `body_count` body constraints (may be NULL when `body_count` is 0).
    pub bodies: *const tt_joint_target,
    /// Number of entries in `bodies`.
    pub body_count: u32,
    /// 1: the root heading is constrained; 0: masked.
    pub has_root_heading: u8,
    /// 1: the root velocity is constrained; 0: masked.
    pub has_root_velocity: u8,
}

/// A session: character slots over a shared BFM, with their task, prompt, history and random
/// stream, and all scratch memory of a step. Owned by the caller; used by one thread at a time.
#[allow(non_camel_case_types)]
pub struct tt_session {
    _private: [u8; 0],
}

impl Castable for tt_session {
    type Ownership = OwnershipBox;
    type RustType = Session;
}

/// The Rust side of a `tt_session`: a controller (which stages each character's input and
/// steps the fed ones, as `Controller::set_input` / `step_fed`) and what the C layer adds, the
/// slot bookkeeping and the row buffers of a step.
pub(crate) struct Session {
    controller: Controller,
    capacity: usize,
    body_count: usize,
    action_size: usize,
    /// Which slots hold a character.
    live: Vec<bool>,
    live_count: usize,
    /// Observation size of each task added to the session, by task index.
    task_obs_sizes: Vec<usize>,
    /// A step's outputs, one row per slot, copied to the caller's buffers once all is checked.
    means: Vec<f32>,
    sampled: Vec<f32>,
    pose: Vec<BodyState>,
    /// The slot whose input or state made the last step fail (`tt_session_failed_character`).
    failed: Option<usize>,
}

/// `len` zeros, reserved fallibly (`TT_ERROR_OUT_OF_MEMORY` naming `what`).
fn zeroed(len: usize, what: &str) -> FfiResult<Vec<f32>> {
    let mut v = Vec::new();
    v.try_reserve_exact(len).map_err(|_| {
        FfiError::new(
            crate::error::TT_ERROR_OUT_OF_MEMORY,
            format!("{what}: {len} values cannot be reserved"),
        )
    })?;
    v.resize(len, 0.0);
    Ok(v)
}

impl Session {
    fn new(controller: Controller, capacity: usize) -> FfiResult<Self> {
        let c = controller.bfm().config.clone();
        let n = c.skeleton.num_bodies();
        let a = c.action_size;
        Ok(Session {
            controller,
            capacity,
            body_count: n,
            action_size: a,
            live: vec![false; capacity],
            live_count: 0,
            task_obs_sizes: Vec::new(),
            means: zeroed(capacity * a, "step output buffer")?,
            sampled: zeroed(capacity * a, "step output buffer")?,
            pose: Vec::with_capacity(n),
            failed: None,
        })
    }

    /// The slot index of a live character.
    fn slot(&self, character: u32) -> FfiResult<usize> {
        let i = character as usize;
        match self.live.get(i) {
            Some(true) => Ok(i),
            Some(_) => Err(FfiError::range(format!(
                "character slot {character} is empty"
            ))),
            None => Err(FfiError::range(format!(
                "character slot {character} (the session has {} slots)",
                self.capacity
            ))),
        }
    }

    /// Checks a body-state array (its count before it is read) and copies it into `self.pose`.
    fn read_pose(&mut self, bodies: *const tt_body_state, count: u32) -> FfiResult {
        if count as usize != self.body_count {
            return Err(FfiError::invalid(format!(
                "`body_count` is {count}, the skeleton has {} bodies",
                self.body_count
            )));
        }
        let bodies = in_slice(bodies, count as usize, "bodies")?;
        self.pose.clear();
        self.pose.extend(bodies.iter().map(BodyState::from));
        check_body_states(&self.pose)?;
        Ok(())
    }

    fn task_index(&self, task: i32) -> FfiResult<Option<TaskId>> {
        match task {
            TT_NO_TASK => Ok(None),
            t if t >= 0 && (t as usize) < self.task_obs_sizes.len() => Ok(Some(TaskId(t as usize))),
            t => Err(FfiError::range(format!(
                "task {t} (the session has {} tasks; TT_NO_TASK is -1)",
                self.task_obs_sizes.len()
            ))),
        }
    }

    /// A caller's target as the runtime's (`Controller::set_prompt` checks the rest).
    fn prompt_target(&self, t: &tt_pose_target) -> FfiResult<PromptTarget> {
        let c = &self.controller.bfm().config;
        let most = c.skeleton.conditioning_bodies.len();
        if t.body_count as usize > most {
            // Checked before `bodies` is read: each conditioning body appears at most once.
            return Err(FfiError::invalid(format!(
                "targets[].body_count is {}, a target constrains at most the {most} \
                 conditioning bodies",
                t.body_count
            )));
        }
        let joints = in_slice(t.bodies, t.body_count as usize, "targets[].bodies")?;
        let mut bodies = Vec::with_capacity(joints.len());
        for j in joints {
            let body = if j.body >= 0 {
                let b = j.body as usize;
                if b >= self.body_count {
                    return Err(FfiError::range(format!(
                        "target body {b} (the skeleton has {})",
                        self.body_count
                    )));
                }
                b
            } else if j.body == -1 {
                let name = in_str(j.body_name, "targets[].bodies[].body_name")?;
                c.skeleton
                    .body_index(name)
                    .ok_or_else(|| FfiError::range(format!("no body named {name:?}")))?
            } else {
                return Err(FfiError::range(format!(
                    "target body {} (an index, or -1 to use body_name)",
                    j.body
                )));
            };
            bodies.push(JointTarget {
                body,
                position: flag(j.has_position, "has_position")?.then_some(j.position),
                rotation: flag(j.has_rotation, "has_rotation")?.then_some(j.rotation),
            });
        }
        let target = PromptTarget {
            time_offset: t.time_offset,
            bodies,
            root_heading: flag(t.has_root_heading, "has_root_heading")?.then_some(t.root_heading),
            root_velocity: flag(t.has_root_velocity, "has_root_velocity")?
                .then_some(t.root_velocity),
        };
        Ok(target)
    }

    /// One step (see `tt_session_step`); records the slot of a character that makes it fail.
    fn step(
        &mut self,
        opts: &tt_step_options,
        means: &mut [f32],
        mut pd: Option<&mut [f32]>,
        mut sampled: Option<&mut [f32]>,
    ) -> FfiResult {
        let skip_unfed = flag(opts.skip_unfed, "options.skip_unfed")?;
        let pd_from_sampled = match opts.pd_source {
            TT_PD_FROM_MEANS => false,
            TT_PD_FROM_SAMPLED => true,
            v => {
                return Err(FfiError::range(format!(
                    "options.pd_source is {v}, not a TT_PD_FROM_* value"
                )))
            }
        };
        let a = self.action_size;
        let sample = sampled.is_some() || pd_from_sampled;
        let order = match self.controller.step_fed(
            skip_unfed,
            &mut self.means,
            sample.then_some(&mut self.sampled[..]),
        ) {
            Ok(order) => order,
            Err(e) => {
                self.failed = e.character();
                return Err(e.into());
            }
        };
        let from = if pd_from_sampled {
            &self.sampled
        } else {
            &self.means
        };
        if pd.is_some() {
            // Checked before anything is written: a non-finite action never reaches the caller's
            // PD targets.
            for id in order {
                let row = &from[id.0 * a..(id.0 + 1) * a];
                if let Some(k) = row.iter().position(|v| !v.is_finite()) {
                    self.failed = Some(id.0);
                    return Err(FfiError::new(
                        TT_ERROR_NON_FINITE_OUTPUT,
                        format!(
                            "character {}: the model produced a non-finite sampled action \
                             (degree of freedom {k})",
                            id.0
                        ),
                    ));
                }
            }
        }
        for id in order {
            let r = id.0 * a..(id.0 + 1) * a;
            means[r.clone()].copy_from_slice(&self.means[r.clone()]);
            if let Some(s) = sampled.as_deref_mut() {
                s[r.clone()].copy_from_slice(&self.sampled[r.clone()]);
            }
            if let Some(p) = pd.as_deref_mut() {
                pd_targets(&from[r.clone()], &mut p[r])?;
            }
        }
        Ok(())
    }
}

fn session<'a>(s: *mut tt_session) -> FfiResult<&'a mut Session> {
    // SAFETY: the API's contract: NULL or a live session used by one thread at a time.
    unsafe { box_mut(s, "session") }
}

/// --------------------------------------------------------------------------------------------
/// Sessions
/// --------------------------------------------------------------------------------------------
///
/// The default session options (`size` set, 16 character slots).
/// Thread-safety: any thread.
#[no_mangle]
pub extern "C" fn tt_session_default_options() -> tt_session_options {
    guard_value(
        tt_session_options {
            size: 0,
            max_characters: 0,
        },
        || tt_session_options {
            size: size_of::<tt_session_options>() as u32,
            max_characters: 16,
        },
    )
}

/// Creates a session over `bfm` with `options` (NULL: the defaults).
///
/// The session holds its own reference to the BFM (the caller may release `bfm` at any time) and
/// allocates the step's scratch up front (a slot's input buffers on the slot's first use). The C
/// layer starts no thread (see docs/C_API.md about the runtime's current CPU backend). On success `*out_session` is
/// a session the caller destroys with `tt_session_free`; on failure it is set to NULL.
/// Thread-safety: any thread; one BFM may back any number of sessions on any threads.
///
/// # Safety
/// `bfm` is NULL or a live BFM; `options` is NULL or readable; `out_session` is NULL or writable.
#[no_mangle]
pub unsafe extern "C" fn tt_session_create(
    bfm: *const tt_bfm,
    options: *const tt_session_options,
    out_session: *mut *mut tt_session,
) -> tt_status {
    guard("tt_session_create", || {
        let out = out_ptr(out_session, "out_session")?;
        *out = std::ptr::null_mut();
        let bfm = unsafe { arc_clone(bfm, "bfm") }?;
        let opts = if options.is_null() {
            tt_session_default_options()
        } else {
            read_sized(options, "options")?
        };
        if opts.max_characters == 0 || opts.max_characters > TT_MAX_CHARACTERS {
            return Err(FfiError::range(format!(
                "options.max_characters is {}, it must be 1 to {TT_MAX_CHARACTERS}",
                opts.max_characters
            )));
        }
        let capacity = opts.max_characters as usize;
        let s = Session::new(Controller::with_shared(bfm, capacity), capacity)?;
        *out = box_into_raw(s);
        Ok(())
    })
}

/// Destroys a session and its characters; NULL is a no-op. Task encoders and the BFM stay alive
/// while the caller (or other sessions) hold references.
/// Thread-safety: not while another call uses this session.
///
/// # Safety
/// `session` is NULL or came from `tt_session_create` and is not used after this call.
#[no_mangle]
pub unsafe extern "C" fn tt_session_free(session: *mut tt_session) {
    guard_value((), || unsafe { box_free(session) })
}

/// Makes a task encoder available to the session's characters: `*out_task` receives its task
/// index (0, 1, ... in order of addition; adding the same encoder again returns its index).
///
/// The session holds its own reference to the encoder. The encoder must have been loaded for the
/// session's BFM (`TT_ERROR_INCOMPATIBLE` otherwise). May allocate: add tasks before the game
/// loop. On failure `*out_task` is unchanged.
/// Thread-safety: the session's thread; the encoder may be shared by sessions on other threads.
///
/// # Safety
/// `session` is NULL or a live session; `encoder` is NULL or a live encoder; `out_task` is NULL or
/// writable.
#[no_mangle]
pub unsafe extern "C" fn tt_session_add_task(
    session: *mut tt_session,
    encoder: *const tt_task_encoder,
    out_task: *mut u32,
) -> tt_status {
    guard("tt_session_add_task", || {
        let s = self::session(session)?;
        let enc = unsafe { arc_clone(encoder, "encoder") }?;
        let out = out_ptr(out_task, "out_task")?;
        let obs = enc.obs_size();
        let id = s.controller.add_shared_task(enc)?;
        if id.0 == s.task_obs_sizes.len() {
            s.task_obs_sizes.push(obs);
        }
        *out = id.0 as u32;
        Ok(())
    })
}

/// --------------------------------------------------------------------------------------------
/// Characters: add, remove, reset, task, prompt
/// --------------------------------------------------------------------------------------------
///
/// Adds a character standing in `bodies` (`body_count` states in skeleton order; its history is
/// filled with this pose), with `seed` for its sampled actions. `*out_character` receives its
/// slot (the lowest free one), which is its row in step outputs.
///
/// The new character has no task and no prompt. Fails with `TT_ERROR_SESSION_FULL` when all
/// slots are taken. May allocate the first time a slot is used. On failure `*out_character` is
/// unchanged.
/// Thread-safety: the session's thread.
///
/// # Safety
/// `session` is NULL or a live session; `bodies` is NULL or holds `body_count` states;
/// `out_character` is NULL or writable.
#[no_mangle]
pub unsafe extern "C" fn tt_session_add_character(
    session: *mut tt_session,
    bodies: *const tt_body_state,
    body_count: u32,
    seed: u64,
    out_character: *mut u32,
) -> tt_status {
    guard("tt_session_add_character", || {
        let s = self::session(session)?;
        s.read_pose(bodies, body_count)?;
        let out = out_ptr(out_character, "out_character")?;
        if s.live_count == s.capacity {
            return Err(FfiError::new(
                TT_ERROR_SESSION_FULL,
                format!("all {} character slots are taken", s.capacity),
            ));
        }
        let id = s.controller.add_character(&s.pose, seed)?;
        s.live[id.0] = true;
        s.live_count += 1;
        *out = id.0 as u32;
        Ok(())
    })
}

/// Removes a character; its slot may be reused by `tt_session_add_character`.
/// Thread-safety: the session's thread.
///
/// # Safety
/// `session` is NULL or a live session.
#[no_mangle]
pub unsafe extern "C" fn tt_session_remove_character(
    session: *mut tt_session,
    character: u32,
) -> tt_status {
    guard("tt_session_remove_character", || {
        let s = self::session(session)?;
        let i = s.slot(character)?;
        s.controller.remove_character(CharacterId(i))?;
        s.live[i] = false;
        s.live_count -= 1;
        Ok(())
    })
}

/// Restarts a character's history from the pose `bodies` (after a teleport or respawn). Its task,
/// prompt, history masking and random stream are kept; under `TT_HISTORY_MASK_INVALID` its
/// history tokens are hidden again until new frames are fed. Does not allocate.
/// Thread-safety: the session's thread.
///
/// # Safety
/// `session` is NULL or a live session; `bodies` is NULL or holds `body_count` states.
#[no_mangle]
pub unsafe extern "C" fn tt_session_reset_character(
    session: *mut tt_session,
    character: u32,
    bodies: *const tt_body_state,
    body_count: u32,
) -> tt_status {
    guard("tt_session_reset_character", || {
        let s = self::session(session)?;
        let i = s.slot(character)?;
        s.read_pose(bodies, body_count)?;
        s.controller.reset_character(CharacterId(i), &s.pose)?;
        Ok(())
    })
}

/// Sets a character's task: a task index from `tt_session_add_task`, or `TT_NO_TASK` (-1) for
/// none (the model then runs on its prompt alone). Takes effect at the next step, which expects
/// the new task's observation. An integer change: does not allocate.
/// Thread-safety: the session's thread.
///
/// # Safety
/// `session` is NULL or a live session.
#[no_mangle]
pub unsafe extern "C" fn tt_session_set_task(
    session: *mut tt_session,
    character: u32,
    task: i32,
) -> tt_status {
    guard("tt_session_set_task", || {
        let s = self::session(session)?;
        let i = s.slot(character)?;
        let t = s.task_index(task)?;
        s.controller.set_task(CharacterId(i), t)?;
        Ok(())
    })
}

/// Chooses which of a character's history tokens the model sees: `TT_HISTORY_SHOW_ALL` (the
/// default) or `TT_HISTORY_MASK_INVALID`. Takes effect at the next step; kept by
/// `tt_session_save_character`. An integer change: does not allocate.
/// Thread-safety: the session's thread.
///
/// # Safety
/// `session` is NULL or a live session.
#[no_mangle]
pub unsafe extern "C" fn tt_session_set_history_masking(
    session: *mut tt_session,
    character: u32,
    masking: tt_history_masking,
) -> tt_status {
    guard("tt_session_set_history_masking", || {
        let s = self::session(session)?;
        let i = s.slot(character)?;
        let m = match masking {
            TT_HISTORY_SHOW_ALL => HistoryMasking::ShowAll,
            TT_HISTORY_MASK_INVALID => HistoryMasking::MaskInvalid,
            v => {
                return Err(FfiError::range(format!(
                    "masking is {v}, not a TT_HISTORY_* value"
                )))
            }
        };
        s.controller.set_history_masking(CharacterId(i), m)?;
        Ok(())
    })
}

/// `*out_masking` receives a character's history masking (`TT_HISTORY_*`).
/// Thread-safety: the session's thread.
///
/// # Safety
/// `session` is NULL or a live session; `out_masking` is NULL or writable.
#[no_mangle]
pub unsafe extern "C" fn tt_session_get_history_masking(
    session: *const tt_session,
    character: u32,
    out_masking: *mut tt_history_masking,
) -> tt_status {
    guard("tt_session_get_history_masking", || {
        // SAFETY: the API's contract.
        let s = unsafe { box_ref(session, "session") }?;
        let i = s.slot(character)?;
        let m = s.controller.history_masking(CharacterId(i))?;
        *out_ptr(out_masking, "out_masking")? = match m {
            HistoryMasking::ShowAll => TT_HISTORY_SHOW_ALL,
            HistoryMasking::MaskInvalid => TT_HISTORY_MASK_INVALID,
        };
        Ok(())
    })
}

/// `*out_task` receives a character's task index (`tt_session_add_task`), or `TT_NO_TASK` (-1)
/// when it has none: what `tt_session_set_input`'s task observation must match, e.g. after
/// `tt_session_restore_character`.
/// Thread-safety: the session's thread.
///
/// # Safety
/// `session` is NULL or a live session; `out_task` is NULL or writable.
#[no_mangle]
pub unsafe extern "C" fn tt_session_get_task(
    session: *const tt_session,
    character: u32,
    out_task: *mut i32,
) -> tt_status {
    guard("tt_session_get_task", || {
        // SAFETY: the API's contract.
        let s = unsafe { box_ref(session, "session") }?;
        let i = s.slot(character)?;
        let task = s.controller.active_task(CharacterId(i))?;
        *out_ptr(out_task, "out_task")? = task.map_or(TT_NO_TASK, |t| t.0 as i32);
        Ok(())
    })
}

/// Replaces a character's whole prompt: `target_count` joint-conditioning targets (at most
/// `max_prompt_targets`; the remaining target tokens are masked) and an optional text embedding
/// (`text_len` values, exactly `text_size`; NULL with 0 for none). `tt_session_set_prompt(s, c,
/// NULL, 0, NULL, 0)` clears it.
///
/// Everything is checked now (body indices and names, conditioning bodies, duplicates, finite
/// values, flags 0/1); the counts (`target_count`, `text_len`, each target's `body_count`) are
/// checked against the model's limits before the array they count is read. On failure the
/// previous prompt is kept. Nothing is kept of the caller's
/// arrays or strings. Allocates (prompts are not meant to change every frame in a hot loop).
/// Thread-safety: the session's thread.
///
/// # Safety
/// `session` is NULL or a live session; `targets` is NULL or holds `target_count` targets whose
/// pointers are valid as documented; `text` is NULL or holds `text_len` floats.
#[no_mangle]
pub unsafe extern "C" fn tt_session_set_prompt(
    session: *mut tt_session,
    character: u32,
    targets: *const tt_pose_target,
    target_count: u32,
    text: *const f32,
    text_len: u32,
) -> tt_status {
    guard("tt_session_set_prompt", || {
        let s = self::session(session)?;
        let i = s.slot(character)?;
        // The counts against the model's limits before any caller array is read.
        let c = &s.controller.bfm().config;
        let max_targets = c.token(TokenKind::TargetPose).map_or(0, |t| t.count);
        if target_count as usize > max_targets {
            return Err(FfiError::invalid(format!(
                "`target_count` is {target_count}, the model takes at most {max_targets} targets"
            )));
        }
        let text_size = c.token(TokenKind::Text).map_or(0, |t| t.input_size);
        if text_len != 0 && text_len as usize != text_size {
            return Err(FfiError::invalid(format!(
                "`text_len` is {text_len}, the model's text embedding has {text_size} values \
                 (or 0 for no text)"
            )));
        }
        let targets = in_slice(targets, target_count as usize, "targets")?;
        let text = in_slice(text, text_len as usize, "text")?;
        let targets = targets
            .iter()
            .map(|t| s.prompt_target(t))
            .collect::<FfiResult<Vec<_>>>()?;
        if let Some(k) = text.iter().position(|v| !v.is_finite()) {
            return Err(FfiError::invalid(format!("text[{k}] is not finite")));
        }
        let prompt = Prompt {
            targets,
            text: (!text.is_empty()).then(|| text.to_vec()),
        };
        s.controller.set_prompt(CharacterId(i), prompt)?;
        Ok(())
    })
}

/// --------------------------------------------------------------------------------------------
/// Each frame: input and step
/// --------------------------------------------------------------------------------------------
///
/// Gives a character its input for the next step: the world states of its `body_count` bodies
/// (skeleton order), the ground height under its root, and its task observation (`task_obs_len`
/// values, the active task's `obs_size`; NULL with 0 when it has no task).
///
/// The values are copied into the session (nothing is kept of the caller's arrays); calling
/// again before the step replaces them. Lengths and finiteness are checked now, the match with the
/// active task at the step. Does not allocate.
/// Thread-safety: the session's thread.
///
/// # Safety
/// `session` is NULL or a live session; `bodies` is NULL or holds `body_count` states; `task_obs`
/// is NULL or holds `task_obs_len` floats.
#[no_mangle]
pub unsafe extern "C" fn tt_session_set_input(
    session: *mut tt_session,
    character: u32,
    bodies: *const tt_body_state,
    body_count: u32,
    ground_height: f32,
    task_obs: *const f32,
    task_obs_len: u32,
) -> tt_status {
    guard("tt_session_set_input", || {
        let s = self::session(session)?;
        let i = s.slot(character)?;
        s.read_pose(bodies, body_count)?;
        let most = s.controller.max_task_obs_size();
        if task_obs_len as usize > most {
            // Checked before `task_obs` is read.
            return Err(FfiError::invalid(format!(
                "`task_obs_len` is {task_obs_len}, the session's tasks take at most {most}"
            )));
        }
        let obs = in_slice(task_obs, task_obs_len as usize, "task_obs")?;
        s.controller
            .set_input(CharacterId(i), &s.pose, ground_height, obs)?;
        Ok(())
    })
}

/// The default step options (`size` set, PD targets from the means, unfed characters an error).
/// Thread-safety: any thread.
#[no_mangle]
pub extern "C" fn tt_step_default_options() -> tt_step_options {
    guard_value(
        tt_step_options {
            size: 0,
            pd_source: TT_PD_FROM_MEANS,
            skip_unfed: 0,
        },
        || tt_step_options {
            size: size_of::<tt_step_options>() as u32,
            pd_source: TT_PD_FROM_MEANS,
            skip_unfed: 0,
        },
    )
}

/// One control step for every character of the session, batched.
///
/// Each buffer holds `buffer_len` floats, at least `max_characters * action_size`; row `c`
/// (`action_size` floats from `c * action_size`) belongs to character slot `c`. `means`
/// (required) receives the action means; `pd_targets` (may be NULL) the PD target angles
/// `pi * clamp(a, -1, 1)` of the means or of the sampled actions (`options->pd_source`);
/// `sampled` (may be NULL) actions sampled around the means from each character's own random
/// stream (which advances only when sampling is requested). Rows of empty or skipped slots are
/// untouched. Each stepped character's history advances one frame and its input is consumed.
///
/// `options` may be NULL (the defaults). On failure nothing is written and no character changes;
/// when one character's input or state caused it, `tt_session_failed_character` names it.
/// The library keeps no pointer to the buffers. Starts no thread.
/// Thread-safety: the session's thread; sessions on other threads may step concurrently.
///
/// # Safety
/// `session` is NULL or a live session; `options` is NULL or readable; each non-NULL buffer holds
/// `buffer_len` writable floats, and the buffers do not overlap.
#[no_mangle]
pub unsafe extern "C" fn tt_session_step(
    session: *mut tt_session,
    options: *const tt_step_options,
    means: *mut f32,
    pd_targets: *mut f32,
    sampled: *mut f32,
    buffer_len: u32,
) -> tt_status {
    guard("tt_session_step", || {
        let s = self::session(session)?;
        s.failed = None;
        let opts = if options.is_null() {
            tt_step_default_options()
        } else {
            read_sized(options, "options")?
        };
        let len = buffer_len as usize;
        let means = out_slice_opt(means, len, "means")?.ok_or(FfiError::Null("means"))?;
        let pd = out_slice_opt(pd_targets, len, "pd_targets")?;
        let sampled = out_slice_opt(sampled, len, "sampled")?;
        let need = s.capacity * s.action_size;
        if len < need {
            return Err(FfiError::new(
                TT_ERROR_BUFFER_TOO_SMALL,
                format!(
                    "`buffer_len` is {len}, the session needs max_characters x action_size = {} \
                     x {} = {need}",
                    s.capacity, s.action_size
                ),
            ));
        }
        s.step(&opts, means, pd, sampled)
    })
}

/// `*out_character` receives the slot of the character whose input or state made the session's
/// last `tt_session_step` fail (its message names it too), or -1 when that step succeeded or
/// failed for no single character (a buffer, an option). One character's bad input or
/// non-finite output fails the whole step, with nothing written; the game can then reset
/// (`tt_session_reset_character`), feed or remove that character and step again.
/// Thread-safety: the session's thread.
///
/// # Safety
/// `session` is NULL or a live session; `out_character` is NULL or writable.
#[no_mangle]
pub unsafe extern "C" fn tt_session_failed_character(
    session: *const tt_session,
    out_character: *mut i32,
) -> tt_status {
    guard("tt_session_failed_character", || {
        // SAFETY: the API's contract.
        let s = unsafe { box_ref(session, "session") }?;
        *out_ptr(out_character, "out_character")? = s.failed.map_or(-1, |i| i as i32);
        Ok(())
    })
}

/// --------------------------------------------------------------------------------------------
/// Saving and restoring characters
/// --------------------------------------------------------------------------------------------
///
/// `*out_size` receives the number of bytes a saved character state can take with this session's
/// BFM (the buffer size `tt_session_save_character` needs).
/// Thread-safety: the session's thread.
///
/// # Safety
/// `session` is NULL or a live session; `out_size` is NULL or writable.
#[no_mangle]
pub unsafe extern "C" fn tt_session_character_state_size(
    session: *const tt_session,
    out_size: *mut usize,
) -> tt_status {
    guard("tt_session_character_state_size", || {
        // SAFETY: the API's contract.
        let s = unsafe { box_ref(session, "session") }?;
        *out_ptr(out_size, "out_size")? = s.controller.character_state_size();
        Ok(())
    })
}

/// Writes a character's state (history, random stream, task, prompt) into `buffer` (at least
/// `tt_session_character_state_size` bytes, else `TT_ERROR_BUFFER_TOO_SMALL`); `*out_written`
/// receives the bytes used. The state is a portable byte string (for rollback or save games) that
/// any session over the same BFM can restore. On failure `*out_written` is unchanged.
/// Thread-safety: the session's thread.
///
/// # Safety
/// `session` is NULL or a live session; `buffer` is NULL or holds `buffer_len` writable bytes;
/// `out_written` is NULL or writable.
#[no_mangle]
pub unsafe extern "C" fn tt_session_save_character(
    session: *const tt_session,
    character: u32,
    buffer: *mut u8,
    buffer_len: usize,
    out_written: *mut usize,
) -> tt_status {
    guard("tt_session_save_character", || {
        // SAFETY: the API's contract.
        let s = unsafe { box_ref(session, "session") }?;
        let i = s.slot(character)?;
        let buf = out_slice_opt(buffer, buffer_len, "buffer")?.ok_or(FfiError::Null("buffer"))?;
        let out = out_ptr(out_written, "out_written")?;
        let need = s.controller.character_state_size();
        if buf.len() < need {
            return Err(FfiError::new(
                TT_ERROR_BUFFER_TOO_SMALL,
                format!("`buffer_len` is {}, {need} bytes are needed", buf.len()),
            ));
        }
        *out = s.controller.save_character(CharacterId(i), buf)?;
        Ok(())
    })
}

/// Restores a state written by `tt_session_save_character` into a live character. The state must
/// come from the same BFM and its task's encoder, if any, must have been added to this session
/// (matched by the encoder's content hash, not its name); `TT_ERROR_INVALID_ARGUMENT` otherwise.
/// The state is checked as the setters check their arguments (a prompt `tt_session_set_prompt`
/// refuses is refused). The pending input is kept. On failure the character is unchanged.
/// Thread-safety: the session's thread.
///
/// # Safety
/// `session` is NULL or a live session; `state` is NULL or holds `state_len` readable bytes.
#[no_mangle]
pub unsafe extern "C" fn tt_session_restore_character(
    session: *mut tt_session,
    character: u32,
    state: *const u8,
    state_len: usize,
) -> tt_status {
    guard("tt_session_restore_character", || {
        let s = self::session(session)?;
        let i = s.slot(character)?;
        if state.is_null() {
            return Err(FfiError::Null("state"));
        }
        let state = in_slice(state, state_len, "state")?;
        s.controller.restore_character(CharacterId(i), state)?;
        Ok(())
    })
}

/// --------------------------------------------------------------------------------------------
/// Utilities
/// --------------------------------------------------------------------------------------------
///
/// Converts `len` actions to PD target angles: `out[i] = pi * clamp(actions[i], -1, 1)` (rad),
/// per degree of freedom in skeleton order. `actions` and `out` may be the same array. A
/// non-finite action is refused with `TT_ERROR_INVALID_ARGUMENT` and nothing is written.
/// Thread-safety: any thread.
///
/// # Safety
/// `actions` and `out` are NULL or hold `len` floats.
#[no_mangle]
pub unsafe extern "C" fn tt_pd_targets(actions: *const f32, out: *mut f32, len: u32) -> tt_status {
    guard("tt_pd_targets", || {
        let n = len as usize;
        if n == 0 {
            return Ok(());
        }
        if actions.is_null() {
            return Err(FfiError::Null("actions"));
        }
        if out.is_null() {
            return Err(FfiError::Null("out"));
        }
        if !actions.is_aligned() || !out.is_aligned() {
            return Err(FfiError::invalid("`actions` or `out` is misaligned"));
        }
        for k in 0..n {
            // SAFETY: `actions` holds `len` aligned floats (read only: `out` may alias it).
            let a = unsafe { actions.add(k).read() };
            if !a.is_finite() {
                return Err(FfiError::invalid(format!(
                    "actions[{k}] is {a}, not a finite number (nothing was written)"
                )));
            }
        }
        for k in 0..n {
            // SAFETY: both hold `len` aligned floats; they may alias, so no slices are formed and
            // each element is read before it is written.
            unsafe {
                let a = actions.add(k).read();
                out.add(k).write(std::f32::consts::PI * a.clamp(-1.0, 1.0));
            }
        }
        Ok(())
    })
}
