//! The character: an MJCF humanoid as rapier rigid bodies joined by impulse joints, with our
//! own PD controller (see [`PdMode`]).
//!
//! Each non-root body hangs from its parent by one impulse joint of 3, 1 or 0 degrees of
//! freedom (its MJCF hinges: three orthogonal ones make a spherical joint, one a revolute
//! joint, none welds the body to its parent). The joint's frames are laid out so that its
//! relative rotation is `Rx(q0) Ry(q1) Rz(q2)` in the coordinates of the MJCF hinge axes (the
//! hinges applied in file order, each in the frame left by the previous one), or `Rx(q0)` about
//! a single hinge. PD targets are joint rotations built the same way from the target angles,
//! one per hinge ([`CharacterModel::num_dofs`]).

use std::sync::Arc;

use rapier3d::glamx::{EulerRot, Quat, Vec3};
use rapier3d::prelude::*;

use super::mjcf::{BodyDef, GeomShape, MjcfError, MjcfModel};
use tasktokens_runtime::config::SMPL_BODY_NAMES;

/// A body the trainer gives a meaning to: the target-pose token's conditioning bodies
/// (MaskedMimic's, in its order: [`BodyRole::CONDITIONING`]). Tasks name their prompt targets
/// and the bodies they score by role, so that they run on any character whose roles are known
/// ([`CharacterModel::body_of`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum BodyRole {
    /// The left foot (SMPL's `L_Ankle`); it and its descendants are feet.
    LeftFoot,
    /// The right foot (SMPL's `R_Ankle`).
    RightFoot,
    /// The root body (body 0, SMPL's `Pelvis`).
    Root,
    /// The head (fall height 0.3 m, the task encoders' head input).
    Head,
    /// The left hand.
    LeftHand,
    /// The right hand (Reach's hand).
    RightHand,
}

impl BodyRole {
    /// The conditioning bodies in the target-pose token's order.
    pub const CONDITIONING: [BodyRole; 6] = [
        BodyRole::LeftFoot,
        BodyRole::RightFoot,
        BodyRole::Root,
        BodyRole::Head,
        BodyRole::LeftHand,
        BodyRole::RightHand,
    ];

    /// The role's name in `--body-roles` and in MJCF site names (`left_foot`, `head`, ...).
    pub fn name(self) -> &'static str {
        match self {
            BodyRole::LeftFoot => "left_foot",
            BodyRole::RightFoot => "right_foot",
            BodyRole::Root => "root",
            BodyRole::Head => "head",
            BodyRole::LeftHand => "left_hand",
            BodyRole::RightHand => "right_hand",
        }
    }

    /// The role named `name` (see [`BodyRole::name`]).
    pub fn parse(name: &str) -> Option<Self> {
        Self::CONDITIONING.into_iter().find(|r| r.name() == name)
    }

    /// Index in [`BodyRole::CONDITIONING`].
    pub fn index(self) -> usize {
        self as usize
    }

    /// Body names that take the role when nothing names it (compared lower case without `_`,
    /// `-` and spaces), in order of preference: SMPL's names first, then common ones.
    fn usual_names(self) -> &'static [&'static str] {
        match self {
            BodyRole::LeftFoot => &["lankle", "leftankle", "leftfoot", "lfoot"],
            BodyRole::RightFoot => &["rankle", "rightankle", "rightfoot", "rfoot"],
            BodyRole::Root => &[],
            BodyRole::Head => &["head"],
            BodyRole::LeftHand => &["lhand", "lefthand", "lwrist", "leftwrist"],
            BodyRole::RightHand => &["rhand", "righthand", "rwrist", "rightwrist"],
        }
    }
}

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
    /// Whether the character's bodies collide with each other (always in training and
    /// evaluation; off only where a PD figure must not measure a limb resting on another).
    pub self_collisions: bool,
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
            self_collisions: true,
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
    /// Degrees of freedom: 3 (spherical), 1 (revolute about frame x) or 0 (welded). Only the
    /// first `dofs` entries of the per-hinge arrays below are used.
    pub dofs: usize,
    /// Index of this joint's first value in an action (the sum of the earlier joints' dofs).
    pub dof_offset: usize,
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
    /// Largest torque magnitude per hinge (N m; infinite without one): an MJCF motor's
    /// `gear x max |ctrl|` or a position actuator's `forcerange`. The hinge's motor is capped at
    /// it, and a joint with a limit is driven without the feed-forward warm start (so the cap
    /// is the whole PD torque).
    pub effort_limit: [f32; 3],
}

