//! Kinematics of a [`CharacterModel`] without a physics world: body poses from a root pose and
//! per-joint rotations, joint angles in the PD's hinge coordinates, and the lowest point of each
//! body's geoms (for ground contact).
//!
//! A joint's *local rotation* `L` is the child body's rotation relative to its rest placement on
//! the parent, in the child's MJCF frame: `child = parent * Pose(pos, quat) * L`. The simulator's
//! joint rotation (frame 2 relative to frame 1, the hinge coordinates) is
//! `q = basis^-1 * L * basis`, with `basis` the joint's hinge basis
//! ([`crate::sim::JointModel::frame2`]).

use rapier3d::glamx::{Quat, Vec3};
use rapier3d::prelude::Pose;

use crate::sim::mjcf::GeomShape;
use crate::sim::CharacterModel;

/// World poses of every body for a root (body 0) world pose and one local rotation per joint
/// (`local[j]` moves body `j + 1`).
///
/// # Panics
/// When `local` has another length than the model's joints.
pub fn body_poses(model: &CharacterModel, root: Pose, local: &[Quat]) -> Vec<Pose> {
    assert_eq!(
        local.len(),
        model.joints.len(),
        "one local rotation per joint"
    );
    let bodies = &model.mjcf.bodies;
    let mut poses: Vec<Pose> = Vec::with_capacity(bodies.len());
    poses.push(root);
    for (j, joint) in model.joints.iter().enumerate() {
        let b = &bodies[joint.child];
        let pose =
            poses[joint.parent] * Pose::from_parts(b.pos, b.quat) * Pose::from_rotation(local[j]);
        poses.push(pose);
    }
    poses
}

/// The local rotation of every joint from the world poses of every body (inverse of
/// [`body_poses`] for the rotations).
pub fn local_rotations(model: &CharacterModel, poses: &[Pose]) -> Vec<Quat> {
    let bodies = &model.mjcf.bodies;
    model
        .joints
        .iter()
        .map(|joint| {
            let rest = poses[joint.parent].rotation * bodies[joint.child].quat;
            (rest.inverse() * poses[joint.child].rotation).normalize()
        })
        .collect()
}

/// The joint's rotation in its hinge coordinates (what the simulator's PD compares).
pub fn joint_rotation(model: &CharacterModel, joint: usize, local: Quat) -> Quat {
    let basis = model.joints[joint].frame2.rotation;
    (basis.inverse() * local * basis).normalize()
}

/// The local rotation of a joint rotation given in hinge coordinates (inverse of
/// [`joint_rotation`]).
pub fn local_from_joint_rotation(model: &CharacterModel, joint: usize, q: Quat) -> Quat {
    let basis = model.joints[joint].frame2.rotation;
    (basis * q * basis.inverse()).normalize()
}

/// The hinge angles of every joint (the simulator's target angles: 69 for SMPL).
pub fn joint_angles(model: &CharacterModel, local: &[Quat]) -> Vec<f32> {
    let mut out = Vec::with_capacity(model.num_dofs());
    for (j, &l) in local.iter().enumerate() {
        let joint = &model.joints[j];
        out.extend_from_slice(
            &joint.angles_from_rotation(joint_rotation(model, j, l))[..joint.dofs],
        );
    }
    out
}

/// The local rotation of every joint for hinge angles in action order (inverse of
/// [`joint_angles`] where the angles make a rotation back).
pub fn local_from_angles(model: &CharacterModel, angles: &[f32]) -> Vec<Quat> {
    (model.joints.iter().enumerate())
        .map(|(j, joint)| {
            let mut q = [0.0; 3];
            q[..joint.dofs]
                .copy_from_slice(&angles[joint.dof_offset..joint.dof_offset + joint.dofs]);
            local_from_joint_rotation(model, j, joint.rotation_from_angles(q))
        })
        .collect()
}

/// The toes: the foot bodies without a foot child (`L_Toe`, `R_Toe` on SMPL).
pub fn toes(model: &CharacterModel) -> Vec<usize> {
    let bodies = &model.mjcf.bodies;
    (0..bodies.len())
        .filter(|&b| model.is_foot[b] && !bodies.iter().any(|c| c.parent == Some(b)))
        .collect()
}

