//! The character: an MJCF humanoid as rapier rigid bodies joined by spherical impulse joints,
//! with our own PD controller (see [`PdMode`]).
//!
//! Each non-root body hangs from its parent by one spherical impulse joint whose frames are
//! laid out so that the joint's relative rotation is `Rx(q0) Ry(q1) Rz(q2)` in the coordinates
//! of the three MJCF hinge axes (the hinges applied in file order, each in the frame left by the
//! previous one). PD targets are joint rotations built the same way from the 69 target angles.

use std::sync::Arc;

use rapier3d::glamx::{EulerRot, Quat, Vec3};
use rapier3d::prelude::*;

use super::mjcf::{BodyDef, GeomShape, MjcfError, MjcfModel};
use tasktokens_runtime::config::SMPL_BODY_NAMES;

/// How far (m) the rest pose's lowest foot point may lie from the ground before the spawn height
/// is corrected ([`CharacterModel::from_mjcf`]).
pub const SPAWN_TOLERANCE: f32 = 1e-3;

/// The default humanoid shipped with the trainer (`trainer/assets/humanoid.xml`).
pub const DEFAULT_HUMANOID_MJCF: &str = include_str!("../../assets/humanoid.xml");

/// How the per-DoF PD torques reach rapier's solver.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PdMode {
    /// Our implicit (stable) PD on the true relative rotation error, applied through the
    /// joint's velocity motors: per axis `v* = kp e / (kp h + kd)` with motor damping
    /// `kp h + kd` (force-based), which is exactly `tau = kp (e - h w') - kd w'` solved
    /// implicitly by the constraint solver (w' = end-of-step velocity). The default.
    ImplicitVelocityMotor,
    /// rapier's stock position motors (`set_motor_position`, force-based) with rapier's own
    /// angle measure. Kept for comparison; they do not track under load.
    StockPositionMotor,
}

/// Simulation settings of a character world.
#[derive(Clone, Debug, PartialEq)]
pub struct SimConfig {
    /// Physics time step (s). docs/SIMULATOR.md: 1/120.
    pub dt: f32,
    /// Physics steps per control step. docs/SIMULATOR.md: 4 (30 Hz control).
    pub steps_per_control: usize,
    /// rapier's `num_solver_iterations` (its TGS substeps per physics step).
    pub solver_iterations: usize,
    /// rapier's `num_internal_pgs_iterations`.
    pub pgs_iterations: usize,
    /// rapier's `warmstart_joints` (joint impulses carried over between steps).
    pub warmstart_joints: bool,
    /// How the PD torques are applied.
    pub pd_mode: PdMode,
    /// Add each joint's armature to the child body's principal inertia.
    pub armature_as_inertia: bool,
    /// Scale applied to every kp and kd read from the file.
    pub gain_scale: f32,
    /// Carry each joint's PD torque over to the next step as an external torque pair (our
    /// warm start of the motors; see [`Character::feedforward`]).
    pub feedforward: bool,
    /// Fix the root body in place (for PD tests).
    pub pin_root: bool,
    /// Ground friction coefficient (the effective coefficient against the character).
    pub ground_friction: f32,
    /// Ground restitution.
    pub ground_restitution: f32,
    /// Gravity (m/s^2), z up.
    pub gravity: [f32; 3],
    /// Strength of the virtual assistant (0 = off, 1 = full): a pretraining curriculum aid
    /// that holds the pelvis upright and pulls it towards the task's assist velocity
    /// ([`crate::sim::World::set_assist_velocity`]). Never on in evaluation.
    pub assist: f32,
}

impl Default for SimConfig {
    fn default() -> Self {
        SimConfig {
            dt: 1.0 / 120.0,
            steps_per_control: 4,
            solver_iterations: 4,
            pgs_iterations: 3,
            warmstart_joints: true,
            pd_mode: PdMode::ImplicitVelocityMotor,
            armature_as_inertia: true,
            gain_scale: 1.0,
            feedforward: true,
            pin_root: false,
            ground_friction: 1.0,
            ground_restitution: 0.0,
            gravity: [0.0, 0.0, -9.81],
            assist: 0.0,
        }
    }
}