impl JointModel {
    /// The joint rotation (frame2 relative to frame1) for the hinge angles (the first
    /// [`Self::dofs`] entries of `q` are read).
    pub fn rotation_from_angles(&self, q: [f32; 3]) -> Quat {
        match self.dofs {
            3 => Quat::from_euler(EulerRot::XYZ, q[0], q[1], self.third_sign * q[2]),
            1 => Quat::from_rotation_x(q[0]),
            _ => Quat::IDENTITY,
        }
    }

    /// The hinge angles of a joint rotation (inverse of [`Self::rotation_from_angles`]; the
    /// entries past [`Self::dofs`] are 0). A revolute joint's angle is the rotation's twist
    /// about its axis.
    ///
    /// Every rotation has two sets of x-y-z angles, `(a, b, c)` with `|b| <= pi/2` and
    /// `(a + pi, pi - b, c + pi)`; this returns the one with the smaller sum of squares, the one
    /// nearer the rest pose. With `|b| <= pi/2` alone, a knee bent past 90 degrees about y
    /// would read as turned half round about x and z, its angles jumping by pi as it bends:
    /// the reference action of a kick would jump there, and a residual added to it would turn
    /// the other way from one step to the next.
    pub fn angles_from_rotation(&self, r: Quat) -> [f32; 3] {
        match self.dofs {
            3 => {
                let (a, b, c) = r.to_euler(EulerRot::XYZ);
                let (a, b, c) = nearer_rest_euler(a, b, c);
                [a, b, self.third_sign * c]
            }
            1 => {
                let r = if r.w < 0.0 { -r } else { r };
                [2.0 * r.x.atan2(r.w), 0.0, 0.0]
            }
            _ => [0.0; 3],
        }
    }

    /// The hinge angles (radians) a policy's action asks of this joint: its entries from
    /// [`Self::dof_offset`], in units of pi, each clamped to [-1, 1] (non-finite ones read
    /// 0) and then to the hinge's range. The entries past [`Self::dofs`] are 0.
    pub fn angles_from_action(&self, action: &[f32]) -> [f32; 3] {
        let mut q = [0.0; 3];
        for (d, q) in q.iter_mut().enumerate().take(self.dofs) {
            let a = action[self.dof_offset + d];
            let a = if a.is_finite() {
                a.clamp(-1.0, 1.0)
            } else {
                0.0
            };
            *q = (std::f32::consts::PI * a).clamp(self.range[d][0], self.range[d][1]);
        }
        q
    }

    /// Whether any hinge of the joint has an effort limit.
    pub fn is_effort_limited(&self) -> bool {
        self.effort_limit[..self.dofs].iter().any(|l| l.is_finite())
    }

    /// The rapier axes this joint's PD drives (frame-1 x, y, z for a spherical joint).
    fn driven_axes(&self) -> &'static [JointAxis] {
        const AXES: [JointAxis; 3] = [JointAxis::AngX, JointAxis::AngY, JointAxis::AngZ];
        &AXES[..self.dofs]
    }

    /// The axes rapier keeps fixed: the translations and every undriven rotation.
    fn locked_axes(&self) -> JointAxesMask {
        match self.dofs {
            3 => JointAxesMask::LIN_AXES,
            1 => JointAxesMask::LIN_AXES | JointAxesMask::ANG_Y | JointAxesMask::ANG_Z,
            _ => JointAxesMask::LOCKED_FIXED_AXES,
        }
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
    /// Whether each body is a foot (a foot role's body or one of its descendants: SMPL's ankles
    /// and toes), excluded from fall contacts.
    pub is_foot: Vec<bool>,
    /// Termination height of each body (docs/SIMULATOR.md: 0.15 m, the head 0.3 m).
    pub fall_height: Vec<f32>,
    /// The body of each [`BodyRole`], indexed by [`BodyRole::index`].
    pub roles: [usize; 6],
}

