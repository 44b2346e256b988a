//! One simulated world: the ground, one character and the task's scene objects, stepped by
//! rapier at 120 Hz under 30 Hz control.

use std::sync::Arc;

use rapier3d::glamx::{Quat, Vec2, Vec3};
use rapier3d::prelude::*;
use tasktokens_runtime::observation::BodyState;

use super::character::{Character, CharacterModel, SimConfig, GROUND_TAG, OBJECT_TAG_BASE};

/// Scene objects a task asks its world to hold.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum SceneObject {
    /// A dynamic box standing on the ground (Strike's target): half extents and density.
    Box {
        /// Half extents (m).
        half_extents: [f32; 3],
        /// Density (kg/m^3).
        density: f32,
    },
    /// A line across the ground at this x (Long Jump's jump line); no collider.
    Line {
        /// The line's x coordinate (m).
        x: f32,
    },
}

/// World state of a dynamic scene object.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ObjectState {
    /// The body's state (position = box centre).
    pub body: BodyState,
    /// Net contact force on the object from the character (N), last physics step.
    pub character_force: [f32; 3],
    /// Bit `i` set when character body `i` touched the object in the last control step.
    pub touching_bodies: u32,
}

#[derive(Clone)]
struct Snapshot {
    bodies: RigidBodySet,
    colliders: ColliderSet,
    joints: ImpulseJointSet,
    islands: IslandManager,
    broad_phase: BroadPhaseBvh,
    narrow_phase: NarrowPhase,
}

/// Everything that decides a [`World`]'s next steps, taken by [`World::save_state`] and put
/// back by [`World::restore_state`] (a sampling search tries many actions from one state).
#[derive(Clone)]
pub struct WorldState {
    physics: Snapshot,
    targets: Vec<Quat>,
    target_angles: Vec<f32>,
    feedforward: Vec<Vec3>,
    contact_forces: Vec<Vec3>,
    object_states: Vec<ObjectState>,
    control_steps: u64,
    assist_velocity: Option<Vec2>,
}

/// A rapier world holding one character.
pub struct World {
    /// The character description.
    pub model: Arc<CharacterModel>,
    /// Simulation settings (friction, gravity, solver settings).
    pub cfg: SimConfig,
    /// The character's handles and PD targets.
    pub character: Character,
    params: IntegrationParameters,
    pipeline: PhysicsPipeline,
    bodies: RigidBodySet,
    colliders: ColliderSet,
    joints: ImpulseJointSet,
    multibody: MultibodyJointSet,
    soft: SoftBodySet,
    islands: IslandManager,
    broad_phase: BroadPhaseBvh,
    narrow_phase: NarrowPhase,
    ccd: CCDSolver,
    ground: ColliderHandle,
    objects: Vec<(SceneObject, Option<RigidBodyHandle>)>,
    snapshot: Option<Box<Snapshot>>,
    contact_forces: Vec<Vec3>,
    object_states: Vec<ObjectState>,
    states: Vec<BodyState>,
    control_steps: u64,
    /// Velocity (m/s, world xy) the virtual assistant pulls the pelvis towards, if any.
    assist_velocity: Option<Vec2>,
    /// The character's total mass (kg), which scales the virtual assistant's gains.
    character_mass: f32,
}

/// The virtual assistant's gains at full strength ([`SimConfig::assist`]), scaled by the
/// character's mass: the pull `M (v* - v) / PULL_SECONDS` on the pelvis (horizontal), and the
/// upright torque `-(M UPRIGHT_STIFFNESS tilt + M UPRIGHT_DAMPING w_xy)` (tilt: the rotation
/// vector from the world's z axis to the pelvis's, in rad; per kg: about twice what gravity
/// topples a 1 m inverted pendulum with).
const PULL_SECONDS: f32 = 0.5;
const UPRIGHT_STIFFNESS: f32 = 20.0;
const UPRIGHT_DAMPING: f32 = 2.0;

