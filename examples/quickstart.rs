//! A 30 Hz game loop in Rust: one BFM, two task encoders, four characters, a task switch.
//!
//! Until the project's trained models are bundled, this builds a compact SMPL-skeleton BFM and two
//! task encoders with freshly initialised (untrained) weights, so the actions are not meaningful
//! motion; everything else (observations, history, tokens, task switching, batching, latency) is
//! the real path. The "physics" is a kinematic stand-in that walks each character forward.
//!
//! Run: `cargo run --release --example quickstart`

use std::time::Instant;

use tasktokens::config::{BfmConfig, SMPL_BODY_NAMES};
use tasktokens::controller::{CharacterInput, Controller};
use tasktokens::observation::BodyState;
use tasktokens::{BfmFile, TaskEncoderFile};

const CHARACTERS: usize = 4;
const FRAMES: usize = 90;
const SWITCH_AT: usize = 45;

/// A standing pose: bodies stacked above the root, facing `yaw`, at `x` along the world x axis.
fn standing_pose(x: f32, yaw: f32) -> Vec<BodyState> {
    let q = [0.0, 0.0, (yaw / 2.0).sin(), (yaw / 2.0).cos()];
    (0..SMPL_BODY_NAMES.len())
        .map(|i| BodyState {
            position: [
                x + 0.01 * i as f32,
                0.02 * (i % 5) as f32 - 0.04,
                0.9 + 0.03 * (i as f32 - 8.0),
            ],
            rotation: q,
            linear_velocity: [1.0, 0.0, 0.0],
            angular_velocity: [0.0; 3],
        })
        .collect()
}

fn main() -> tasktokens::Result<()> {
    let bfm = BfmFile::random(BfmConfig::compact_smpl(), 7)?;
    let direction = TaskEncoderFile::random(&bfm, "direction", 3 + 6, &[256, 256], 1)?;
    let reach = TaskEncoderFile::random(&bfm, "reach", 3 + 6, &[256, 256], 2)?;
    let mut ctl = Controller::new(bfm)?;
    let (dir_id, reach_id) = (ctl.add_task(&direction)?, ctl.add_task(&reach)?);
    let a = ctl.bfm().config.action_size;

    let mut poses: Vec<Vec<BodyState>> = (0..CHARACTERS)
        .map(|c| standing_pose(0.0, 0.3 * c as f32))
        .collect();
    let mut ids = Vec::new();
    for (c, p) in poses.iter().enumerate() {
        let id = ctl.add_character(p, c as u64)?;
        ctl.set_task(id, Some(dir_id))?;
        ids.push(id);
    }
    println!("{CHARACTERS} characters, {a} actions each, task `direction`; character 0 switches to `reach` at frame {SWITCH_AT}");
    let mut means = vec![0.0f32; CHARACTERS * a];
    let mut times = Vec::with_capacity(FRAMES);
    for frame in 0..FRAMES {
        if frame == SWITCH_AT {
            ctl.set_task(ids[0], Some(reach_id))?;
            println!("frame {frame}: character 0 -> reach");
        }
        // Task observations: direction = (heading-frame direction xy, speed); reach = target offset.
        let task_obs: Vec<[f32; 3]> = (0..CHARACTERS)
            .map(|c| {
                if c == 0 && frame >= SWITCH_AT {
                    [0.5, -0.2, 0.4]
                } else {
                    [1.0, 0.0, 1.5]
                }
            })
            .collect();
        let inputs: Vec<CharacterInput> = (0..CHARACTERS)
            .map(|c| CharacterInput {
                id: ids[c],
                bodies: &poses[c],
                ground_height: 0.0,
                task_obs: &task_obs[c],
            })
            .collect();
        let t0 = Instant::now();
        ctl.step(&inputs, &mut means, None)?;
        times.push(t0.elapsed().as_secs_f64() * 1e3);
        // Kinematic stand-in for the engine's physics: move each character forward.
        for p in poses.iter_mut() {
            for b in p.iter_mut() {
                b.position[0] += 1.0 / 30.0;
            }
        }
        if frame % 15 == 0 || frame == SWITCH_AT {
            let norms: Vec<String> = means
                .chunks(a)
                .map(|m| {
                    format!(
                        "{:.3}",
                        (m.iter().map(|v| v * v).sum::<f32>() / a as f32).sqrt()
                    )
                })
                .collect();
            println!(
                "frame {frame:3}: step {:6.2} ms, rms action per character [{}]",
                times[frame],
                norms.join(", ")
            );
        }
    }
    times.sort_by(|x, y| x.partial_cmp(y).unwrap());
    println!(
        "step latency over {FRAMES} frames ({CHARACTERS} characters): median {:.2} ms, p99 {:.2} ms",
        times[FRAMES / 2],
        times[(FRAMES * 99) / 100]
    );
    Ok(())
}