impl CharacterModel {
    /// The shipped default humanoid.
    pub fn default_humanoid() -> Arc<Self> {
        Arc::new(
            Self::from_mjcf_str(DEFAULT_HUMANOID_MJCF).expect("the shipped humanoid.xml is valid"),
        )
    }

    /// Builds a character from MJCF text, its roles found in the file ([`Self::from_mjcf`]).
    pub fn from_mjcf_str(text: &str) -> Result<Self, MjcfError> {
        Self::from_mjcf(MjcfModel::parse(text)?, &[])
    }

    /// Builds a character from a parsed MJCF model.
    ///
    /// Every non-root body has three mutually orthogonal hinges (a spherical joint), one (a
    /// revolute joint) or none (welded to its parent). Each [`BodyRole`] goes to the body that
    /// `roles` names, else to the body holding a site named for the role (`<site
    /// name="left_hand"/>`), else to the first body with one of the role's usual names
    /// (SMPL's `L_Ankle`, or `left_foot`, `LeftFoot`, ...); a role without a body is an error
    /// that says how to name one.
    ///
    /// The spawn height comes from the model, not from the file's root position: the rest pose
    /// is moved up or down so that its lowest foot geom touches the ground (z = 0), unless it
    /// already lies within [`SPAWN_TOLERANCE`] of it. MJCF files place their root in their own
    /// frame (ProtoMotions' `smpl_humanoid.xml` at z 0.028, inside the ground).
    pub fn from_mjcf(mjcf: MjcfModel, roles: &[(BodyRole, String)]) -> Result<Self, MjcfError> {
        for b in mjcf.bodies.iter().skip(1) {
            check_joint(b)?;
        }
        let roles = assign_roles(&mjcf, roles)?;
        let mut joints = Vec::new();
        let mut rest_poses: Vec<Pose> = Vec::new();
        let mut dof_offset = 0;
        for (i, b) in mjcf.bodies.iter().enumerate() {
            let local = Pose::from_parts(b.pos, b.quat);
            let world = match b.parent {
                None => local,
                Some(p) => rest_poses[p] * local,
            };
            rest_poses.push(world);
            let Some(parent) = b.parent else { continue };
            let dofs = b.hinges.len();
            let (basis, third_sign) = match dofs {
                3 => {
                    let a0 = b.hinges[0].axis;
                    let a1 = b.hinges[1].axis;
                    let a2 = a0.cross(a1);
                    (
                        Quat::from_mat3(&rapier3d::glamx::Mat3::from_cols(a0, a1, a2)).normalize(),
                        a2.dot(b.hinges[2].axis).signum(),
                    )
                }
                // The hinge becomes the joint frame's x axis.
                1 => (Quat::from_rotation_arc(Vec3::X, b.hinges[0].axis), 1.0),
                _ => (Quat::IDENTITY, 1.0),
            };
            let h = |f: &dyn Fn(&super::mjcf::HingeDef) -> f32, unused: f32| -> [f32; 3] {
                [0, 1, 2].map(|k| b.hinges.get(k).map_or(unused, f))
            };
            let range = [0, 1, 2].map(|k| {
                b.hinges
                    .get(k)
                    .and_then(|h| h.range)
                    .unwrap_or([-f32::INFINITY, f32::INFINITY])
            });
            joints.push(JointModel {
                parent,
                child: i,
                dofs,
                dof_offset,
                frame1: Pose::from_parts(b.pos, b.quat * basis),
                frame2: Pose::from_parts(Vec3::ZERO, basis),
                third_sign,
                kp: h(&|j| j.stiffness, 0.0),
                kd: h(&|j| j.damping, 0.0),
                range,
                armature: h(&|j| j.armature, 0.0),
                effort_limit: h(&|j| j.effort_limit.unwrap_or(f32::INFINITY), f32::INFINITY),
            });
            dof_offset += dofs;
        }
        let feet = [BodyRole::LeftFoot, BodyRole::RightFoot].map(|r| roles[r.index()]);
        let mut is_foot = vec![false; mjcf.bodies.len()];
        for (i, b) in mjcf.bodies.iter().enumerate() {
            is_foot[i] = feet.contains(&i) || b.parent.is_some_and(|p| is_foot[p]);
        }
        let head = roles[BodyRole::Head.index()];
        let fall_height = (0..mjcf.bodies.len())
            .map(|i| if i == head { 0.3 } else { 0.15 })
            .collect();
        let mut model = CharacterModel {
            mjcf,
            joints,
            rest_poses,
            is_foot,
            fall_height,
            roles,
        };
        let lowest_foot = model.lowest_foot_point(&model.rest_poses);
        if !lowest_foot.is_finite() {
            return Err(MjcfError::new(
                "geom",
                None,
                None,
                format!(
                    "the feet ({:?}, {:?} and their descendants) have no geoms to stand on",
                    model.mjcf.bodies[feet[0]].name, model.mjcf.bodies[feet[1]].name
                ),
            ));
        }
        if lowest_foot.abs() > SPAWN_TOLERANCE {
            for pose in &mut model.rest_poses {
                pose.translation.z -= lowest_foot;
            }
        }
        Ok(model)
    }