impl World {
    /// Builds a world with the character at its rest pose (root at the file's position).
    pub fn new(model: Arc<CharacterModel>, cfg: SimConfig, objects: &[SceneObject]) -> Self {
        let params = cfg.integration_parameters();
        let mut bodies = RigidBodySet::new();
        let mut colliders = ColliderSet::new();
        let mut joints = ImpulseJointSet::new();
        let ground_rb = bodies.insert(RigidBodyBuilder::fixed().build());
        let ground = colliders.insert_with_parent(
            ColliderBuilder::new(SharedShape::halfspace(Vec3::Z))
                .friction(cfg.ground_friction)
                .friction_combine_rule(CoefficientCombineRule::Multiply)
                .restitution(cfg.ground_restitution)
                .restitution_combine_rule(CoefficientCombineRule::Max)
                .user_data(GROUND_TAG)
                .build(),
            ground_rb,
            &mut bodies,
        );
        let character = Character::spawn(
            &model,
            &cfg,
            Pose::IDENTITY,
            &mut bodies,
            &mut colliders,
            &mut joints,
        );
        let mut objs = Vec::new();
        for (k, o) in objects.iter().enumerate() {
            match *o {
                SceneObject::Box {
                    half_extents: e,
                    density,
                } => {
                    // Parked far away until the task places it.
                    let rb = bodies.insert(
                        RigidBodyBuilder::dynamic()
                            .translation(Vec3::new(100.0 + 10.0 * k as f32, 100.0, e[2]))
                            .can_sleep(false)
                            .build(),
                    );
                    colliders.insert_with_parent(
                        ColliderBuilder::cuboid(e[0], e[1], e[2])
                            .density(density)
                            .friction(1.0)
                            .friction_combine_rule(CoefficientCombineRule::Multiply)
                            .restitution(0.0)
                            .restitution_combine_rule(CoefficientCombineRule::Max)
                            .user_data(OBJECT_TAG_BASE + k as u128)
                            .build(),
                        rb,
                        &mut bodies,
                    );
                    objs.push((*o, Some(rb)));
                }
                SceneObject::Line { .. } => objs.push((*o, None)),
            }
        }
        let n = model.num_bodies();
        let character_mass = character.bodies.iter().map(|h| bodies[*h].mass()).sum();
        let mut w = World {
            model,
            character,
            params,
            pipeline: PhysicsPipeline::new(),
            bodies,
            colliders,
            joints,
            multibody: MultibodyJointSet::new(),
            soft: SoftBodySet::new(),
            islands: IslandManager::new(),
            broad_phase: BroadPhaseBvh::new(),
            narrow_phase: NarrowPhase::new(),
            ccd: CCDSolver::new(),
            ground,
            object_states: vec![ObjectState::default(); objs.len()],
            objects: objs,
            snapshot: None,
            contact_forces: vec![Vec3::ZERO; n],
            states: vec![BodyState::default(); n],
            control_steps: 0,
            assist_velocity: None,
            character_mass,
            cfg,
        };
        w.refresh_states();
        w
    }

    /// Records the current state as the reset state (called once the world is built and the
    /// character settled where it should start).
    pub fn save_snapshot(&mut self) {
        self.snapshot = Some(Box::new(self.physics_snapshot()));
    }

    /// The whole current state: bodies, contacts, PD targets and their warm start, counters.
    pub fn save_state(&self) -> WorldState {
        WorldState {
            physics: self.physics_snapshot(),
            targets: self.character.targets.clone(),
            target_angles: self.character.target_angles.clone(),
            feedforward: self.character.feedforward.clone(),
            contact_forces: self.contact_forces.clone(),
            object_states: self.object_states.clone(),
            control_steps: self.control_steps,
            assist_velocity: self.assist_velocity,
        }
    }