impl SimConfig {
    /// rapier's integration parameters for these settings (CCD off).
    pub fn integration_parameters(&self) -> IntegrationParameters {
        IntegrationParameters {
            dt: self.dt,
            num_solver_iterations: self.solver_iterations,
            num_internal_pgs_iterations: self.pgs_iterations,
            warmstart_joints: self.warmstart_joints,
            max_ccd_substeps: 0,
            ..IntegrationParameters::default()
        }
    }

    /// Whether the feed-forward warm start is active (only with our implicit PD).
    pub fn uses_feedforward(&self) -> bool {
        self.feedforward && self.pd_mode == PdMode::ImplicitVelocityMotor
    }
}

/// One joint of the character model (between body `child` and its parent).
#[derive(Clone, Debug)]
pub struct JointModel {
    /// Parent body index.
    pub parent: usize,
    /// Child body index.
    pub child: usize,
    /// Joint frame on the parent (child's rest offset times the hinge basis).
    pub frame1: Pose,
    /// Joint frame on the child (the hinge basis).
    pub frame2: Pose,
    /// Sign of the third hinge relative to the right-handed basis (+1 or -1).
    pub third_sign: f32,
    /// kp per hinge.
    pub kp: [f32; 3],
    /// kd per hinge.
    pub kd: [f32; 3],
    /// Limits per hinge (radians).
    pub range: [[f32; 2]; 3],
    /// Armature per hinge.
    pub armature: [f32; 3],
}

impl JointModel {
    /// The joint rotation (frame2 relative to frame1) for three hinge angles.
    pub fn rotation_from_angles(&self, q: [f32; 3]) -> Quat {
        Quat::from_euler(EulerRot::XYZ, q[0], q[1], self.third_sign * q[2])
    }

    /// The three hinge angles of a joint rotation (inverse of [`Self::rotation_from_angles`]).
    pub fn angles_from_rotation(&self, r: Quat) -> [f32; 3] {
        let (a, b, c) = r.to_euler(EulerRot::XYZ);
        [a, b, self.third_sign * c]
    }
}

/// An immutable character description, shared by all worlds.
#[derive(Clone, Debug)]
pub struct CharacterModel {
    /// The parsed MJCF.
    pub mjcf: MjcfModel,
    /// Joints, one per non-root body, in body order (joint `i` moves body `i + 1`).
    pub joints: Vec<JointModel>,
    /// Rest (zero-angle) world pose of each body: the root at its file position, raised or
    /// lowered so that the lowest foot geom touches the ground (see [`CharacterModel::from_mjcf`]).
    pub rest_poses: Vec<Pose>,
    /// Whether each body is a foot (ankle or toe), excluded from fall contacts.
    pub is_foot: Vec<bool>,
    /// Termination height of each body (docs/SIMULATOR.md: 0.15 m, Head 0.3 m).
    pub fall_height: Vec<f32>,
    /// Index of the head body.
    pub head: usize,
}

impl CharacterModel {
    /// The shipped default humanoid.
    pub fn default_humanoid() -> Arc<Self> {
        Arc::new(
            Self::from_mjcf_str(DEFAULT_HUMANOID_MJCF).expect("the shipped humanoid.xml is valid"),
        )
    }

    /// Builds a character from MJCF text. The body names and order must be the SMPL ones.
    pub fn from_mjcf_str(text: &str) -> Result<Self, MjcfError> {
        Self::from_mjcf(MjcfModel::parse(text)?)
    }