    /// The body that has `role`.
    pub fn body_of(&self, role: BodyRole) -> usize {
        self.roles[role.index()]
    }

    /// Whether this is the SMPL humanoid: the 24 SMPL bodies in order, three hinges each
    /// (what the bundled motion clips and the procedural gait are written for).
    pub fn is_smpl(&self) -> bool {
        self.mjcf.bodies.len() == SMPL_BODY_NAMES.len()
            && self
                .mjcf
                .bodies
                .iter()
                .zip(SMPL_BODY_NAMES)
                .all(|(b, n)| b.name == n && (b.parent.is_none() || b.hinges.len() == 3))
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
    /// degrees of freedom in body order, the conditioning bodies (the roles' bodies in
    /// [`BodyRole::CONDITIONING`] order) and the head.
    pub fn skeleton(&self) -> tasktokens_runtime::config::Skeleton {
        let name = |r: BodyRole| self.mjcf.bodies[self.body_of(r)].name.clone();
        tasktokens_runtime::config::Skeleton {
            bodies: self
                .mjcf
                .bodies
                .iter()
                .map(|b| tasktokens_runtime::config::BodySpec {
                    name: b.name.clone(),
                    parent: b.parent,
                    dofs: b.hinges.len(),
                })
                .collect(),
            conditioning_bodies: BodyRole::CONDITIONING.map(name).to_vec(),
            head: name(BodyRole::Head),
        }
    }

    /// Number of action values (one per hinge).
    pub fn num_dofs(&self) -> usize {
        self.joints.iter().map(|j| j.dofs).sum()
    }
}

/// Checks that a non-root body's hinges make a joint the simulator builds: three mutually
/// orthogonal hinges (spherical), one (revolute) or none (welded).
fn check_joint(b: &BodyDef) -> Result<(), MjcfError> {
    let label = format!("body \"{}\"", b.name);
    match b.hinges.len() {
        0 | 1 => Ok(()),
        3 => {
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
        n => Err(MjcfError::new(
            &label,
            None,
            Some(b.line),
            format!(
                "has {n} hinge joints; the simulator builds a body's joint from 3 mutually orthogonal hinges, 1 hinge or none (2-hinge joints are not supported)"
            ),
        )),
    }
}

/// The body of every [`BodyRole`]: named in `given`, else by a site named for the role, else
/// by one of the role's usual body names; the root is body 0.
fn assign_roles(mjcf: &MjcfModel, given: &[(BodyRole, String)]) -> Result<[usize; 6], MjcfError> {
    let squash = |n: &str| -> String {
        n.chars()
            .filter(|c| !matches!(c, '_' | '-' | ' '))
            .flat_map(char::to_lowercase)
            .collect()
    };
    let mut roles = [0usize; 6];
    for role in BodyRole::CONDITIONING {
        if let Some((_, name)) = given.iter().rev().find(|(r, _)| *r == role) {
            let Some(i) = mjcf.body_index(name) else {
                return Err(MjcfError::new(
                    "worldbody",
                    None,
                    None,
                    format!(
                        "--body-roles {}={name}: the MJCF has no body {name:?} (its bodies: {:?})",
                        role.name(),
                        mjcf.bodies
                            .iter()
                            .map(|b| b.name.as_str())
                            .collect::<Vec<_>>()
                    ),
                ));
            };
            if role == BodyRole::Root && i != 0 {
                return Err(MjcfError::new(
                    "worldbody",
                    None,
                    None,
                    format!(
                        "--body-roles root={name}: the root role is always the first body ({:?})",
                        mjcf.bodies[0].name
                    ),
                ));
            }
            roles[role.index()] = i;
            continue;
        }
        if role == BodyRole::Root {
            continue;
        }
        let by_site = mjcf
            .bodies
            .iter()
            .position(|b| b.sites.iter().any(|s| s.name == role.name()));
        let by_name = || {
            role.usual_names()
                .iter()
                .find_map(|usual| mjcf.bodies.iter().position(|b| squash(&b.name) == *usual))
        };
        let Some(i) = by_site.or_else(by_name) else {
            return Err(MjcfError::new(
                "worldbody",
                None,
                None,
                format!(
                    "no body has the role {role}: no site is named {role:?} and no body has one of the usual names {usual:?}; name it with --body-roles {role}=BODY or a <site name=\"{role}\"/> in its body",
                    role = role.name(),
                    usual = role.usual_names()
                ),
            ));
        };
        roles[role.index()] = i;
    }
    Ok(roles)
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
    /// Current PD target angles (one per hinge, [`JointModel::dof_offset`] onwards per joint).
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
                    .collision_groups(if cfg.self_collisions {
                        InteractionGroups::all()
                    } else {
                        // Members of the character's group, colliding with all but it.
                        InteractionGroups::new(
                            Group::GROUP_2,
                            Group::ALL.difference(Group::GROUP_2),
                            InteractionTestMode::And,
                        )
                    })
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
            let mut builder = GenericJointBuilder::new(j.locked_axes())
                .local_frame1(j.frame1)
                .local_frame2(j.frame2)
                .contacts_enabled(false);
            for (d, &axis) in j.driven_axes().iter().enumerate() {
                builder = builder
                    .motor_model(axis, MotorModel::ForceBased)
                    .motor_max_force(axis, j.effort_limit[d].min(f32::MAX));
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
            let q = j.angles_from_action(action);
            self.target_angles[j.dof_offset..j.dof_offset + j.dofs].copy_from_slice(&q[..j.dofs]);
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

    /// The current hinge angles of all joints ([`CharacterModel::num_dofs`] values).
    pub fn joint_angles(&self, model: &CharacterModel, bodies: &RigidBodySet) -> Vec<f32> {
        let mut out = Vec::with_capacity(model.num_dofs());
        for (k, j) in model.joints.iter().enumerate() {
            let q = j.angles_from_rotation(self.joint_rotation(model, bodies, k));
            out.extend_from_slice(&q[..j.dofs]);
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
            let ff = if cfg.uses_feedforward() && !j.is_effort_limited() {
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
    pub fn update_feedforward(
        &mut self,
        model: &CharacterModel,
        cfg: &SimConfig,
        joints: &ImpulseJointSet,
    ) {
        if !cfg.uses_feedforward() {
            return;
        }
        let inv_dt_sub = cfg.solver_iterations.max(1) as f32 / cfg.dt;
        for (k, &h) in self.joints.iter().enumerate() {
            if model.joints[k].is_effort_limited() {
                continue;
            }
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
    let axes = j.driven_axes();
    let kp = j.kp.map(|v| v * cfg.gain_scale);
    let kd = j.kd.map(|v| v * cfg.gain_scale);
    match cfg.pd_mode {
        PdMode::ImplicitVelocityMotor => {
            // Error rotation taking the current joint rotation to the target, in frame1.
            let e = quat_log(target * current.inverse());
            for d in 0..axes.len() {
                let c = kp[d] * h + kd[d];
                if c > 0.0 {
                    joint.set_motor_velocity(axes[d], (kp[d] * e[d] - feedforward[d]) / c, c);
                }
            }
        }
        PdMode::StockPositionMotor => {
            let (a, b, cc) = target.to_euler(EulerRot::XYZ);
            let q = [a, b, cc];
            for d in 0..axes.len() {
                joint.set_motor_position(axes[d], q[d], kp[d], kd[d]);
            }
        }
    }
}

/// Of the two x-y-z Euler triples of one rotation, `(a, b, c)` (as `to_euler` gives it, with
/// `|b| <= pi/2`) and `(a + pi, pi - b, c + pi)`, wrapped into `[-pi, pi]`, the one with the
/// smaller sum of squares.
pub fn nearer_rest_euler(a: f32, b: f32, c: f32) -> (f32, f32, f32) {
    use std::f32::consts::PI;
    let wrap = |x: f32| {
        if x > PI {
            x - 2.0 * PI
        } else if x < -PI {
            x + 2.0 * PI
        } else {
            x
        }
    };
    let other = (wrap(a + PI), wrap(PI - b), wrap(c + PI));
    let norm = |(x, y, z): (f32, f32, f32)| x * x + y * y + z * z;
    if norm(other) < norm((a, b, c)) {
        other
    } else {
        (a, b, c)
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

#[cfg(test)]
mod tests {
    use super::*;

    /// An action asks for pi times its entries, clamped to [-1, 1] and to the hinge's range;
    /// a non-finite entry asks for 0.
    #[test]
    fn actions_become_clamped_hinge_angles() {
        let model = CharacterModel::default_humanoid();
        let mut j = model.joints[0].clone();
        j.dof_offset = 1;
        j.range = [[-3.0, 3.0], [-0.5, 0.5], [-1.0, 1.0]];
        let q = j.angles_from_action(&[9.0, 2.0, f32::NAN, -0.1]);
        let pi = std::f32::consts::PI;
        assert_eq!(q, [3.0, 0.0, -0.1 * pi], "{q:?}");
        j.range = [[-4.0, 4.0]; 3];
        assert_eq!(
            j.angles_from_action(&[0.0, 2.0, -1.5, 0.25]),
            [pi, -pi, 0.25 * pi]
        );
    }

    /// A knee bent about y past 90 degrees reads as that bend, not as half turns about x and z;
    /// every rotation's angles give the rotation back.
    #[test]
    fn hinge_angles_stay_near_the_rest_pose() {
        let model = CharacterModel::default_humanoid();
        let knee = &model.joints[model.mjcf.body_index("R_Knee").unwrap() - 1];
        assert_eq!(knee.dofs, 3);
        for bend in [0.3f32, 1.4, 1.7, 2.2, -1.7] {
            let q = knee.angles_from_rotation(knee.rotation_from_angles([0.0, bend, 0.0]));
            let want = [0.0, bend, 0.0];
            for d in 0..3 {
                assert!((q[d] - want[d]).abs() < 1e-4, "bend {bend}: {q:?}");
            }
        }
        let mut previous: Option<[f32; 3]> = None;
        for k in 0..=60 {
            // A bend from 0 to 2.4 rad with some twist: the angles move in small steps.
            let t = k as f32 / 60.0;
            let r = knee.rotation_from_angles([0.2 * t, 2.4 * t, -0.1 * t]);
            let q = knee.angles_from_rotation(r);
            let back = knee.rotation_from_angles(q);
            assert!(quat_angle(back * r.inverse()) < 1e-4, "{q:?}");
            if let Some(p) = previous {
                let step = (0..3).map(|d| (q[d] - p[d]).abs()).fold(0.0, f32::max);
                assert!(step < 0.1, "angles jump from {p:?} to {q:?}");
            }
            previous = Some(q);
        }
    }
}