    /// Puts back a state [`Self::save_state`] took from this world or from one built with the
    /// same model, settings and scene. The steps after it are those that followed the save
    /// (tested bit for bit): the pipeline rapier keeps between steps holds no state that
    /// changes them, so it is kept, where a reset builds a fresh one as a precaution.
    pub fn restore_state(&mut self, state: &WorldState) {
        self.restore_physics(&state.physics);
        self.character.targets.clone_from(&state.targets);
        self.character
            .target_angles
            .clone_from(&state.target_angles);
        self.character.feedforward.clone_from(&state.feedforward);
        self.contact_forces.clone_from(&state.contact_forces);
        self.object_states.clone_from(&state.object_states);
        self.control_steps = state.control_steps;
        self.assist_velocity = state.assist_velocity;
        self.refresh_states();
    }

    fn physics_snapshot(&self) -> Snapshot {
        Snapshot {
            bodies: self.bodies.clone(),
            colliders: self.colliders.clone(),
            joints: self.joints.clone(),
            islands: self.islands.clone(),
            broad_phase: self.broad_phase.clone(),
            narrow_phase: self.narrow_phase.clone(),
        }
    }

    fn restore_physics(&mut self, s: &Snapshot) {
        self.bodies.clone_from(&s.bodies);
        self.colliders.clone_from(&s.colliders);
        self.joints.clone_from(&s.joints);
        self.islands.clone_from(&s.islands);
        self.broad_phase.clone_from(&s.broad_phase);
        self.narrow_phase.clone_from(&s.narrow_phase);
    }

    /// Restores the snapshot (the rest pose if none was saved), then places the character with
    /// its root at `xy` and rotated by `yaw` about world z, with zero PD targets.
    pub fn reset(&mut self, xy: [f32; 2], yaw: f32) {
        if self.snapshot.is_none() {
            self.save_snapshot();
        }
        let s = self.snapshot.take().expect("snapshot");
        self.restore_physics(&s);
        self.snapshot = Some(s);
        // A fresh pipeline: no cached solver state survives a reset (determinism).
        self.pipeline = PhysicsPipeline::new();
        // The snapshot's ground holds the coefficients of when it was taken; the settings
        // drawn or set since (per-episode randomisation, an evaluation's sweep) stay. Only a
        // changed coefficient is written: a modified collider changes rapier's contact order,
        // and with it every later step.
        let (friction, restitution) = (self.cfg.ground_friction, self.cfg.ground_restitution);
        let held = (self.colliders.get(self.ground)).map(|c| (c.friction(), c.restitution()));
        if let Some((f, r)) = held {
            if f != friction {
                self.set_ground_friction(friction);
            }
            if r != restitution {
                self.set_ground_restitution(restitution);
            }
        }
        let root = self.bodies[self.character.bodies[0]].translation();
        let offset = Pose::from_parts(Vec3::new(xy[0], xy[1], 0.0), Quat::from_rotation_z(yaw))
            * Pose::from_translation(Vec3::new(-root.x, -root.y, 0.0));
        if xy != [0.0, 0.0] || root.x != 0.0 || root.y != 0.0 || yaw != 0.0 {
            for &h in &self.character.bodies {
                let rb = &mut self.bodies[h];
                let p = offset * *rb.position();
                let lin = offset.rotation * rb.linvel();
                let ang = offset.rotation * rb.angvel();
                rb.set_position(p, true);
                rb.set_linvel(lin, true);
                rb.set_angvel(ang, true);
            }
        }
        self.character.targets.fill(Quat::IDENTITY);
        self.character.target_angles.fill(0.0);
        self.character.feedforward.fill(Vec3::ZERO);
        self.contact_forces.fill(Vec3::ZERO);
        self.object_states.fill(ObjectState::default());
        self.control_steps = 0;
        self.refresh_states();
    }

