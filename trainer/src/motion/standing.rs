//! A standing clip made from the humanoid itself: the rest pose with the arms lowered to the
//! sides, held still and put on the ground. The motion-capture clips have no idle stance, and a
//! BFM must stand still when its prompt is empty (the Track task gives this clip no prompt).

use rapier3d::glamx::{Quat, Vec3};
use rapier3d::prelude::Pose;

use tasktokens_runtime::format::StandingPose;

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

/// The standing clip's pose as a BFM file carries it ([`StandingPose`]): its joint angles in
/// action order and its pelvis height. The error says why a character's standing pose cannot be
/// given that way (a pelvis that is not upright, angles that do not make the pose back).
pub fn standing_pose(model: &CharacterModel) -> anyhow::Result<StandingPose> {
    let (root, local) = standing_clip(model).sample(0.0);
    let tilt = root.rotation.angle_between(Quat::IDENTITY);
    anyhow::ensure!(
        tilt < 1e-4,
        "the standing clip's pelvis is turned {tilt} rad from the character file's: a standing pose is upright"
    );
    let joint_angles = kinematics::joint_angles(model, &local);
    // The angles must make the pose again (they are what a physics engine is given).
    let back = kinematics::local_from_angles(model, &joint_angles);
    for (j, (made, want)) in back.iter().zip(&local).enumerate() {
        let err = made.angle_between(*want);
        anyhow::ensure!(
            err < 1e-3,
            "joint {j}'s standing rotation is not made by its hinge angles ({err} rad off)"
        );
    }
    Ok(StandingPose {
        pelvis_height: root.translation.z,
        joint_angles,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_standing_pose_puts_the_feet_on_the_ground_and_lowers_only_the_arms() {
        let model = CharacterModel::default_humanoid();
        let pose = standing_pose(&model).unwrap();
        assert_eq!(pose.joint_angles.len(), model.num_dofs());
        // Rebuilt from the angles alone, the lowest body point is on the ground.
        let local = kinematics::local_from_angles(&model, &pose.joint_angles);
        let root = Pose::from_parts(Vec3::new(0.0, 0.0, pose.pelvis_height), Quat::IDENTITY);
        let poses = kinematics::body_poses(&model, root, &local);
        let low =
            (kinematics::lowest_points(&model, &poses).into_iter()).fold(f32::INFINITY, f32::min);
        assert!(low.abs() < 2e-3, "lowest point {low} m");
        // Only the shoulders move; the arms hang down.
        let bodies = &model.mjcf.bodies;
        for (j, joint) in model.joints.iter().enumerate() {
            let name = &bodies[j + 1].name;
            let moved =
                (0..joint.dofs).any(|d| pose.joint_angles[joint.dof_offset + d].abs() > 1e-6);
            assert_eq!(moved, name.ends_with("_Shoulder"), "{name}");
        }
        let hand = bodies.iter().position(|b| b.name == "R_Hand").unwrap();
        let pelvis = poses[0].translation.z;
        assert!(
            poses[hand].translation.z < pelvis,
            "the hand hangs below the pelvis"
        );
    }
}