/// How far each hinge angle lies outside the model's joint range (0 inside), per degree of
/// freedom.
pub fn range_excess(model: &CharacterModel, angles: &[f32]) -> Vec<f32> {
    angles
        .iter()
        .enumerate()
        .map(|(i, &a)| {
            let [lo, hi] = model.joints[i / 3].range[i % 3];
            (lo - a).max(a - hi).max(0.0)
        })
        .collect()
}

/// The angular velocity (world frame, rad/s) that turns rotation `a` into `b` in `dt` seconds
/// (the shorter way round).
pub fn angular_velocity(a: Quat, b: Quat, dt: f32) -> Vec3 {
    let dq = (b * a.inverse()).normalize();
    let dq = if dq.w < 0.0 { -dq } else { dq };
    let (axis, angle) = dq.to_axis_angle();
    axis * angle / dt
}

/// The lowest world z of each body's geoms (`f32::INFINITY` for a body without geoms).
pub fn lowest_points(model: &CharacterModel, poses: &[Pose]) -> Vec<f32> {
    (0..poses.len())
        .map(|b| lowest_point(model, b, poses[b]).map_or(f32::INFINITY, |p| p.z))
        .collect()
}

/// The lowest world point of body `b`'s geoms with the body at `pose` (None without geoms).
pub fn lowest_point(model: &CharacterModel, b: usize, pose: Pose) -> Option<Vec3> {
    model.mjcf.bodies[b]
        .geoms
        .iter()
        .map(|g| support_below(g.shape, pose * Pose::from_parts(g.pos, g.quat)))
        .min_by(|a, b| a.z.total_cmp(&b.z))
}

/// The lowest point of body `b`'s geoms at pose `here`, and the velocity of that material point
/// of the body by central differences between its poses `before` and `after`, `dt` seconds
/// apart (None without geoms). Its horizontal part on the ground is the body's skating speed.
pub fn lowest_point_velocity(
    model: &CharacterModel,
    b: usize,
    [before, here, after]: [Pose; 3],
    dt: f32,
) -> Option<(Vec3, Vec3)> {
    let point = lowest_point(model, b, here)?;
    let local = here.inverse() * point;
    Some((point, (after * local - before * local) / dt))
}

/// The lowest world point of one shape placed at `frame`.
fn support_below(shape: GeomShape, frame: Pose) -> Vec3 {
    let c = frame.translation;
    let r = frame.rotation;
    // Each local axis, pointed so that it goes down (or sideways).
    let down = |axis: Vec3| {
        let w = r * axis;
        if w.z > 0.0 {
            -w
        } else {
            w
        }
    };
    match shape {
        GeomShape::Sphere { radius } => c - Vec3::Z * radius,
        GeomShape::Capsule {
            radius,
            half_length,
        } => c + down(Vec3::Z) * half_length - Vec3::Z * radius,
        GeomShape::Box { half_extents: h } => {
            c + down(Vec3::X) * h[0] + down(Vec3::Y) * h[1] + down(Vec3::Z) * h[2]
        }
    }
}

/// The deepest overlap between the geoms of two bodies that the simulator lets collide (every
/// pair but a joint's parent and child) with the bodies at `poses`: its depth (m, 0 when none
/// overlap) and the two bodies. A reference that puts a hand inside the chest asks for a pose
/// the simulated character cannot take.
pub fn self_penetration(model: &CharacterModel, poses: &[Pose]) -> (f32, usize, usize) {
    overlap_between(model, poses, &|_, _| true)
}