    /// Places every body of the character at `poses` (world poses of the body frames, in body
    /// order) with `velocities` (per body: the linear velocity of the body frame's origin and
    /// the angular velocity, world frame; at rest when `None`): reference-state initialisation
    /// from a motion clip. The PD targets become the pose's own joint rotations, the feed-forward
    /// torques and contact forces are cleared, and the control-step count restarts.
    ///
    /// # Panics
    /// When `poses` or `velocities` do not have one entry per body.
    pub fn set_kinematic_state(&mut self, poses: &[Pose], velocities: Option<(&[Vec3], &[Vec3])>) {
        let n = self.character.bodies.len();
        assert_eq!(poses.len(), n, "one pose per body");
        if let Some((lin, ang)) = velocities {
            assert!(lin.len() == n && ang.len() == n, "one velocity per body");
        }
        for (i, &h) in self.character.bodies.iter().enumerate() {
            let rb = &mut self.bodies[h];
            rb.set_position(poses[i], true);
            let (v, w) = velocities.map_or((Vec3::ZERO, Vec3::ZERO), |(l, a)| (l[i], a[i]));
            // rapier's linear velocity is the centre of mass's.
            let com = poses[i].rotation * rb.local_center_of_mass();
            rb.set_linvel(v + w.cross(com), true);
            rb.set_angvel(w, true);
        }
        self.hold_placed_pose();
    }

    /// Places every body of the character in `states` exactly as [`Self::body_states`] reports
    /// them (body frame poses, linear velocities at the centres of mass): a state recorded from
    /// a simulation. The PD targets become the joints' rotations, as in
    /// [`Self::set_kinematic_state`].
    ///
    /// # Panics
    /// When `states` does not have one entry per body.
    pub fn set_body_states(&mut self, states: &[BodyState]) {
        assert_eq!(
            states.len(),
            self.character.bodies.len(),
            "one state per body"
        );
        for (s, &h) in states.iter().zip(&self.character.bodies) {
            let rb = &mut self.bodies[h];
            rb.set_position(
                Pose::from_parts(Vec3::from_array(s.position), Quat::from_array(s.rotation)),
                true,
            );
            rb.set_linvel(Vec3::from_array(s.linear_velocity), true);
            rb.set_angvel(Vec3::from_array(s.angular_velocity), true);
        }
        self.hold_placed_pose();
    }

    /// After the bodies were placed directly: a fresh pipeline, the PD targets at the joints'
    /// rotations, no warm start or contact forces, the control-step count restarted.
    fn hold_placed_pose(&mut self) {
        self.pipeline = PhysicsPipeline::new();
        for k in 0..self.model.joints.len() {
            let q = self.character.joint_rotation(&self.model, &self.bodies, k);
            self.character.targets[k] = q;
        }
        let angles = self.character.joint_angles(&self.model, &self.bodies);
        self.character.target_angles.copy_from_slice(&angles);
        self.character.feedforward.fill(Vec3::ZERO);
        self.contact_forces.fill(Vec3::ZERO);
        self.control_steps = 0;
        self.refresh_states();
    }

    /// Moves the whole character up by `dz` (m), e.g. to hang a pinned character in the air.
    pub fn lift(&mut self, dz: f32) {
        for &h in &self.character.bodies {
            let rb = &mut self.bodies[h];
            let mut p = *rb.position();
            p.translation.z += dz;
            rb.set_position(p, true);
        }
        self.refresh_states();
    }

    /// Places scene object `k` (a box) at `center` with yaw `yaw`, at rest.
    pub fn place_object(&mut self, k: usize, center: [f32; 3], yaw: f32) {
        if let Some((_, Some(h))) = self.objects.get(k) {
            let rb = &mut self.bodies[*h];
            rb.set_position(
                Pose::from_parts(Vec3::from_array(center), Quat::from_rotation_z(yaw)),
                true,
            );
            rb.set_linvel(Vec3::ZERO, true);
            rb.set_angvel(Vec3::ZERO, true);
        }
        self.refresh_states();
    }

