//! The bodies of the fuzz targets: each feeds one input to one of the C ABI's loaders (a BFM
//! file, a task-encoder file, a saved character state) and, when the loader accepts it, uses
//! the result as a game would (a session, a character, a step, a save and a restore).
//!
//! Every call must return a status the API documents for it, within bounded time and memory;
//! a panic here (an unexpected status, a non-finite accepted output, a broken round trip) is a
//! finding, as is an abort, a hang or a sanitizer report. The same functions run over the seed
//! corpus and the saved reproducers in `cargo test` (`tests/corpus.rs`), so a finding fixed
//! once stays fixed.

use std::ffi::c_char;
use std::ptr;
use std::sync::OnceLock;

use tasktokens::*;
use tasktokens_runtime::config::{BfmConfig, PoseInput, TokenKind, TransformerSpec};
use tasktokens_runtime::format::{BfmFile, StandingPose, StorageType, TaskEncoderFile};

/// The task encoder seed's observation size (Direction's 3 values).
const OBS_SIZE: usize = 3;

/// A BFM configuration with every v1 token kind but tiny widths, a short history and a short
/// text embedding, so that a whole file is a few tens of kilobytes and a step takes
/// microseconds: more of each input is then its header, where the loaders' decisions are made.
pub fn micro_config() -> BfmConfig {
    let mut c = BfmConfig::compact_smpl();
    let d_model = 8;
    for t in c.tokens.iter_mut().filter(|t| t.kind != TokenKind::Task) {
        t.widths = vec![d_model];
    }
    c.transformer = TransformerSpec {
        d_model,
        heads: 2,
        layers: 1,
        feed_forward: 8,
        layer_norm_eps: 1e-5,
    };
    // 16 frames of history (2 tokens) and a 16-value text embedding keep the files and the
    // saved states small; the other token kinds keep their v1 sizes.
    c.history_frames = 16;
    for t in c.tokens.iter_mut() {
        match t.kind {
            TokenKind::History => t.count = 2,
            TokenKind::Text => t.input_size = 16,
            _ => {}
        }
    }
    c.prior_widths = vec![8, 4];
    c.latent_embed_widths = vec![4];
    c.decoder_widths = vec![8];
    c
}

/// The fixture the encoder and state targets run against: the micro BFM and a Direction
/// encoder for it, loaded once per process through the C ABI.
struct Fixture {
    bfm: *const tt_bfm,
    encoder: *const tt_task_encoder,
}

// SAFETY: `tt_bfm` and `tt_task_encoder` are immutable and may be used from any thread
// (include/tasktokens.h); the fixture never frees them.
unsafe impl Send for Fixture {}
unsafe impl Sync for Fixture {}

/// The micro BFM's file (seeded, so every process builds the same bytes).
pub fn micro_bfm() -> BfmFile {
    BfmFile::random(micro_config(), 11).expect("the micro configuration is valid")
}

/// The fixture's Direction encoder file for [`micro_bfm`].
pub fn micro_encoder(bfm: &BfmFile) -> TaskEncoderFile {
    TaskEncoderFile::random(bfm, "direction", OBS_SIZE + 6, &[16], 3).expect("valid encoder")
}

fn fixture() -> &'static Fixture {
    static FIXTURE: OnceLock<Fixture> = OnceLock::new();
    FIXTURE.get_or_init(|| {
        let bfm_file = micro_bfm();
        let bytes = bfm_file.to_bytes().expect("serialisable");
        let mut bfm = ptr::null();
        // SAFETY: `bytes` holds `len` bytes; `bfm` is writable.
        let st = unsafe { tt_bfm_load_memory(bytes.as_ptr(), bytes.len(), &mut bfm) };
        assert_eq!(st, TT_OK, "the fixture BFM loads: {}", last_error());
        let enc = micro_encoder(&bfm_file).to_bytes().expect("serialisable");
        let mut encoder = ptr::null();
        // SAFETY: as above; `bfm` is live.
        let st = unsafe { tt_task_encoder_load_memory(bfm, enc.as_ptr(), enc.len(), &mut encoder) };
        assert_eq!(st, TT_OK, "the fixture encoder loads: {}", last_error());
        Fixture { bfm, encoder }
    })
}

