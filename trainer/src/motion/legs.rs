//! Legs that pass through each other: a source skeleton with thinner legs than ours can cross
//! its feet closer than our geoms allow. DeepMimic's punch steps its left ankle 5.7 cm into our
//! right toe and its left knee 4.4 cm into our right ankle; in the simulator the feet collide
//! there, and the tracking expert lost every punch episode by the right toe at that moment.
//!
//! [`separate_legs`] spreads both legs apart (each about its hip, around the pelvis's forward
//! axis, by the same angle outward) by the least angle that leaves the two legs overlapping by at
//! most [`LEG_CLEARANCE`], frame by frame, and fades each spread in and out over
//! [`SPREAD_RAMP`] each side ([`super::ground::smooth_lifts`]), so that the reference never
//! jumps. Frames whose legs do not overlap are left as they are.

use rapier3d::glamx::{Quat, Vec3};
use rapier3d::prelude::Pose;

use super::clip::MotionClip;
use super::ground::smooth_lifts;
use super::kinematics;
use crate::sim::CharacterModel;

/// Two legs that overlap by at most this (m) are left alone.
pub const LEG_CLEARANCE: f32 = 0.005;

/// The largest spread tried, each leg (rad).
pub const MAX_SPREAD: f32 = 0.35;

/// How far each side of a spread frame the spread fades out (s).
pub const SPREAD_RAMP: f32 = 0.1;

/// The resolution of the spread search (rad).
const SPREAD_STEP: f32 = 0.005;

/// The two bodies that hang from the root and carry a foot below them (the hips), left one
/// first (on the root's +y side in the rest pose, y being the left of an x-forward, z-up
/// character), with the bodies of each leg; `None` unless there are exactly two.
fn legs(model: &CharacterModel) -> Option<[(usize, Vec<bool>); 2]> {
    let bodies = &model.mjcf.bodies;
    let below = |top: usize| {
        let mut member = vec![false; bodies.len()];
        member[top] = true;
        // Parents come before their children.
        for b in top + 1..bodies.len() {
            if let Some(p) = bodies[b].parent {
                member[b] |= member[p];
            }
        }
        member
    };
    let hips: Vec<(usize, Vec<bool>)> = (1..bodies.len())
        .filter(|&b| bodies[b].parent == Some(0))
        .map(|b| (b, below(b)))
        .filter(|(_, m)| m.iter().zip(&model.is_foot).any(|(m, f)| *m && *f))
        .collect();
    let [a, b]: [(usize, Vec<bool>); 2] = hips.try_into().ok()?;
    let side = |h: usize| model.rest_poses[h].translation.y - model.rest_poses[0].translation.y;
    Some(if side(a.0) >= side(b.0) {
        [a, b]
    } else {
        [b, a]
    })
}

/// The local rotations of frame `local` (root `root`) with the legs spread by `angle` each.
fn spread(
    model: &CharacterModel,
    root: Pose,
    local: &[Quat],
    hips: [usize; 2],
    angle: f32,
) -> Vec<Quat> {
    let mut out = local.to_vec();
    if angle == 0.0 {
        return out;
    }
    let poses = kinematics::body_poses(model, root, local);
    let left = poses[hips[0]].translation - poses[hips[1]].translation;
    let forward = left.cross(Vec3::Z).normalize_or_zero();
    if forward == Vec3::ZERO {
        return out;
    }
    for (hip, sign) in [(hips[0], 1.0), (hips[1], -1.0)] {
        // child = parent * rest * L, so turning the child by A in the world turns L by the
        // conjugate of A in the frame `parent * rest`.
        let frame = poses[0].rotation * model.mjcf.bodies[hip].quat;
        let turn = Quat::from_axis_angle(forward, sign * angle);
        out[hip - 1] = (frame.inverse() * turn * frame * local[hip - 1]).normalize();
    }
    out
}

/// Spreads the legs of `clip` where they pass through each other (see the module docs); a
/// model without exactly two legs hanging from its root is left alone.
pub fn separate_legs(model: &CharacterModel, clip: &mut MotionClip) {
    let Some([(left, in_left), (right, in_right)]) = legs(model) else {
        return;
    };
    let across = |a: usize, b: usize| (in_left[a] && in_right[b]) || (in_left[b] && in_right[a]);
    let overlap = |local: &[Quat], root: Pose| {
        kinematics::overlap_between(model, &kinematics::body_poses(model, root, local), &across).0
    };
    let needed: Vec<f32> = (0..clip.num_frames())
        .map(|f| {
            let (root, local) = (clip.root(f), clip.local(f));
            let mut angle = 0.0;
            while angle < MAX_SPREAD
                && overlap(&spread(model, root, local, [left, right], angle), root) > LEG_CLEARANCE
            {
                angle += SPREAD_STEP;
            }
            angle
        })
        .collect();
    if needed.iter().all(|&a| a == 0.0) {
        return;
    }
    let ramp = (SPREAD_RAMP / clip.frame_time).round() as usize;
    let angles = smooth_lifts(&needed, ramp, clip.looping);
    let joints = clip.num_joints();
    for (f, &angle) in angles.iter().enumerate() {
        let spread = spread(model, clip.root(f), clip.local(f), [left, right], angle);
        clip.local_rotation[f * joints..(f + 1) * joints].copy_from_slice(&spread);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The legs of the default humanoid are found, left first; spreading a rest pose moves
    /// the left foot left and the right foot right by the same distance.
    #[test]
    fn spreading_moves_the_feet_apart_symmetrically() {
        let model = CharacterModel::default_humanoid();
        let [(l, _), (r, _)] = legs(&model).expect("two legs");
        assert_eq!(
            (
                model.mjcf.bodies[l].name.as_str(),
                model.mjcf.bodies[r].name.as_str()
            ),
            ("L_Hip", "R_Hip")
        );
        let root = Pose::from_translation(Vec3::new(0.0, 0.0, 0.9));
        let rest = vec![Quat::IDENTITY; model.joints.len()];
        let ankle = |n: &str| model.mjcf.body_index(n).unwrap();
        let before = kinematics::body_poses(&model, root, &rest);
        let after = kinematics::body_poses(&model, root, &spread(&model, root, &rest, [l, r], 0.1));
        let dl = after[ankle("L_Ankle")].translation - before[ankle("L_Ankle")].translation;
        let dr = after[ankle("R_Ankle")].translation - before[ankle("R_Ankle")].translation;
        assert!(dl.y > 0.05 && dr.y < -0.05, "{dl:?} {dr:?}");
        assert!((dl.y + dr.y).abs() < 1e-3, "{dl:?} {dr:?}");
    }
}