    /// The scene objects and their kinds.
    pub fn objects(&self) -> impl Iterator<Item = &SceneObject> {
        self.objects.iter().map(|(o, _)| o)
    }

    /// State of scene object `k` (zeros for objects without a body).
    pub fn object_state(&self, k: usize) -> &ObjectState {
        &self.object_states[k]
    }

    /// Sets the ground friction coefficient (takes effect at the next step).
    pub fn set_ground_friction(&mut self, friction: f32) {
        self.cfg.ground_friction = friction;
        if let Some(c) = self.colliders.get_mut(self.ground) {
            c.set_friction(friction);
        }
    }

    /// The ground collider's friction coefficient.
    pub fn ground_friction(&self) -> f32 {
        self.colliders
            .get(self.ground)
            .map_or(0.0, |c| c.friction())
    }

    /// Sets the ground restitution (takes effect at the next step).
    pub fn set_ground_restitution(&mut self, restitution: f32) {
        self.cfg.ground_restitution = restitution;
        if let Some(c) = self.colliders.get_mut(self.ground) {
            c.set_restitution(restitution);
        }
    }

    /// Sets gravity (m/s^2, z up).
    pub fn set_gravity(&mut self, gravity: [f32; 3]) {
        self.cfg.gravity = gravity;
    }

    /// Sets the solver's iterations (takes effect at the next step).
    pub fn set_solver_iterations(&mut self, solver: usize, pgs: usize) {
        self.cfg.solver_iterations = solver;
        self.cfg.pgs_iterations = pgs;
        self.params = self.cfg.integration_parameters();
    }

    /// Sets the scale of every PD gain (takes effect at the next step).
    pub fn set_gain_scale(&mut self, scale: f32) {
        self.cfg.gain_scale = scale;
    }

    /// Applies an action (69 values in [-1, 1]) and advances one control step (4 physics steps).
    pub fn step_control(&mut self, action: &[f32]) {
        self.character.set_action(&self.model, action);
        self.step_control_with_targets();
    }

    /// Advances one control step with the PD targets already set on [`Self::character`].
    pub fn step_control_with_targets(&mut self) {
        for _ in 0..self.cfg.steps_per_control {
            self.step_physics();
        }
        self.control_steps += 1;
        self.refresh_states();
    }

    /// Sets the velocity (m/s, world xy) the virtual assistant pulls the pelvis towards (`None`:
    /// only the upright torque). Has an effect only with [`SimConfig::assist`] > 0.
    pub fn set_assist_velocity(&mut self, velocity: Option<[f32; 2]>) {
        self.assist_velocity = velocity.map(Vec2::from_array);
    }

    /// The virtual assistant's force and torque on the pelvis for the current state.
    fn apply_assist(&mut self) {
        let s = self.cfg.assist;
        let mass = self.character_mass;
        let pelvis = &mut self.bodies[self.character.bodies[0]];
        pelvis.reset_forces(false);
        if !self.cfg.uses_feedforward() {
            // With the feed-forward warm start the PD code resets every torque each step.
            pelvis.reset_torques(false);
        }
        let v = pelvis.linvel().truncate();
        if let Some(target) = self.assist_velocity {
            let pull = (target - v) * (s * mass / PULL_SECONDS);
            pelvis.add_force(pull.extend(0.0), true);
        }
        let up = *pelvis.rotation() * Vec3::Z;
        let axis = up.cross(Vec3::Z);
        let tilt = if axis.length() > 1e-6 {
            -axis.normalize() * up.dot(Vec3::Z).clamp(-1.0, 1.0).acos()
        } else {
            Vec3::ZERO
        };
        let w = pelvis.angvel();
        let w_xy = Vec3::new(w.x, w.y, 0.0);
        let torque = -(tilt * UPRIGHT_STIFFNESS + w_xy * UPRIGHT_DAMPING) * (s * mass);
        pelvis.add_torque(torque, true);
    }