/// The calling thread's last error message (`tt_last_error_message`).
pub fn last_error() -> String {
    let mut buf = vec![0 as c_char; 1024];
    // SAFETY: `buf` holds `buf.len()` writable bytes.
    let n = unsafe { tt_last_error_message(buf.as_mut_ptr(), buf.len()) }.min(buf.len() - 1);
    let bytes: Vec<u8> = buf[..n].iter().map(|&c| c as u8).collect();
    String::from_utf8_lossy(&bytes).into_owned()
}

/// Panics (a finding) unless `status` is one of `allowed` for `call`.
fn expect(call: &str, status: tt_status, allowed: &[tt_status]) {
    assert!(
        allowed.contains(&status),
        "{call} returned {status} ({}), allowed {allowed:?}: {}",
        // SAFETY: a static NUL-terminated string.
        unsafe { std::ffi::CStr::from_ptr(tt_status_name(status)) }.to_string_lossy(),
        last_error()
    );
}

/// A session with one character over `bfm`, and the Direction task added when `encoder` is
/// given. Frees everything on drop.
struct Game {
    session: *mut tt_session,
    character: u32,
    task: Option<u32>,
    body_count: u32,
    obs_size: usize,
    buffer: Vec<f32>,
}

impl Game {
    /// Creates the session and its character; `None` when the library refuses for lack of
    /// memory (the one failure a valid model may meet here).
    fn new(bfm: *const tt_bfm, encoder: Option<*const tt_task_encoder>) -> Option<Game> {
        let info = bfm_info(bfm);
        let mut opts = tt_session_default_options();
        opts.max_characters = 2;
        let mut session = ptr::null_mut();
        // SAFETY: `bfm` is live; `opts` and `session` are valid.
        let st = unsafe { tt_session_create(bfm, &opts, &mut session) };
        expect("tt_session_create", st, &[TT_OK, TT_ERROR_OUT_OF_MEMORY]);
        if st != TT_OK {
            return None;
        }
        let mut game = Game {
            session,
            character: 0,
            task: None,
            body_count: info.body_count,
            obs_size: 0,
            buffer: vec![0.0; 2 * info.action_size as usize],
        };
        let pose = game.pose();
        // SAFETY: `session` is live; `pose` holds `body_count` states.
        let st = unsafe {
            tt_session_add_character(
                session,
                pose.as_ptr(),
                game.body_count,
                5,
                &mut game.character,
            )
        };
        expect(
            "tt_session_add_character",
            st,
            &[TT_OK, TT_ERROR_OUT_OF_MEMORY],
        );
        if st != TT_OK {
            return None;
        }
        if let Some(encoder) = encoder {
            let mut task = 0;
            // SAFETY: both live; `task` writable.
            let st = unsafe { tt_session_add_task(session, encoder, &mut task) };
            expect("tt_session_add_task", st, &[TT_OK, TT_ERROR_OUT_OF_MEMORY]);
            if st != TT_OK {
                return None;
            }
            let mut e = tt_task_encoder_info {
                size: size_of::<tt_task_encoder_info>() as u32,
                ..Default::default()
            };
            // SAFETY: live encoder, writable info.
            let st = unsafe { tt_task_encoder_get_info(encoder, &mut e) };
            expect("tt_task_encoder_get_info", st, &[TT_OK]);
            game.obs_size = e.obs_size as usize;
            game.task = Some(task);
            game.set_task();
        }
        Some(game)
    }

    /// A standing pose: every body 0.9 m up, unrotated, at rest.
    fn pose(&self) -> Vec<tt_body_state> {
        (0..self.body_count)
            .map(|_| tt_body_state {
                position: [0.0, 0.0, 0.9],
                rotation: [0.0, 0.0, 0.0, 1.0],
                ..Default::default()
            })
            .collect()
    }

    fn set_task(&mut self) {
        let task = self.task.map_or(TT_NO_TASK, |t| t as i32);
        // SAFETY: live session.
        let st = unsafe { tt_session_set_task(self.session, self.character, task) };
        expect("tt_session_set_task", st, &[TT_OK]);
    }

