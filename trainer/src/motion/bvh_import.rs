//! BVH motion (CMU-style skeletons, or our own exports) retargeted to our SMPL humanoid.
//!
//! The BVH file's axes are read off its rest pose: up is +Y (the format's convention), left
//! points from the right hip joint to the left one, forward is left x up. Retargeting works on
//! world rotations as the DeepMimic importer's does: each mapped BVH joint's rotation from its
//! rest pose is given to the matching SMPL body, after aligning the two rest poses bone by bone
//! (the rotation taking our rest bone direction to the BVH's; so an A-pose or a T-pose source
//! both work). Unmapped SMPL bodies stay at rest relative to their parents. The root path is
//! scaled by the ratio of the leg lengths, and the clip is put on the ground
//! ([`super::ground`]).

use anyhow::{bail, ensure, Context, Result};
use glam::{DQuat, DVec3};
use rapier3d::glamx::{Quat, Vec3};
use rapier3d::prelude::Pose;

use super::clip::MotionClip;
use super::kinematics;
use crate::export::Bvh;
use crate::sim::CharacterModel;

/// SMPL body -> joint of the CMU motion-capture database's BVH conversions.
pub const CMU_MAPPING: [(&str, &str); 22] = [
    ("Pelvis", "Hips"),
    ("L_Hip", "LeftUpLeg"),
    ("L_Knee", "LeftLeg"),
    ("L_Ankle", "LeftFoot"),
    ("L_Toe", "LeftToeBase"),
    ("R_Hip", "RightUpLeg"),
    ("R_Knee", "RightLeg"),
    ("R_Ankle", "RightFoot"),
    ("R_Toe", "RightToeBase"),
    ("Torso", "LowerBack"),
    ("Spine", "Spine"),
    ("Chest", "Spine1"),
    ("Neck", "Neck"),
    ("Head", "Head"),
    ("L_Thorax", "LeftShoulder"),
    ("L_Shoulder", "LeftArm"),
    ("L_Elbow", "LeftForeArm"),
    ("L_Wrist", "LeftHand"),
    ("R_Thorax", "RightShoulder"),
    ("R_Shoulder", "RightArm"),
    ("R_Elbow", "RightForeArm"),
    ("R_Wrist", "RightHand"),
];

/// The mapping to use for `bvh`: SMPL's own names when the file has them (our exports), else
/// [`CMU_MAPPING`] for the names the file has. Fails when the file has neither a pelvis and both
/// legs under SMPL names nor under CMU names.
pub fn mapping_for(model: &CharacterModel, bvh: &Bvh) -> Result<Vec<(String, String)>> {
    let has = |n: &str| bvh.joints.iter().any(|j| j.name == n);
    let smpl: Vec<(String, String)> = model
        .mjcf
        .bodies
        .iter()
        .filter(|b| has(&b.name))
        .map(|b| (b.name.clone(), b.name.clone()))
        .collect();
    let cmu: Vec<(String, String)> = CMU_MAPPING
        .iter()
        .filter(|(_, j)| has(j))
        .map(|(b, j)| (b.to_string(), j.to_string()))
        .collect();
    let complete = |m: &[(String, String)]| {
        [
            "Pelvis", "L_Hip", "L_Knee", "L_Ankle", "R_Hip", "R_Knee", "R_Ankle",
        ]
        .iter()
        .all(|b| m.iter().any(|(x, _)| x == b))
    };
    if complete(&smpl) {
        Ok(smpl)
    } else if complete(&cmu) {
        Ok(cmu)
    } else {
        bail!(
            "the BVH skeleton has neither SMPL nor CMU joint names for the pelvis and both legs (joints: {})",
            bvh.joints.iter().map(|j| j.name.as_str()).collect::<Vec<_>>().join(", ")
        )
    }
}

fn f32q(q: DQuat) -> Quat {
    Quat::from_xyzw(q.x as f32, q.y as f32, q.z as f32, q.w as f32).normalize()
}

fn f32v(v: DVec3) -> Vec3 {
    Vec3::new(v.x as f32, v.y as f32, v.z as f32)
}