    /// One physics step: PD motor commands, rapier step, contact forces.
    pub fn step_physics(&mut self) {
        self.character
            .apply_pd(&self.model, &self.cfg, &mut self.bodies, &mut self.joints);
        if self.cfg.assist > 0.0 {
            self.apply_assist();
        }
        let g = self.cfg.gravity;
        self.pipeline.step(
            Vec3::new(g[0], g[1], g[2]),
            &self.params,
            &mut self.islands,
            &mut self.broad_phase,
            &mut self.narrow_phase,
            &mut self.bodies,
            &mut self.colliders,
            &mut self.joints,
            &mut self.multibody,
            &mut self.soft,
            &mut self.ccd,
            &(),
            &(),
        );
        self.character
            .update_feedforward(&self.model, &self.cfg, &self.joints);
        self.collect_contacts();
    }

    fn collect_contacts(&mut self) {
        self.contact_forces.fill(Vec3::ZERO);
        for o in &mut self.object_states {
            o.character_force = [0.0; 3];
        }
        let inv_dt = 1.0 / self.cfg.dt;
        let nb = self.model.num_bodies() as u128;
        for pair in self.narrow_phase.contact_pairs() {
            if !pair.has_any_active_contact() {
                continue;
            }
            let imp = pair.total_impulse();
            if imp == Vec3::ZERO {
                continue;
            }
            let (Some(c1), Some(c2)) = (
                self.colliders.get(pair.collider1),
                self.colliders.get(pair.collider2),
            ) else {
                continue;
            };
            let (t1, t2) = (c1.user_data, c2.user_data);
            // The impulse pushes collider2 along +normal and collider1 along -normal.
            let f = imp * inv_dt;
            if (1..=nb).contains(&t1) {
                self.contact_forces[(t1 - 1) as usize] -= f;
            }
            if (1..=nb).contains(&t2) {
                self.contact_forces[(t2 - 1) as usize] += f;
            }
            for (ta, tb, sign) in [(t1, t2, 1.0f32), (t2, t1, -1.0)] {
                if ta >= OBJECT_TAG_BASE && (1..=nb).contains(&tb) {
                    let k = (ta - OBJECT_TAG_BASE) as usize;
                    if let Some(o) = self.object_states.get_mut(k) {
                        // Force on the object (collider a): -normal side when it is collider1.
                        let fo = -f * sign;
                        o.character_force[0] += fo.x;
                        o.character_force[1] += fo.y;
                        o.character_force[2] += fo.z;
                        o.touching_bodies |= 1 << (tb - 1);
                    }
                }
            }
        }
    }

    fn refresh_states(&mut self) {
        for (i, &h) in self.character.bodies.iter().enumerate() {
            self.states[i] = body_state(&self.bodies[h]);
        }
        for (k, (_, h)) in self.objects.iter().enumerate() {
            if let Some(h) = h {
                self.object_states[k].body = body_state(&self.bodies[*h]);
            }
        }
    }

    /// Clears the per-control-step contact bookkeeping of the scene objects.
    pub fn clear_object_touches(&mut self) {
        for o in &mut self.object_states {
            o.touching_bodies = 0;
        }
    }

    /// The 24 body states after the last step (world frame, z up; linear velocity at the COM).
    pub fn body_states(&self) -> &[BodyState] {
        &self.states
    }

    /// Net contact force on each body in the last physics step (N, world frame).
    pub fn contact_forces(&self) -> &[Vec3] {
        &self.contact_forces
    }

    /// Ground height under the root (flat ground: 0).
    pub fn ground_height(&self) -> f32 {
        0.0
    }

    /// Control steps since the last reset.
    pub fn control_steps(&self) -> u64 {
        self.control_steps
    }