    /// One step; returns whether the step succeeded (a model may produce a non-finite output,
    /// which must be reported as such, with nothing written).
    fn step(&mut self) -> bool {
        let mut task = 0;
        // SAFETY: live session; `task` writable.
        let st = unsafe { tt_session_get_task(self.session, self.character, &mut task) };
        expect("tt_session_get_task", st, &[TT_OK]);
        let obs_size = match (task, self.task) {
            (TT_NO_TASK, _) => 0,
            (t, Some(ours)) if t == ours as i32 => self.obs_size,
            (t, _) => panic!("the character has task {t}, which this session never added"),
        };
        let pose = self.pose();
        let obs = vec![0.5f32; obs_size];
        // SAFETY: live session; `pose` and `obs` hold the counts passed.
        let st = unsafe {
            tt_session_set_input(
                self.session,
                self.character,
                pose.as_ptr(),
                self.body_count,
                0.0,
                if obs.is_empty() {
                    ptr::null()
                } else {
                    obs.as_ptr()
                },
                obs.len() as u32,
            )
        };
        expect("tt_session_set_input", st, &[TT_OK]);
        let sentinel = 1234.5;
        self.buffer.fill(sentinel);
        let len = self.buffer.len() as u32;
        // SAFETY: live session; `buffer` holds `len` floats.
        let st = unsafe {
            tt_session_step(
                self.session,
                ptr::null(),
                self.buffer.as_mut_ptr(),
                ptr::null_mut(),
                ptr::null_mut(),
                len,
            )
        };
        expect("tt_session_step", st, &[TT_OK, TT_ERROR_NON_FINITE_OUTPUT]);
        if st == TT_OK {
            assert!(
                self.buffer.iter().all(|v| v.is_finite()),
                "a step that succeeded wrote a non-finite action"
            );
        } else {
            assert!(
                self.buffer.iter().all(|&v| v == sentinel),
                "a failed step wrote into the caller's buffer"
            );
        }
        st == TT_OK
    }

    /// The character's saved state.
    fn save(&self) -> Vec<u8> {
        let mut size = 0;
        // SAFETY: live session, writable size.
        let st = unsafe { tt_session_character_state_size(self.session, &mut size) };
        expect("tt_session_character_state_size", st, &[TT_OK]);
        let mut buf = vec![0u8; size];
        let mut written = 0;
        // SAFETY: `buf` holds `size` bytes.
        let st = unsafe {
            tt_session_save_character(
                self.session,
                self.character,
                buf.as_mut_ptr(),
                buf.len(),
                &mut written,
            )
        };
        expect("tt_session_save_character", st, &[TT_OK]);
        buf.truncate(written);
        buf
    }

    /// Restores `state` into the character and returns the status.
    fn restore(&mut self, state: &[u8]) -> tt_status {
        // SAFETY: live session; `state` holds its length in bytes (a dangling but non-NULL
        // pointer for an empty slice, which the library may not read).
        unsafe {
            tt_session_restore_character(self.session, self.character, state.as_ptr(), state.len())
        }
    }

    /// A saved state restores as it was saved, and saving it again gives the same bytes.
    fn check_round_trip(&mut self) {
        let saved = self.save();
        let st = self.restore(&saved);
        expect("tt_session_restore_character (own state)", st, &[TT_OK]);
        assert_eq!(self.save(), saved, "save, restore, save changed the state");
    }
}

impl Drop for Game {
    fn drop(&mut self) {
        // SAFETY: the session came from `tt_session_create` and is not used again.
        unsafe { tt_session_free(self.session) }
    }
}

/// A live BFM's sizes (`tt_bfm_get_info`, which cannot fail on one).
fn bfm_info(bfm: *const tt_bfm) -> tt_bfm_info {
    let mut info = tt_bfm_info {
        size: size_of::<tt_bfm_info>() as u32,
        ..Default::default()
    };
    // SAFETY: `bfm` is live; `info` is writable.
    expect(
        "tt_bfm_get_info",
        unsafe { tt_bfm_get_info(bfm, &mut info) },
        &[TT_OK],
    );
    info
}

