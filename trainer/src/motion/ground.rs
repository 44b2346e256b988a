//! Ground contact of a retargeted clip: lift the clip onto the ground and bend the toes where
//! they would dip into it.
//!
//! Two things get in the way of lifting a clip by its lowest point:
//! - Source motions are not clean: DeepMimic's run sinks a heel 7 cm into the ground at one
//!   landing and keeps the other stance frames 2 cm deep, so the lowest frame would leave every
//!   other stance floating. The ground line is set by the feet that stand still: the median
//!   height of the lowest point of every foot whose touching point moves slower than
//!   [`STANCE_SPEED`] (the lowest frame when no foot ever stands still); each frame still below
//!   that line is lifted by its own depth, and the frames around it by a raised-cosine ramp
//!   of [`LIFT_RAMP`] seconds each side (around the loop's seam for a looping clip), so that a
//!   lift never jumps between frames: DeepMimic's run needed 4.3 cm at one frame and none at the
//!   next, a 1.3 m/s jolt of the whole body in the reference's velocities.
//! - A source skeleton's feet seldom match ours (DeepMimic's are flat boxes shorter than our
//!   ankle + toe), so a push-off that keeps the source's toes on the ground sinks our longer toes
//!   into it. The lift above ignores the toes; in each frame a toe below the ground is then bent
//!   up (about its pitch hinge) until it rests on it, as real toes do at push-off.
//! - Where our legs are shorter than the source's at full stretch, a stance on one straight leg
//!   leaves our feet above the ground: DeepMimic's kick rises onto its support leg and, on our
//!   humanoid, floats 4-6 cm for 0.43 s, where a flight of 0.43 s would rise 23 cm. A span with
//!   no foot on the ground whose feet rise less than [`FLOAT_SHARE`] of what a flight that long
//!   rises is a float, not a flight: its frames are lowered until the lowest point of the body
//!   touches the ground, the span widened to the frames around it that still clear the ground,
//!   so that the lowering starts and ends at zero.

use rapier3d::glamx::Vec3;

use super::check::CONTACT_HEIGHT;
use super::clip::MotionClip;
use super::kinematics;
use crate::sim::CharacterModel;

/// A foot whose lowest point moves slower than this (m/s, horizontally) stands on the ground.
pub const STANCE_SPEED: f32 = 0.25;

/// A toe this little below the ground (m) is left alone: bending a toe about its joint first
/// dips the back of the toe box a few millimetres, so a toe barely below the ground would be
/// bent far for nothing.
pub const TOE_TOLERANCE: f32 = 0.002;

/// How far each side of a frame that must be lifted its lift fades out (s).
pub const LIFT_RAMP: f32 = 0.1;

/// A span with no foot on the ground whose feet rise less than this share of `g T^2 / 8` (the
/// rise of a flight of its length `T`) floats and is lowered onto the ground.
pub const FLOAT_SHARE: f32 = 0.5;

/// The largest toe bend tried (rad).
const MAX_TOE_BEND: f32 = 1.4;

