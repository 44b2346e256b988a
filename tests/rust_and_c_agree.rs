//! End to end across the crates: a Task Tokens encoder trained by the trainer (one toy update) on
//! a fresh BFM gives bit-identical actions through the Rust controller and through the C ABI,
//! and the same misuse gets the same error from both. The character hides its history tokens
//! until they exist (MaskedMimic's masking), which both paths must apply alike.

use std::path::Path;
use std::ptr;

use clap::Parser;
use ffi::*;
use tasktokens::config::BfmConfig;
use tasktokens::controller::{CharacterInput, Controller, HistoryMasking};
use tasktokens::observation::BodyState;
use tasktokens::{BfmFile, TaskEncoderFile};
use tasktokens_trainer::train::{run, TrainArgs};

#[derive(Parser)]
struct Cli {
    #[command(flatten)]
    args: TrainArgs,
}

/// A fresh BFM saved in `dir`, and one update of Task Tokens training on Direction through it.
fn train_toy(dir: &Path) -> (BfmFile, TaskEncoderFile) {
    let bfm = BfmFile::random(BfmConfig::compact_smpl(), 3).unwrap();
    let bfm_path = dir.join("bfm.safetensors");
    bfm.save(&bfm_path).unwrap();
    let out = dir.join("run");
    let args = [
        "train",
        "--bfm",
        bfm_path.to_str().unwrap(),
        "--task",
        "direction",
        "--num-envs",
        "2",
        "--horizon",
        "3",
        "--minibatch",
        "6",
        "--epochs",
        "1",
        "--encoder-widths",
        "16",
        "--critic-widths",
        "16",
        "--updates",
        "1",
        "--out",
        out.to_str().unwrap(),
    ];
    run(Cli::parse_from(args).args).unwrap();
    let encoder = TaskEncoderFile::load(out.join("encoder.safetensors")).unwrap();
    (bfm, encoder)
}

/// A pose of the 24-body skeleton at step `t`: distinct bodies, drifting and turning slowly.
fn pose(t: usize) -> Vec<BodyState> {
    (0..24)
        .map(|i| {
            let (i, t) = (i as f32, t as f32);
            let yaw = 0.05 * t + 0.01 * i;
            BodyState {
                position: [0.03 * t + 0.02 * i, 0.01 * i, 0.9 + 0.02 * (i * 0.7).sin()],
                rotation: [0.0, 0.0, (yaw / 2.0).sin(), (yaw / 2.0).cos()],
                linear_velocity: [1.0, 0.05 * i, 0.0],
                angular_velocity: [0.0, 0.0, 0.1],
            }
        })
        .collect()
}

fn c_bodies(p: &[BodyState]) -> Vec<tt_body_state> {
    p.iter()
        .map(|b| tt_body_state {
            position: b.position,
            rotation: b.rotation,
            linear_velocity: b.linear_velocity,
            angular_velocity: b.angular_velocity,
        })
        .collect()
}

fn last_error() -> String {
    let mut buf = vec![0 as std::ffi::c_char; 4096];
    // SAFETY: `buf` holds its length in bytes.
    let n = unsafe { tt_last_error_message(buf.as_mut_ptr(), buf.len()) }.min(buf.len() - 1);
    String::from_utf8_lossy(&buf[..n].iter().map(|&c| c as u8).collect::<Vec<_>>()).into_owned()
}

const OBS: [f32; 3] = [0.6, 0.8, 1.5];
const STEPS: usize = 12;