/// A loaded BFM's standing pose is either absent or what the format allows: `action_size`
/// finite angles within a full turn and a pelvis height in (0, 10] m, nothing written past them.
fn check_standing_pose(bfm: *const tt_bfm) {
    let n = bfm_info(bfm).action_size as usize;
    let mut angles = vec![f32::NAN; n + 1];
    let mut height = f32::NAN;
    // SAFETY: live BFM; `angles` holds `n + 1` floats; `height` is writable.
    let st = unsafe { tt_bfm_standing_pose(bfm, angles.as_mut_ptr(), (n + 1) as u32, &mut height) };
    expect("tt_bfm_standing_pose", st, &[TT_OK, TT_ERROR_NOT_PRESENT]);
    if st == TT_OK {
        let turn = std::f32::consts::TAU;
        assert!(
            angles[..n].iter().all(|a| a.is_finite() && a.abs() <= turn),
            "a standing angle out of range"
        );
        assert!(
            angles[n].is_nan(),
            "tt_bfm_standing_pose wrote past action_size"
        );
        assert!(height > 0.0 && height <= 10.0, "standing height {height}");
    } else {
        assert!(
            height.is_nan(),
            "a failed tt_bfm_standing_pose wrote the height"
        );
    }
}

/// Loads `data` as a BFM file; if it loads, runs two steps, a save and a restore on it.
pub fn bfm_file(data: &[u8]) {
    let mut bfm = ptr::null();
    // SAFETY: `data` holds `len` bytes; `bfm` is writable.
    let st = unsafe { tt_bfm_load_memory(data.as_ptr(), data.len(), &mut bfm) };
    expect(
        "tt_bfm_load_memory",
        st,
        &[TT_OK, TT_ERROR_INVALID_FILE, TT_ERROR_OUT_OF_MEMORY],
    );
    if st != TT_OK {
        assert!(bfm.is_null(), "a failed load left a BFM behind");
        return;
    }
    let mut hash = [0 as c_char; 65];
    let mut len = 0;
    // SAFETY: live BFM; `hash` holds 65 bytes.
    let st = unsafe { tt_bfm_content_hash(bfm, hash.as_mut_ptr(), hash.len(), &mut len) };
    expect("tt_bfm_content_hash", st, &[TT_OK]);
    check_standing_pose(bfm);
    if let Some(mut game) = Game::new(bfm, None) {
        if game.step() {
            game.step();
        }
        game.check_round_trip();
    }
    // SAFETY: from `tt_bfm_load_memory`, not used again.
    unsafe { tt_bfm_free(bfm) }
}

/// Loads `data` as a task encoder for the fixture BFM; if it loads, steps a character with it
/// as its task, and saves and restores that character.
pub fn task_encoder_file(data: &[u8]) {
    let f = fixture();
    let mut encoder = ptr::null();
    // SAFETY: live BFM; `data` holds `len` bytes; `encoder` writable.
    let st = unsafe { tt_task_encoder_load_memory(f.bfm, data.as_ptr(), data.len(), &mut encoder) };
    expect(
        "tt_task_encoder_load_memory",
        st,
        &[
            TT_OK,
            TT_ERROR_INVALID_FILE,
            TT_ERROR_INCOMPATIBLE,
            TT_ERROR_OUT_OF_MEMORY,
        ],
    );
    if st != TT_OK {
        assert!(encoder.is_null(), "a failed load left an encoder behind");
        return;
    }
    if let Some(mut game) = Game::new(f.bfm, Some(encoder)) {
        game.step();
        game.check_round_trip();
    }
    // SAFETY: from `tt_task_encoder_load_memory`, not used again.
    unsafe { tt_task_encoder_free(encoder) }
}