    /// Builds a character from a parsed MJCF model (SMPL names and order required).
    ///
    /// The spawn height comes from the model, not from the file's root position: the rest pose
    /// is moved up or down so that its lowest foot geom touches the ground (z = 0), unless it
    /// already lies within [`SPAWN_TOLERANCE`] of it. MJCF files place their root in their own
    /// frame (ProtoMotions' `smpl_humanoid.xml` at z 0.028, inside the ground).
    pub fn from_mjcf(mjcf: MjcfModel) -> Result<Self, MjcfError> {
        for b in mjcf.bodies.iter().skip(1) {
            check_spherical_joint(b)?;
        }
        let names: Vec<&str> = mjcf.bodies.iter().map(|b| b.name.as_str()).collect();
        if names != SMPL_BODY_NAMES {
            let first = names
                .iter()
                .zip(SMPL_BODY_NAMES.iter())
                .position(|(a, b)| a != b)
                .unwrap_or(names.len().min(SMPL_BODY_NAMES.len()));
            let found = names
                .get(first)
                .map_or("no body".to_string(), |n| format!("{n:?}"));
            let want = SMPL_BODY_NAMES
                .get(first)
                .map_or("no body".to_string(), |n| format!("{n:?}"));
            return Err(MjcfError::new(
                "worldbody",
                None,
                mjcf.bodies.get(first).map(|b| b.line),
                format!(
                    "the character must be the 24 SMPL bodies in docs/C_API.md order; body {first} is {found} where {want} is expected ({} bodies found: {:?})",
                    names.len(),
                    names
                ),
            ));
        }
        let mut joints = Vec::new();
        let mut rest_poses: Vec<Pose> = Vec::new();
        for (i, b) in mjcf.bodies.iter().enumerate() {
            let local = Pose::from_parts(b.pos, b.quat);
            let world = match b.parent {
                None => local,
                Some(p) => rest_poses[p] * local,
            };
            rest_poses.push(world);
            let Some(parent) = b.parent else { continue };
            let a0 = b.hinges[0].axis;
            let a1 = b.hinges[1].axis;
            let a2 = a0.cross(a1);
            let third_sign = a2.dot(b.hinges[2].axis).signum();
            let basis = Quat::from_mat3(&rapier3d::glamx::Mat3::from_cols(a0, a1, a2)).normalize();
            let h = |f: &dyn Fn(&super::mjcf::HingeDef) -> f32| -> [f32; 3] {
                [f(&b.hinges[0]), f(&b.hinges[1]), f(&b.hinges[2])]
            };
            let range =
                [0, 1, 2].map(|k| b.hinges[k].range.unwrap_or([-f32::INFINITY, f32::INFINITY]));
            joints.push(JointModel {
                parent,
                child: i,
                frame1: Pose::from_parts(b.pos, b.quat * basis),
                frame2: Pose::from_parts(Vec3::ZERO, basis),
                third_sign,
                kp: h(&|j| j.stiffness),
                kd: h(&|j| j.damping),
                range,
                armature: h(&|j| j.armature),
            });
        }
        let is_foot = names
            .iter()
            .map(|n| n.ends_with("Ankle") || n.ends_with("Toe"))
            .collect();
        let head = names.iter().position(|n| *n == "Head").unwrap_or(13);
        let fall_height = (0..names.len())
            .map(|i| if i == head { 0.3 } else { 0.15 })
            .collect();
        let mut model = CharacterModel {
            mjcf,
            joints,
            rest_poses,
            is_foot,
            fall_height,
            head,
        };
        let lowest_foot = model.lowest_foot_point(&model.rest_poses);
        if !lowest_foot.is_finite() {
            return Err(MjcfError::new(
                "geom",
                None,
                None,
                "the feet (the Ankle and Toe bodies) have no geoms to stand on",
            ));
        }
        if lowest_foot.abs() > SPAWN_TOLERANCE {
            for pose in &mut model.rest_poses {
                pose.translation.z -= lowest_foot;
            }
        }
        Ok(model)
    }

    /// The lowest world z of the feet's geoms (the Ankle and Toe bodies) with the bodies at
    /// `poses`; infinite when the feet have no geoms.
    pub fn lowest_foot_point(&self, poses: &[Pose]) -> f32 {
        crate::motion::kinematics::lowest_points(self, poses)
            .into_iter()
            .zip(&self.is_foot)
            .filter(|(_, &foot)| foot)
            .map(|(z, _)| z)
            .fold(f32::INFINITY, f32::min)
    }

    /// Number of bodies.
    pub fn num_bodies(&self) -> usize {
        self.mjcf.bodies.len()
    }

    /// The character's skeleton as a BFM file records it: body names, parents and joint
    /// degrees of freedom in body order, SMPL's conditioning bodies and head.
    pub fn skeleton(&self) -> tasktokens_runtime::config::Skeleton {
        let mut s = tasktokens_runtime::config::Skeleton::smpl();
        s.bodies = self
            .mjcf
            .bodies
            .iter()
            .map(|b| tasktokens_runtime::config::BodySpec {
                name: b.name.clone(),
                parent: b.parent,
                dofs: b.hinges.len(),
            })
            .collect();
        s
    }

