//! A standing clip made from the humanoid itself: the rest pose with the arms lowered to the
//! sides, held still and put on the ground. The motion-capture clips have no idle stance, and a
//! BFM must stand still when its prompt is empty (the Track task gives this clip no prompt).

use rapier3d::glamx::{Quat, Vec3};
use rapier3d::prelude::Pose;

use super::{ground, kinematics, MotionClip};
use crate::sim::CharacterModel;

/// The standing clip's name.
pub const STAND: &str = "stand";

/// How far the lowered arms point out from straight down (rad).
const ARM_SPREAD: f32 = 0.2;

/// One second at 30 frames per second of the rest pose with lowered arms, looping, on the ground.
pub fn standing_clip(model: &CharacterModel) -> MotionClip {
    let bodies = &model.mjcf.bodies;
    let mut local = vec![Quat::IDENTITY; model.joints.len()];
    let rest = kinematics::body_poses(model, Pose::IDENTITY, &local);
    for name in ["L_Shoulder", "R_Shoulder"] {
        let Some(b) = bodies.iter().position(|x| x.name == name) else {
            continue;
        };
        let Some(child) = bodies.iter().position(|x| x.parent == Some(b)) else {
            continue;
        };
        let j = b - 1;
        let r = rest[b].rotation;
        let bone = (r * bodies[child].pos).normalize();
        // Down, tilted out to the arm's own side (its rest direction's sideways part).
        let out = Vec3::new(bone.x, bone.y, 0.0).normalize_or_zero();
        let target = (Vec3::NEG_Z * ARM_SPREAD.cos() + out * ARM_SPREAD.sin()).normalize();
        let turn = Quat::from_rotation_arc(bone, target);
        local[j] = (r.inverse() * turn * r).normalize();
    }
    let frames = 31;
    let joints = model.joints.len();
    let mut clip = MotionClip {
        name: STAND.into(),
        source: "the default humanoid's rest pose with the arms lowered (trainer/src/motion/standing.rs)".into(),
        frame_time: 1.0 / 30.0,
        looping: true,
        bodies: bodies.iter().map(|b| b.name.clone()).collect(),
        root_position: vec![Vec3::new(0.0, 0.0, 1.0); frames],
        root_rotation: vec![Quat::IDENTITY; frames],
        local_rotation: (0..frames * joints).map(|k| local[k % joints]).collect(),
        pd_targets: None,
        pd_path: None,
    };
    ground::settle_on_ground(model, &mut clip);
    clip
}