#[test]
fn a_trained_encoder_acts_the_same_through_rust_and_c() {
    let dir = std::env::temp_dir().join(format!("tt-rust-and-c-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let (bfm, encoder) = train_toy(&dir);
    let a = bfm.config.action_size;

    // Rust: the controller.
    let mut ctl = Controller::new(bfm.clone()).unwrap();
    let task = ctl.add_task(&encoder).unwrap();
    let id = ctl.add_character(&pose(0), 9).unwrap();
    ctl.set_task(id, Some(task)).unwrap();
    ctl.set_history_masking(id, HistoryMasking::MaskInvalid)
        .unwrap();
    let mut rust = Vec::new();
    for t in 1..=STEPS {
        let bodies = pose(t);
        let (mut mu, mut s) = (vec![0.0; a], vec![0.0; a]);
        let input = CharacterInput {
            id,
            bodies: &bodies,
            ground_height: 0.0,
            task_obs: &OBS,
        };
        ctl.step(&[input], &mut mu, Some(&mut s)).unwrap();
        rust.push([mu, s].concat());
    }

    // C: the same files through the header's functions.
    let path = |p: &Path| std::ffi::CString::new(p.to_str().unwrap()).unwrap();
    let encoder_path = dir.join("run/encoder.safetensors");
    let (mut b, mut e, mut s) = (ptr::null(), ptr::null(), ptr::null_mut());
    let (mut c_task, mut slot) = (0u32, 0u32);
    let mut c = Vec::new();
    // SAFETY: every pointer below is valid as the header requires.
    unsafe {
        assert_eq!(
            tt_bfm_load_file(path(&dir.join("bfm.safetensors")).as_ptr(), &mut b),
            TT_OK
        );
        assert_eq!(
            tt_task_encoder_load_file(b, path(&encoder_path).as_ptr(), &mut e),
            TT_OK
        );
        assert_eq!(tt_session_create(b, ptr::null(), &mut s), TT_OK);
        assert_eq!(tt_session_add_task(s, e, &mut c_task), TT_OK);
        let p0 = c_bodies(&pose(0));
        assert_eq!(
            tt_session_add_character(s, p0.as_ptr(), 24, 9, &mut slot),
            TT_OK
        );
        assert_eq!(tt_session_set_task(s, slot, c_task as i32), TT_OK);
        assert_eq!(
            tt_session_set_history_masking(s, slot, TT_HISTORY_MASK_INVALID),
            TT_OK
        );
        assert_eq!(
            tt_session_set_history_masking(s, slot, 7),
            TT_ERROR_OUT_OF_RANGE
        );
        assert!(last_error().contains("masking is 7"), "{}", last_error());
        let mut masking = -1;
        assert_eq!(tt_session_get_history_masking(s, slot, &mut masking), TT_OK);
        assert_eq!(masking, TT_HISTORY_MASK_INVALID);
        let opts = tt_session_default_options();
        let len = opts.max_characters * a as u32;
        let (mut mu, mut sampled) = (vec![0.0f32; len as usize], vec![0.0f32; len as usize]);
        for t in 1..=STEPS {
            let p = c_bodies(&pose(t));
            let st = tt_session_set_input(s, slot, p.as_ptr(), 24, 0.0, OBS.as_ptr(), 3);
            assert_eq!(st, TT_OK);
            let st = tt_session_step(
                s,
                ptr::null(),
                mu.as_mut_ptr(),
                ptr::null_mut(),
                sampled.as_mut_ptr(),
                len,
            );
            assert_eq!(st, TT_OK, "{}", last_error());
            let row = slot as usize * a..(slot as usize + 1) * a;
            c.push([&mu[row.clone()], &sampled[row]].concat());
        }
    }
    assert_eq!(rust.len(), STEPS);
    for (t, (r, c)) in rust.iter().zip(&c).enumerate() {
        let same = r.iter().zip(c).all(|(x, y)| x.to_bits() == y.to_bits());
        assert!(same, "step {}: the Rust and C actions differ", t + 1);
    }

    // The same misuse, the same error: two task values where Direction takes three.
    let bodies = pose(STEPS + 1);
    let mut mu = vec![0.0; a];
    let input = CharacterInput {
        id,
        bodies: &bodies,
        ground_height: 0.0,
        task_obs: &OBS[..2],
    };
    let rust_error = ctl.step(&[input], &mut mu, None).unwrap_err();
    assert_eq!(rust_error.character(), Some(id.0));
    // SAFETY: as above.
    unsafe {
        let p = c_bodies(&bodies);
        assert_eq!(
            tt_session_set_input(s, slot, p.as_ptr(), 24, 0.0, OBS.as_ptr(), 2),
            TT_OK
        );
        let opts = tt_session_default_options();
        let len = opts.max_characters * a as u32;
        let mut out = vec![0.0f32; len as usize];
        let st = tt_session_step(
            s,
            ptr::null(),
            out.as_mut_ptr(),
            ptr::null_mut(),
            ptr::null_mut(),
            len,
        );
        assert_eq!(st, TT_ERROR_INVALID_ARGUMENT);
        assert_eq!(
            last_error(),
            format!("tt_session_step: TT_ERROR_INVALID_ARGUMENT: {rust_error}")
        );
        let mut failed = -1;
        assert_eq!(tt_session_failed_character(s, &mut failed), TT_OK);
        assert_eq!(failed, slot as i32);
        tt_session_free(s);
        tt_task_encoder_free(e);
        tt_bfm_free(b);
    }
    let _ = std::fs::remove_dir_all(&dir);
}