    /// Number of action values (3 per joint).
    pub fn num_dofs(&self) -> usize {
        3 * self.joints.len()
    }
}

/// Checks that a non-root body's hinges make one spherical joint: exactly three, mutually
/// orthogonal (the simulator drives each body as one 3-dof joint).
fn check_spherical_joint(b: &BodyDef) -> Result<(), MjcfError> {
    let label = format!("body \"{}\"", b.name);
    if b.hinges.len() != 3 {
        return Err(MjcfError::new(
            &label,
            None,
            Some(b.line),
            format!(
                "has {} hinge joints; the simulator needs exactly 3 mutually orthogonal hinges per non-root body (1-dof knees and fixed hands are not supported yet)",
                b.hinges.len()
            ),
        ));
    }
    let [a, c, d] = [b.hinges[0].axis, b.hinges[1].axis, b.hinges[2].axis];
    if a.dot(c).abs() > 1e-3 || a.dot(d).abs() > 1e-3 || c.dot(d).abs() > 1e-3 {
        return Err(MjcfError::new(
            &label,
            None,
            Some(b.line),
            "the 3 hinge axes must be mutually orthogonal",
        ));
    }
    Ok(())
}

/// User-data tag of colliders: body index + 1 for character colliders.
pub(crate) const GROUND_TAG: u128 = 0;
/// User-data tag base for scene objects.
pub(crate) const OBJECT_TAG_BASE: u128 = 1000;

/// A character instantiated in a rapier world: handles and per-step PD state.
#[derive(Clone, Debug)]
pub struct Character {
    /// Rigid body of each character body.
    pub bodies: Vec<RigidBodyHandle>,
    /// Impulse joint of each [`JointModel`].
    pub joints: Vec<ImpulseJointHandle>,
    /// Current PD target rotation of each joint (frame2 relative to frame1).
    pub targets: Vec<Quat>,
    /// Current PD target angles (3 per joint).
    pub target_angles: Vec<f32>,
    /// Per joint, the PD torque of the previous physics step (frame1 axes, N m), applied as an
    /// external torque pair so that the motors only solve for the change (our warm start).
    pub feedforward: Vec<Vec3>,
}