/// Retargets `bvh` to `model`, resampled at `rate` frames per second (the clip does not loop).
pub fn retarget(
    model: &CharacterModel,
    bvh: &Bvh,
    name: &str,
    source: &str,
    rate: f32,
) -> Result<MotionClip> {
    ensure!(
        rate.is_finite() && rate > 0.0,
        "frame rate {rate} must be positive"
    );
    ensure!(
        bvh.frames.len() >= 2,
        "the BVH file has {} frames; at least 2 needed",
        bvh.frames.len()
    );
    ensure!(
        bvh.frame_time > 0.0,
        "the BVH frame time {} must be positive",
        bvh.frame_time
    );
    let mapping = mapping_for(model, bvh)?;
    let bodies = &model.mjcf.bodies;
    let joint = |n: &str| bvh.joints.iter().position(|j| j.name == n);
    let body = |n: &str| bodies.iter().position(|b| b.name == n);
    let source_of: Vec<Option<usize>> = bodies
        .iter()
        .map(|b| {
            mapping
                .iter()
                .find(|(x, _)| *x == b.name)
                .and_then(|(_, j)| joint(j))
        })
        .collect();
    let src = |b: &str| -> Result<usize> {
        body(b)
            .and_then(|i| source_of[i])
            .with_context(|| format!("no BVH joint for {b}"))
    };
    // The rest pose: every rotation channel at zero.
    let mut rest_frame = bvh.frames[0].clone();
    for j in &bvh.joints {
        for (k, ch) in j.channels.iter().enumerate() {
            use crate::export::BvhChannel::*;
            if matches!(ch, Xrotation | Yrotation | Zrotation) {
                rest_frame[j.first_channel + k] = 0.0;
            }
        }
    }
    let rest = Bvh {
        joints: bvh.joints.clone(),
        frame_time: bvh.frame_time,
        frames: vec![rest_frame],
    }
    .forward_kinematics(0);
    // The file's axes: up +Y, left from the right hip to the left one.
    let up = DVec3::Y;
    let left = rest[src("L_Hip")?].position - rest[src("R_Hip")?].position;
    let left = (left - up * left.dot(up)).normalize_or_zero();
    ensure!(
        left != DVec3::ZERO,
        "the BVH rest pose's hips do not lie side by side"
    );
    let forward = left.cross(up);
    // Rows: our x (forward), y (left), z (up) in the file's coordinates.
    let to_ours = f32q(DQuat::from_mat3(
        &glam::DMat3::from_cols(forward, left, up).transpose(),
    ));
    let axes = |v: DVec3| to_ours * f32v(v);
    let turn = |q: DQuat| to_ours * f32q(q) * to_ours.inverse();

    // Rest alignment per mapped body: our rest bone direction to the file's.
    let first_child = |b: usize| (0..bodies.len()).find(|&c| bodies[c].parent == Some(b));
    let align: Vec<Quat> = (0..bodies.len())
        .map(|b| {
            let (Some(s), Some(c)) = (source_of[b], first_child(b)) else {
                return Quat::IDENTITY;
            };
            let Some(sc) = source_of[c] else {
                return Quat::IDENTITY;
            };
            let ours = model.rest_poses[c].translation - model.rest_poses[b].translation;
            let theirs = axes(rest[sc].position - rest[s].position);
            if b == 0 || ours.length() < 1e-6 || theirs.length() < 1e-6 {
                Quat::IDENTITY
            } else {
                Quat::from_rotation_arc(ours.normalize(), theirs.normalize())
            }
        })
        .collect();

    let leg = |h: &str, a: &str| -> Result<f64> {
        Ok((rest[src(h)?].position - rest[src(a)?].position).length())
    };
    let theirs_leg = leg("L_Hip", "L_Ankle")?;
    let ours_leg = (model.rest_poses[body("L_Hip").context("no L_Hip")?].translation
        - model.rest_poses[body("L_Ankle").context("no L_Ankle")?].translation)
        .length();
    ensure!(theirs_leg > 0.0, "the BVH leg has zero length");
    let scale = ours_leg / theirs_leg as f32;

    let mut root_position = Vec::with_capacity(bvh.frames.len());
    let mut root_rotation = Vec::with_capacity(bvh.frames.len());
    let mut local_rotation = Vec::new();
    for f in 0..bvh.frames.len() {
        let poses = bvh.forward_kinematics(f);
        let mut world: Vec<Quat> = Vec::with_capacity(bodies.len());
        for b in 0..bodies.len() {
            let rest_world = model.rest_poses[b].rotation;
            let w = match (source_of[b], bodies[b].parent) {
                (Some(s), _) => turn(poses[s].rotation) * align[b] * rest_world,
                (None, Some(p)) => world[p] * bodies[b].quat,
                (None, None) => bail!("no BVH joint for the root body {}", bodies[b].name),
            };
            world.push(w.normalize());
        }
        let frame: Vec<Pose> = world.iter().map(|&r| Pose::from_rotation(r)).collect();
        local_rotation.extend(kinematics::local_rotations(model, &frame));
        root_position.push(axes(poses[source_of[0].context("no root joint")?].position) * scale);
        root_rotation.push(world[0]);
    }
    let raw = MotionClip {
        name: name.to_string(),
        source: source.to_string(),
        frame_time: bvh.frame_time as f32,
        looping: false,
        bodies: bodies.iter().map(|b| b.name.clone()).collect(),
        root_position,
        root_rotation,
        local_rotation,
        pd_targets: None,
        pd_path: None,
    };
    super::finish_retargeting(model, raw.resampled(rate))
}