/// [`self_penetration`] of the body pairs `pair(a, b)` accepts (`a < b`) only.
pub fn overlap_between(
    model: &CharacterModel,
    poses: &[Pose],
    pair: &dyn Fn(usize, usize) -> bool,
) -> (f32, usize, usize) {
    use rapier3d::parry::query;
    use rapier3d::parry::shape::{Ball, Capsule, Cuboid, Shape};
    let placed: Vec<Vec<(Pose, Box<dyn Shape>)>> = model
        .mjcf
        .bodies
        .iter()
        .zip(poses)
        .map(|(b, &pose)| {
            b.geoms
                .iter()
                .map(|g| {
                    let shape: Box<dyn Shape> = match g.shape {
                        GeomShape::Sphere { radius } => Box::new(Ball::new(radius)),
                        GeomShape::Capsule {
                            radius,
                            half_length,
                        } => Box::new(Capsule::new_z(half_length, radius)),
                        GeomShape::Box { half_extents } => {
                            Box::new(Cuboid::new(Vec3::from(half_extents)))
                        }
                    };
                    (pose * Pose::from_parts(g.pos, g.quat), shape)
                })
                .collect()
        })
        .collect();
    let jointed = |a: usize, b: usize| {
        model
            .joints
            .iter()
            .any(|j| (j.parent, j.child) == (a, b) || (j.parent, j.child) == (b, a))
    };
    let mut worst = (0f32, 0, 0);
    for a in 0..placed.len() {
        for b in a + 1..placed.len() {
            if jointed(a, b) || !pair(a, b) {
                continue;
            }
            for (pa, sa) in &placed[a] {
                for (pb, sb) in &placed[b] {
                    if let Ok(Some(c)) = query::contact(pa, sa.as_ref(), pb, sb.as_ref(), 0.0) {
                        if -c.dist > worst.0 {
                            worst = (-c.dist, a, b);
                        }
                    }
                }
            }
        }
    }
    worst
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::{SimConfig, World};

    fn model() -> std::sync::Arc<CharacterModel> {
        CharacterModel::default_humanoid()
    }

    #[test]
    fn the_rest_pose_is_the_model_rest_pose() {
        let m = model();
        let poses = body_poses(&m, m.rest_poses[0], &vec![Quat::IDENTITY; m.joints.len()]);
        for (b, (p, r)) in poses.iter().zip(&m.rest_poses).enumerate() {
            assert!((p.translation - r.translation).length() < 1e-6, "body {b}");
            assert!(p.rotation.angle_between(r.rotation) < 1e-5, "body {b}");
        }
        // The default humanoid stands with its soles on the ground (z = 0) at rest.
        let low = lowest_points(&m, &poses);
        let sole = low.iter().copied().fold(f32::INFINITY, f32::min);
        assert!(sole.abs() < 0.01, "lowest point at rest: {sole}");
    }

    /// Angles -> local rotations -> body poses, placed into a physics world: the simulator
    /// reads back the same joint angles, so the two conventions agree.
    #[test]
    fn joint_angles_agree_with_the_simulator() {
        let m = model();
        let angles: Vec<f32> = (0..m.num_dofs())
            .map(|i| 0.5 * ((i as f32 * 1.7).sin()))
            .collect();
        let local: Vec<Quat> = (0..m.joints.len())
            .map(|j| {
                let q = m.joints[j].rotation_from_angles([
                    angles[3 * j],
                    angles[3 * j + 1],
                    angles[3 * j + 2],
                ]);
                local_from_joint_rotation(&m, j, q)
            })
            .collect();
        let back = joint_angles(&m, &local);
        for (a, b) in angles.iter().zip(&back) {
            assert!((a - b).abs() < 1e-4, "{a} vs {b}");
        }
        let root = Pose::from_parts(Vec3::new(0.3, -0.2, 1.5), Quat::from_rotation_z(0.7));
        let poses = body_poses(&m, root, &local);
        let mut world = World::new(m.clone(), SimConfig::default(), &[]);
        world.set_kinematic_state(&poses, None);
        for (i, (a, b)) in angles.iter().zip(world.joint_angles()).enumerate() {
            assert!((a - b).abs() < 1e-4, "dof {i}: {a} vs {b}");
        }
        let again = local_rotations(&m, &poses);
        for (a, b) in local.iter().zip(&again) {
            assert!(a.angle_between(*b) < 1e-4);
        }
    }
}