impl Character {
    /// Inserts the character at its rest pose transformed by `root_offset`.
    pub fn spawn(
        model: &CharacterModel,
        cfg: &SimConfig,
        root_offset: Pose,
        bodies: &mut RigidBodySet,
        colliders: &mut ColliderSet,
        joints: &mut ImpulseJointSet,
    ) -> Self {
        let mut handles = Vec::with_capacity(model.num_bodies());
        for (i, b) in model.mjcf.bodies.iter().enumerate() {
            let pose = root_offset * model.rest_poses[i];
            let ty = if i == 0 && cfg.pin_root {
                RigidBodyType::Fixed
            } else {
                RigidBodyType::Dynamic
            };
            let mut rb = RigidBodyBuilder::new(ty)
                .pose(pose)
                .can_sleep(false)
                .user_data(i as u128);
            // Mass from `<inertial>` where the file gives one (its geoms then only collide),
            // else from the geoms' densities; plus the armature as inertia where asked.
            let mut extra = b
                .inertial
                .as_ref()
                .map(|m| MassProperties::with_inertia_matrix(m.pos, m.mass, m.inertia));
            if cfg.armature_as_inertia && i > 0 {
                let arm = model.joints[i - 1].armature;
                let arm = Vec3::new(arm[0], arm[1], arm[2]);
                if arm.length() > 0.0 {
                    let a = MassProperties::new(Vec3::ZERO, 0.0, arm);
                    extra = Some(extra.map_or(a, |m| m + a));
                }
            }
            if let Some(m) = extra {
                rb = rb.additional_mass_properties(m);
            }
            let density = |g: &super::mjcf::GeomDef| {
                if b.inertial.is_some() {
                    0.0
                } else {
                    g.density
                }
            };
            let h = bodies.insert(rb.build());
            for g in &b.geoms {
                let builder = match g.shape {
                    GeomShape::Sphere { radius } => ColliderBuilder::ball(radius),
                    GeomShape::Capsule {
                        radius,
                        half_length,
                    } => ColliderBuilder::capsule_z(half_length, radius),
                    GeomShape::Box { half_extents: e } => ColliderBuilder::cuboid(e[0], e[1], e[2]),
                };
                let c = builder
                    .position(Pose::from_parts(g.pos, g.quat))
                    .density(density(g))
                    .friction(1.0)
                    .friction_combine_rule(CoefficientCombineRule::Multiply)
                    .restitution(0.0)
                    .restitution_combine_rule(CoefficientCombineRule::Max)
                    .user_data(i as u128 + 1)
                    .build();
                colliders.insert_with_parent(c, h, bodies);
            }
            // Now rather than at the first step, so that the mass is right from the start
            // (an `<inertial>` body has no collider mass to update it on insertion).
            bodies[h].recompute_mass_properties_from_colliders(colliders);
            handles.push(h);
        }
        let mut joint_handles = Vec::with_capacity(model.joints.len());
        for j in &model.joints {
            let mut builder = GenericJointBuilder::new(JointAxesMask::LIN_AXES)
                .local_frame1(j.frame1)
                .local_frame2(j.frame2)
                .contacts_enabled(false);
            for axis in [JointAxis::AngX, JointAxis::AngY, JointAxis::AngZ] {
                builder = builder
                    .motor_model(axis, MotorModel::ForceBased)
                    .motor_max_force(axis, f32::MAX);
            }
            let jh = joints.insert(handles[j.parent], handles[j.child], builder.build(), true);
            joint_handles.push(jh);
        }
        Character {
            bodies: handles,
            targets: vec![Quat::IDENTITY; model.joints.len()],
            target_angles: vec![0.0; model.num_dofs()],
            feedforward: vec![Vec3::ZERO; model.joints.len()],
            joints: joint_handles,
        }
    }

    /// Sets the PD targets from an action: angle = pi * clamp(a, -1, 1), clamped to the range.
    pub fn set_action(&mut self, model: &CharacterModel, action: &[f32]) {
        assert_eq!(action.len(), model.num_dofs(), "action length");
        for (k, j) in model.joints.iter().enumerate() {
            let mut q = [0.0; 3];
            for d in 0..3 {
                let a = action[3 * k + d];
                let a = if a.is_finite() {
                    a.clamp(-1.0, 1.0)
                } else {
                    0.0
                };
                q[d] = (std::f32::consts::PI * a).clamp(j.range[d][0], j.range[d][1]);
                self.target_angles[3 * k + d] = q[d];
            }
            self.targets[k] = j.rotation_from_angles(q);
        }
    }

    /// Sets the PD targets directly as angles (radians), clamped to the ranges.
    pub fn set_target_angles(&mut self, model: &CharacterModel, angles: &[f32]) {
        let action: Vec<f32> = angles.iter().map(|a| a / std::f32::consts::PI).collect();
        self.set_action(model, &action);
    }

    /// The current joint rotation of joint `k` (frame2 relative to frame1).
    pub fn joint_rotation(&self, model: &CharacterModel, bodies: &RigidBodySet, k: usize) -> Quat {
        let j = &model.joints[k];
        let p = bodies[self.bodies[j.parent]].rotation();
        let c = bodies[self.bodies[j.child]].rotation();
        ((*p * j.frame1.rotation).inverse() * (*c * j.frame2.rotation)).normalize()
    }

    /// The current hinge angles of all joints (69 values).
    pub fn joint_angles(&self, model: &CharacterModel, bodies: &RigidBodySet) -> Vec<f32> {
        let mut out = Vec::with_capacity(model.num_dofs());
        for k in 0..model.joints.len() {
            out.extend(model.joints[k].angles_from_rotation(self.joint_rotation(model, bodies, k)));
        }
        out
    }