    /// docs/SIMULATOR.md: after the first step, some non-foot body has a contact force component
    /// above 0.1 N and some non-foot body is below its termination height (0.15 m, Head 0.3 m).
    pub fn has_fallen(&self) -> bool {
        if self.control_steps == 0 {
            return false;
        }
        let m = &self.model;
        let contact = (0..m.num_bodies())
            .any(|i| !m.is_foot[i] && self.contact_forces[i].abs().max_element() > 0.1);
        contact && self.a_body_is_low()
    }

    /// Whether some non-foot body is below its termination height above the ground (the
    /// height half of the fall rules).
    pub fn a_body_is_low(&self) -> bool {
        let m = &self.model;
        (0..m.num_bodies()).any(|i| {
            !m.is_foot[i] && self.states[i].position[2] - self.ground_height() < m.fall_height[i]
        })
    }

    /// The joint angles (69) of the character.
    pub fn joint_angles(&self) -> Vec<f32> {
        self.character.joint_angles(&self.model, &self.bodies)
    }

    /// Per-joint rotation angle between each joint and its PD target (radians).
    pub fn tracking_errors(&self) -> Vec<f32> {
        self.character.tracking_errors(&self.model, &self.bodies)
    }

    /// Largest distance between the two anchor points of any joint (m): joint separation.
    pub fn max_joint_separation(&self) -> f32 {
        let mut worst = 0.0f32;
        for j in &self.model.joints {
            let p = self.bodies[self.character.bodies[j.parent]].position();
            let c = self.bodies[self.character.bodies[j.child]].position();
            let a1 = *p * j.frame1;
            let a2 = *c * j.frame2;
            worst = worst.max((a1.translation - a2.translation).length());
        }
        worst
    }

    /// Largest linear speed of any character body (m/s).
    pub fn max_body_speed(&self) -> f32 {
        self.character
            .bodies
            .iter()
            .map(|h| self.bodies[*h].linvel().length())
            .fold(0.0, f32::max)
    }

    /// Read access to rapier's rigid bodies (for tests and tools).
    pub fn rigid_bodies(&self) -> &RigidBodySet {
        &self.bodies
    }

    /// Mutable access to rapier's rigid bodies (tests and tools that set states directly).
    pub fn rigid_bodies_mut(&mut self) -> &mut RigidBodySet {
        &mut self.bodies
    }

    /// Recomputes the cached body states after direct edits through [`Self::rigid_bodies_mut`].
    pub fn refresh(&mut self) {
        self.refresh_states();
    }
}

fn body_state(rb: &RigidBody) -> BodyState {
    let t = rb.translation();
    let r = rb.rotation();
    let v = rb.linvel();
    let w = rb.angvel();
    BodyState {
        position: [t.x, t.y, t.z],
        rotation: [r.x, r.y, r.z, r.w],
        linear_velocity: [v.x, v.y, v.z],
        angular_velocity: [w.x, w.y, w.z],
    }
}

#[cfg(test)]
mod assist_tests {
    use super::*;

    /// Pelvis xy after `steps` control steps of the rest-pose action, and its up axis's z.
    fn run(assist: f32, velocity: Option<[f32; 2]>, steps: usize) -> (Vec2, f32) {
        let cfg = SimConfig {
            assist,
            ..SimConfig::default()
        };
        let mut w = World::new(CharacterModel::default_humanoid(), cfg, &[]);
        w.reset([0.0, 0.0], 0.0);
        let zero = vec![0.0; w.model.num_dofs()];
        for _ in 0..steps {
            w.set_assist_velocity(velocity);
            w.step_control(&zero);
        }
        let p = &w.body_states()[0];
        let up = Quat::from_array(p.rotation) * Vec3::Z;
        (Vec2::new(p.position[0], p.position[1]), up.z)
    }