/// Puts `clip` on the ground and bends toes out of it (see the module docs). Toes are the
/// foot bodies without a foot child (`L_Toe`, `R_Toe` on SMPL).
pub fn settle_on_ground(model: &CharacterModel, clip: &mut MotionClip) {
    let toes = kinematics::toes(model);
    let lowest: Vec<f32> = (0..clip.num_frames())
        .map(|f| {
            let low = kinematics::lowest_points(model, &clip.body_poses(model, f));
            low.iter()
                .enumerate()
                .filter(|(b, _)| !toes.contains(b))
                .map(|(_, &z)| z)
                .fold(f32::INFINITY, f32::min)
        })
        .collect();
    let mut standing: Vec<f32> = Vec::new();
    for f in 0..clip.num_frames() {
        for (b, contact) in clip
            .lowest_point_velocities(model, f)
            .into_iter()
            .enumerate()
        {
            if let Some((point, v)) = contact.filter(|_| model.is_foot[b] && !toes.contains(&b)) {
                if Vec3::new(v.x, v.y, 0.0).length() < STANCE_SPEED {
                    standing.push(point.z);
                }
            }
        }
    }
    standing.sort_by(f32::total_cmp);
    let line = match standing.get(standing.len() / 2) {
        Some(&z) => z.max(lowest.iter().copied().fold(f32::INFINITY, f32::min)),
        None => lowest.iter().copied().fold(f32::INFINITY, f32::min),
    };
    let depth: Vec<f32> = lowest.iter().map(|&low| (line - low).max(0.0)).collect();
    let ramp = (LIFT_RAMP / clip.frame_time).round() as usize;
    let lifts = smooth_lifts(&depth, ramp, clip.looping);
    for (p, lift) in clip.root_position.iter_mut().zip(&lifts) {
        p.z += lift - line;
    }
    lower_floats(model, clip);
    let joints = clip.num_joints();
    for f in 0..clip.num_frames() {
        for &toe in &toes {
            let j = toe - 1;
            let height = |clip: &MotionClip| {
                kinematics::lowest_points(model, &clip.body_poses(model, f))[toe]
            };
            if height(clip) >= -TOE_TOLERANCE {
                continue;
            }
            let original = clip.local_rotation[f * joints + j];
            let angles0 = model.joints[j]
                .angles_from_rotation(kinematics::joint_rotation(model, j, original));
            let bent = |clip: &mut MotionClip, bend: f32| {
                let mut a = angles0;
                a[1] += bend;
                let q = model.joints[j].rotation_from_angles(a);
                clip.local_rotation[f * joints + j] =
                    kinematics::local_from_joint_rotation(model, j, q);
                height(clip)
            };
            // The direction that lifts the toe: the one whose full bend gets higher.
            let sign = if bent(clip, MAX_TOE_BEND) >= bent(clip, -MAX_TOE_BEND) {
                1.0
            } else {
                -1.0
            };
            if bent(clip, sign * MAX_TOE_BEND) < -TOE_TOLERANCE {
                // Even the largest bend leaves it below: keep the largest bend.
                continue;
            }
            let (mut lo, mut hi) = (0.0f32, MAX_TOE_BEND);
            for _ in 0..30 {
                let mid = 0.5 * (lo + hi);
                if bent(clip, sign * mid) < -TOE_TOLERANCE {
                    lo = mid;
                } else {
                    hi = mid;
                }
            }
            bent(clip, sign * hi);
        }
    }
}

/// Lowers the spans of `clip` that float (see the module docs): each frame of such a span by
/// the height of the body's lowest point. Spans across a looping clip's seam are not joined.
fn lower_floats(model: &CharacterModel, clip: &mut MotionClip) {
    let bodies = model.num_bodies();
    let (mut clearance, mut foot) = (Vec::new(), Vec::new());
    for f in 0..clip.num_frames() {
        let low = kinematics::lowest_points(model, &clip.body_poses(model, f));
        clearance.push(low.iter().copied().fold(f32::INFINITY, f32::min));
        foot.push(
            (0..bodies)
                .filter(|&b| model.is_foot[b])
                .map(|b| low[b])
                .fold(f32::INFINITY, f32::min),
        );
    }
    let n = clip.num_frames();
    let mut f = 0;
    while f < n {
        if foot[f] <= CONTACT_HEIGHT {
            f += 1;
            continue;
        }
        let start = f;
        while f < n && foot[f] > CONTACT_HEIGHT {
            f += 1;
        }
        let t = (f - start) as f32 * clip.frame_time;
        let rise = foot[start..f].iter().copied().fold(0.0, f32::max);
        if rise >= FLOAT_SHARE * 9.81 * t * t / 8.0 {
            continue; // a flight
        }
        let (mut a, mut b) = (start, f);
        while a > 0 && clearance[a - 1] > TOE_TOLERANCE {
            a -= 1;
        }
        while b < n && clearance[b] > TOE_TOLERANCE {
            b += 1;
        }
        for (p, c) in clip.root_position[a..b].iter_mut().zip(&clearance[a..b]) {
            p.z -= c.max(0.0);
        }
        f = b;
    }
}

/// Per frame, the least lift that raises every frame by at least its `depth` and fades out
/// over `ramp` frames each side (the upper envelope of raised-cosine bumps). For a looping clip
/// the last frame is the first of the next cycle: the bumps wrap around the seam and the two
/// frames get the same lift.
pub fn smooth_lifts(depth: &[f32], ramp: usize, looping: bool) -> Vec<f32> {
    let n = depth.len();
    // Frames of one cycle: a looping clip's last frame repeats its first.
    let period = if looping && n > 1 { n - 1 } else { n };
    let mut d = depth[..period].to_vec();
    if period < n {
        d[0] = d[0].max(depth[n - 1]);
    }
    let bump = |k: usize| {
        if k > ramp {
            0.0
        } else {
            0.5 * (1.0 + (std::f32::consts::PI * k as f32 / (ramp + 1) as f32).cos())
        }
    };
    let mut lifts: Vec<f32> = (0..period)
        .map(|f| {
            (0..period)
                .map(|g| {
                    let k = f.abs_diff(g);
                    let k = if period < n { k.min(period - k) } else { k };
                    d[g] * bump(k)
                })
                .fold(0.0, f32::max)
        })
        .collect();
    if period < n {
        lifts.push(lifts[0]);
    }
    lifts
}