    /// Largest rotation angle between each joint's rotation and its target (radians), per joint.
    pub fn tracking_errors(&self, model: &CharacterModel, bodies: &RigidBodySet) -> Vec<f32> {
        (0..model.joints.len())
            .map(|k| {
                let r = self.joint_rotation(model, bodies, k);
                quat_angle(self.targets[k] * r.inverse())
            })
            .collect()
    }

    /// Writes the motor commands of every joint for the next physics step, and applies the
    /// feed-forward torque pairs (with [`SimConfig::feedforward`]).
    pub fn apply_pd(
        &self,
        model: &CharacterModel,
        cfg: &SimConfig,
        bodies: &mut RigidBodySet,
        joints: &mut ImpulseJointSet,
    ) {
        if cfg.uses_feedforward() {
            for &h in &self.bodies {
                bodies[h].reset_torques(false);
            }
        }
        for (k, j) in model.joints.iter().enumerate() {
            let r = self.joint_rotation(model, bodies, k);
            let ff = if cfg.uses_feedforward() {
                self.feedforward[k]
            } else {
                Vec3::ZERO
            };
            if let Some(joint) = joints.get_mut(self.joints[k], false) {
                drive_joint(&mut joint.data, j, cfg, r, self.targets[k], ff);
            }
            if cfg.uses_feedforward() && ff != Vec3::ZERO {
                let f1 = *bodies[self.bodies[j.parent]].rotation() * j.frame1.rotation;
                let t = f1 * ff;
                bodies[self.bodies[j.child]].add_torque(t, false);
                bodies[self.bodies[j.parent]].add_torque(-t, false);
            }
        }
    }

    /// After a physics step: adds the motors' torques to the feed-forward torques.
    pub fn update_feedforward(&mut self, cfg: &SimConfig, joints: &ImpulseJointSet) {
        if !cfg.uses_feedforward() {
            return;
        }
        let inv_dt_sub = cfg.solver_iterations.max(1) as f32 / cfg.dt;
        for (k, &h) in self.joints.iter().enumerate() {
            if let Some(j) = joints.get(h) {
                let m = &j.data.motors;
                // A positive motor impulse turns the child about -axis relative to the parent.
                self.feedforward[k] -=
                    Vec3::new(m[3].impulse, m[4].impulse, m[5].impulse) * inv_dt_sub;
            }
        }
    }
}

/// Writes the PD motor commands of one joint whose current rotation (frame2 relative to
/// frame1) is `current` and whose target is `target`, for a physics step of `cfg.dt`.
/// `feedforward` is the part of the PD torque (frame1 axes) applied outside the motors.
pub fn drive_joint(
    joint: &mut GenericJoint,
    j: &JointModel,
    cfg: &SimConfig,
    current: Quat,
    target: Quat,
    feedforward: Vec3,
) {
    let h = cfg.dt;
    let axes = [JointAxis::AngX, JointAxis::AngY, JointAxis::AngZ];
    let kp = j.kp.map(|v| v * cfg.gain_scale);
    let kd = j.kd.map(|v| v * cfg.gain_scale);
    match cfg.pd_mode {
        PdMode::ImplicitVelocityMotor => {
            // Error rotation taking the current joint rotation to the target, in frame1.
            let e = quat_log(target * current.inverse());
            for d in 0..3 {
                let c = kp[d] * h + kd[d];
                if c > 0.0 {
                    joint.set_motor_velocity(axes[d], (kp[d] * e[d] - feedforward[d]) / c, c);
                }
            }
        }
        PdMode::StockPositionMotor => {
            let (a, b, cc) = target.to_euler(EulerRot::XYZ);
            let q = [a, b, cc];
            for d in 0..3 {
                joint.set_motor_position(axes[d], q[d], kp[d], kd[d]);
            }
        }
    }
}

/// Rotation vector (axis * angle, shortest path) of a unit quaternion.
pub fn quat_log(q: Quat) -> Vec3 {
    let q = if q.w < 0.0 { -q } else { q };
    let v = Vec3::new(q.x, q.y, q.z);
    let s = v.length();
    if s < 1e-8 {
        return v * 2.0;
    }
    let angle = 2.0 * s.atan2(q.w);
    v * (angle / s)
}

/// Rotation angle of a unit quaternion in [0, pi].
pub fn quat_angle(q: Quat) -> f32 {
    quat_log(q).length()
}