/// Restores `data` as a saved character state into a character of a session with the
/// fixture's encoder; if it restores, steps the character, and saves and restores it again.
/// A refused state must leave the character as it was.
pub fn character_state(data: &[u8]) {
    let f = fixture();
    let Some(mut game) = Game::new(f.bfm, Some(f.encoder)) else {
        return;
    };
    let before = game.save();
    let st = game.restore(data);
    expect(
        "tt_session_restore_character",
        st,
        &[TT_OK, TT_ERROR_INVALID_ARGUMENT, TT_ERROR_INCOMPATIBLE],
    );
    if st != TT_OK {
        assert_eq!(game.save(), before, "a refused state changed the character");
        return;
    }
    game.check_round_trip();
    if !game.step() {
        // A finite but extreme history may overflow the model: reported, nothing changed.
        return;
    }
    game.check_round_trip();
}

/// The seed corpus of each target: `(target, file name, bytes)`. The BFM seeds are the micro
/// BFM in f32 and in f16 storage; the encoder seeds are encoders for the fixture BFM (the
/// default and the two other pose inputs); the state seeds are states of the fixture's
/// character with and without its task and a prompt.
pub fn seeds() -> Vec<(&'static str, String, Vec<u8>)> {
    let bfm = micro_bfm();
    let mut out = vec![(
        "bfm_file",
        "micro_f32.safetensors".into(),
        bfm.to_bytes().unwrap(),
    )];
    let mut half = bfm.clone().with_storage(StorageType::F16).unwrap();
    // The f16 seed carries a standing pose, so that the fuzzer mutates one too.
    let pose = StandingPose {
        pelvis_height: 0.89,
        joint_angles: (0..bfm.config.action_size)
            .map(|k| (k as f32 * 0.37).sin())
            .collect(),
    };
    half.set_standing_pose(Some(pose)).unwrap();
    out.push((
        "bfm_file",
        "micro_f16.safetensors".into(),
        half.to_bytes().unwrap(),
    ));
    out.push((
        "task_encoder_file",
        "direction.safetensors".into(),
        micro_encoder(&bfm).to_bytes().unwrap(),
    ));
    for (name, pose) in [
        ("heights", PoseInput::RootHeadHeights),
        ("heading", PoseInput::HeadingCoords),
    ] {
        let e =
            TaskEncoderFile::random_with_pose(&bfm, name, pose, OBS_SIZE + pose.size(), &[8], 4)
                .unwrap();
        out.push((
            "task_encoder_file",
            format!("{name}.safetensors"),
            e.to_bytes().unwrap(),
        ));
    }
    let f = fixture();
    let mut game = Game::new(f.bfm, Some(f.encoder)).expect("the fixture session");
    game.step();
    out.push(("character_state", "with_task.bin".into(), game.save()));
    set_prompt(&game);
    game.step();
    out.push(("character_state", "with_prompt.bin".into(), game.save()));
    // SAFETY: live session.
    let st = unsafe { tt_session_set_task(game.session, game.character, TT_NO_TASK) };
    expect("tt_session_set_task", st, &[TT_OK]);
    game.step();
    out.push(("character_state", "no_task.bin".into(), game.save()));
    out
}

/// A two-target prompt on the fixture's character: a head position at 1 s and a root heading
/// and velocity at 0.5 s.
fn set_prompt(game: &Game) {
    let head = tt_joint_target {
        body: -1,
        body_name: c"Head".as_ptr(),
        position: [1.0, 0.0, 1.5],
        rotation: [0.0, 0.0, 0.0, 1.0],
        has_position: 1,
        has_rotation: 0,
    };
    let targets = [
        tt_pose_target {
            time_offset: 1.0,
            root_heading: 0.0,
            root_velocity: [0.0; 2],
            bodies: &head,
            body_count: 1,
            has_root_heading: 0,
            has_root_velocity: 0,
        },
        tt_pose_target {
            time_offset: 0.5,
            root_heading: 0.3,
            root_velocity: [1.0, 0.0],
            bodies: ptr::null(),
            body_count: 0,
            has_root_heading: 1,
            has_root_velocity: 1,
        },
    ];
    // SAFETY: live session; `targets` holds 2 targets whose pointers are valid.
    let st = unsafe {
        tt_session_set_prompt(
            game.session,
            game.character,
            targets.as_ptr(),
            2,
            ptr::null(),
            0,
        )
    };
    expect("tt_session_set_prompt", st, &[TT_OK]);
}