    #[test]
    fn the_assistant_pulls_towards_its_velocity_and_does_nothing_when_off() {
        // Off: a velocity to pull towards changes nothing.
        let (off, _) = run(0.0, Some([0.0, 1.0]), 30);
        let (none, _) = run(0.0, None, 30);
        assert_eq!(off, none);
        // On: the pelvis moves towards +y (the feet stay put under friction: the pull is
        // weaker than the character's grip, the policy still has to step), and stays upright.
        let (on, up) = run(1.0, Some([0.0, 1.0]), 30);
        let (still, _) = run(1.0, None, 30);
        assert!(on.y - still.y > 0.04, "pulled to {on}, unpulled {still}");
        assert!(
            (on.x - still.x).abs() < 0.02,
            "pulled sideways: {on} vs {still}"
        );
        assert!(up > 0.95, "pelvis tilted: up.z = {up}");
    }

    #[test]
    fn the_assistant_holds_the_character_up_longer_than_it_stands_alone() {
        // Alone, the rest pose falls within 20 s (docs/RESULTS.md: 11-15 s); held, it does not.
        let (_, alone) = run(0.0, None, 600);
        let (_, held) = run(1.0, None, 600);
        assert!(alone < 0.7, "stood unaided for 20 s (up.z {alone})");
        assert!(held > 0.95, "fell with the assistant (up.z {held})");
    }
}

#[cfg(test)]
mod saved_state_tests {
    use super::*;

    /// A deterministic sequence of varied actions.
    fn action(step: usize, dofs: usize) -> Vec<f32> {
        (0..dofs)
            .map(|d| 0.3 * ((step * 7 + d * 13) as f32 * 0.37).sin())
            .collect()
    }

    fn steps(w: &mut World, from: usize, n: usize) -> Vec<BodyState> {
        let dofs = w.model.num_dofs();
        for k in from..from + n {
            w.step_control(&action(k, dofs));
        }
        w.body_states().to_vec()
    }

    #[test]
    fn a_restored_state_steps_as_the_saved_one_did_in_this_world_or_another() {
        let model = CharacterModel::default_humanoid();
        let mut w = World::new(model.clone(), SimConfig::default(), &[]);
        w.reset([0.0, 0.0], 0.0);
        let at5 = steps(&mut w, 0, 5);
        let saved = w.save_state();
        let first = steps(&mut w, 5, 10);
        // The same world, rewound.
        w.restore_state(&saved);
        assert_eq!(w.control_steps(), 5);
        assert_eq!(steps(&mut w, 5, 10), first);
        // Another world of the same build, in a different state before the restore.
        let mut other = World::new(model, SimConfig::default(), &[]);
        other.reset([1.0, 2.0], 0.5);
        steps(&mut other, 0, 3);
        other.restore_state(&saved);
        assert_eq!(steps(&mut other, 5, 10), first);
        // And the steps really move the character (the comparison is not of two rests).
        assert_ne!(first[0].position, at5[0].position);
    }

    #[test]
    fn body_states_set_on_another_world_read_back_as_given() {
        let model = CharacterModel::default_humanoid();
        let mut w = World::new(model.clone(), SimConfig::default(), &[]);
        w.reset([0.0, 0.0], 0.0);
        let moving = steps(&mut w, 0, 8);
        let mut other = World::new(model, SimConfig::default(), &[]);
        other.reset([3.0, -1.0], 1.0);
        other.set_body_states(&moving);
        for (a, b) in other.body_states().iter().zip(&moving) {
            for (x, y) in a
                .position
                .iter()
                .chain(&a.linear_velocity)
                .chain(&a.angular_velocity)
                .zip(
                    b.position
                        .iter()
                        .chain(&b.linear_velocity)
                        .chain(&b.angular_velocity),
                )
            {
                assert!((x - y).abs() < 1e-5, "{a:?} vs {b:?}");
            }
            let (qa, qb) = (Quat::from_array(a.rotation), Quat::from_array(b.rotation));
            assert!(qa.dot(qb).abs() > 1.0 - 1e-6);
        }
        assert_eq!(other.control_steps(), 0);
    }
}
