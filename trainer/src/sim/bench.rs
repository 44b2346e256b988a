//! PD-tracking figures and throughput measurements (`tasktokens bench-sim`).

use std::sync::Arc;
use std::time::Instant;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rapier3d::glamx::{Quat, Vec3};
use rapier3d::prelude::*;

use super::character::{drive_joint, CharacterModel, JointModel, SimConfig};
use super::world::World;

/// Result of the single-joint pendulum test.
#[derive(Clone, Copy, Debug)]
pub struct PendulumResult {
    /// Settled sag angle (rad).
    pub sag: f32,
    /// Ideal sag: the angle where kp * theta = m g L cos(theta) (rad).
    pub ideal: f32,
}

impl PendulumResult {
    /// sag / ideal.
    pub fn ratio(&self) -> f32 {
        self.sag / self.ideal
    }
}

/// A 2 kg rod with its centre of mass at 0.5 m on one spherical joint driven by our PD towards the
/// horizontal (target = identity, the rod along +x), gravity -z; settles for `seconds`.
pub fn pendulum(cfg: &SimConfig, kp: f32, kd: f32, seconds: f32) -> PendulumResult {
    let (mass, length, g) = (2.0f32, 0.5f32, 9.81f32);
    let mut bodies = RigidBodySet::new();
    let mut colliders = ColliderSet::new();
    let mut joints = ImpulseJointSet::new();
    let base = bodies.insert(RigidBodyBuilder::fixed().build());
    let bob = bodies.insert(
        RigidBodyBuilder::dynamic()
            .translation(Vec3::ZERO)
            .can_sleep(false)
            .build(),
    );
    // A uniform rod (capsule) from the pivot to 2 L: mass 2 kg, centre of mass at L = 0.5 m.
    let radius = 0.03f32;
    let half = length - radius;
    let volume = std::f32::consts::PI * radius * radius * 2.0 * half
        + 4.0 / 3.0 * std::f32::consts::PI * radius.powi(3);
    colliders.insert_with_parent(
        ColliderBuilder::capsule_x(half, radius)
            .translation(Vec3::new(length, 0.0, 0.0))
            .density(mass / volume)
            .collision_groups(InteractionGroups::none())
            .build(),
        bob,
        &mut bodies,
    );
    let jm = JointModel {
        parent: 0,
        child: 1,
        dofs: 3,
        dof_offset: 0,
        frame1: Pose::IDENTITY,
        frame2: Pose::IDENTITY,
        third_sign: 1.0,
        kp: [kp; 3],
        kd: [kd; 3],
        range: [[-10.0, 10.0]; 3],
        armature: [0.0; 3],
        effort_limit: [f32::INFINITY; 3],
    };
    let mut builder = GenericJointBuilder::new(JointAxesMask::LIN_AXES).contacts_enabled(false);
    for axis in [JointAxis::AngX, JointAxis::AngY, JointAxis::AngZ] {
        builder = builder
            .motor_model(axis, MotorModel::ForceBased)
            .motor_max_force(axis, f32::MAX);
    }
    let jh = joints.insert(base, bob, builder.build(), true);
    let params = cfg.integration_parameters();
    let mut pipeline = PhysicsPipeline::new();
    let mut islands = IslandManager::new();
    let mut bp = BroadPhaseBvh::new();
    let mut np = NarrowPhase::new();
    let mut mb = MultibodyJointSet::new();
    let mut soft = SoftBodySet::new();
    let mut ccd = CCDSolver::new();
    let steps = (seconds / cfg.dt) as usize;
    let mut ff = Vec3::ZERO;
    for _ in 0..steps {
        let r = *bodies[bob].rotation();
        let fff = if cfg.uses_feedforward() {
            ff
        } else {
            Vec3::ZERO
        };
        if let Some(j) = joints.get_mut(jh, false) {
            drive_joint(&mut j.data, &jm, cfg, r, Quat::IDENTITY, fff);
        }
        bodies[bob].reset_torques(false);
        bodies[bob].add_torque(fff, false);
        pipeline.step(
            Vec3::new(0.0, 0.0, -g),
            &params,
            &mut islands,
            &mut bp,
            &mut np,
            &mut bodies,
            &mut colliders,
            &mut joints,
            &mut mb,
            &mut soft,
            &mut ccd,
            &(),
            &(),
        );
        if cfg.uses_feedforward() {
            let m = &joints.get(jh).expect("joint").data.motors;
            // A positive motor impulse turns the child about -axis (see `update_feedforward`).
            ff -= Vec3::new(m[3].impulse, m[4].impulse, m[5].impulse)
                * (cfg.solver_iterations as f32 / cfg.dt);
        }
    }
    let tip = bodies[bob].rotation() * Vec3::X;
    let sag = (-tip.z).atan2(tip.x);
    // Solve kp t = m g L cos t by Newton.
    let torque = mass * g * length;
    let mut t = torque / kp;
    for _ in 0..50 {
        let f = kp * t - torque * t.cos();
        let df = kp + torque * t.sin();
        t -= f / df;
    }
    PendulumResult { sag, ideal: t }
}

/// Worst per-joint tracking error (rad) while holding `angles` (one per hinge) with the root
/// pinned for `seconds`, measured after `settle` seconds. The pinned root is lifted 0.5 m off
/// the ground, and the character's bodies do not collide with each other (a hand resting on a
/// thigh is not a PD error).
pub fn hold_pose(
    model: &Arc<CharacterModel>,
    cfg: &SimConfig,
    angles: &[f32],
    settle: f32,
    seconds: f32,
) -> f32 {
    let mut cfg = cfg.clone();
    cfg.pin_root = true;
    cfg.self_collisions = false;
    let mut world = World::new(model.clone(), cfg.clone(), &[]);
    // Lift the pinned character 0.5 m so that only the PD holds the limbs (no ground contact).
    world.lift(0.5);
    world.character.set_target_angles(model, angles);
    let ctrl_dt = cfg.dt * cfg.steps_per_control as f32;
    let mut worst = 0.0f32;
    let total = ((settle + seconds) / ctrl_dt).round() as usize;
    let settle_steps = (settle / ctrl_dt).round() as usize;
    for s in 0..total {
        world.step_control_with_targets();
        if s >= settle_steps {
            let e = world.tracking_errors().into_iter().fold(0.0, f32::max);
            worst = worst.max(e);
        }
    }
    worst
}

/// The second test pose. For SMPL: arms down and forward, knees and hips bent, trunk twisted
/// (69 angles). For another character: every one-hinge joint (knees, elbows) bent by 0.5 rad
/// and every hinge of a spherical joint at `0.15 sin(1.7 k)` rad (hinge `k`), clamped to the
/// ranges.
pub fn second_pose(model: &CharacterModel) -> Vec<f32> {
    let mut q = vec![0.0f32; model.num_dofs()];
    if !model.is_smpl() {
        for j in &model.joints {
            for d in 0..j.dofs {
                let k = j.dof_offset + d;
                let a = if j.dofs == 1 {
                    0.5
                } else {
                    0.15 * (1.7 * k as f32).sin()
                };
                q[k] = a.clamp(j.range[d][0], j.range[d][1]);
            }
        }
        return q;
    }
    let names: Vec<&str> = model.mjcf.bodies.iter().map(|b| b.name.as_str()).collect();
    let mut set = |body: &str, v: [f32; 3]| {
        if let Some(i) = names.iter().position(|n| *n == body) {
            q[3 * (i - 1)..3 * i].copy_from_slice(&v);
        }
    };
    set("L_Hip", [0.1, -0.6, 0.0]);
    set("R_Hip", [-0.1, -0.3, 0.1]);
    set("L_Knee", [0.0, 0.9, 0.0]);
    set("R_Knee", [0.0, 0.5, 0.0]);
    set("L_Ankle", [0.0, -0.3, 0.0]);
    set("Spine", [0.0, 0.2, 0.3]);
    set("Chest", [0.1, 0.1, 0.0]);
    set("Neck", [0.0, 0.3, 0.0]);
    set("L_Shoulder", [-1.2, 0.0, -0.3]);
    set("R_Shoulder", [1.0, 0.0, 0.5]);
    set("L_Elbow", [0.0, 0.0, -1.2]);
    set("R_Elbow", [0.0, 0.0, 1.0]);
    set("R_Wrist", [0.3, 0.0, 0.0]);
    q
}

/// Largest worst-case joint error (rad) a held pose may show: the rest and second pose figures.
pub const POSE_ERROR_LIMIT: f32 = 0.05;

/// Largest joint anchor separation (m) the random-target stress test may show.
pub const SEPARATION_LIMIT: f32 = 0.01;

/// Largest body speed (m/s) the random-target stress test may show: a bound that tells an
/// unstable solver from the physics. MuJoCo 4.1, under the same stress with the same PD and its
/// implicit integrator (`tools/mujoco_compare/stress.py`), reaches 26-37 m/s with the hands of the
/// shipped humanoid and of ProtoMotions' `smpl_humanoid.xml`; a solver that diverges gives
/// hundreds of m/s or more (MuJoCo's `implicitfast` does on both files).
pub const STRESS_SPEED_LIMIT: f32 = 50.0;

/// Result of the random-action stress test.
#[derive(Clone, Copy, Debug)]
pub struct StressResult {
    /// Largest joint anchor separation seen (m).
    pub max_separation: f32,
    /// Largest body speed seen (m/s).
    pub max_speed: f32,
}

/// Free character, PD targets drawn uniformly in +-`amplitude` rad every control step.
pub fn random_actions(
    model: &Arc<CharacterModel>,
    cfg: &SimConfig,
    amplitude: f32,
    seconds: f32,
    seed: u64,
) -> StressResult {
    let mut world = World::new(model.clone(), cfg.clone(), &[]);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let steps = (seconds / (cfg.dt * cfg.steps_per_control as f32)).round() as usize;
    let mut out = StressResult {
        max_separation: 0.0,
        max_speed: 0.0,
    };
    let mut angles = vec![0.0f32; model.num_dofs()];
    for _ in 0..steps {
        for a in &mut angles {
            *a = rng.random_range(-amplitude..amplitude);
        }
        world.character.set_target_angles(model, &angles);
        for _ in 0..cfg.steps_per_control {
            world.step_physics();
            out.max_separation = out.max_separation.max(world.max_joint_separation());
            out.max_speed = out.max_speed.max(world.max_body_speed());
        }
    }
    out
}

/// Control steps per second of `n` worlds stepped on the current thread (one core).
pub fn throughput_single_core(
    model: &Arc<CharacterModel>,
    cfg: &SimConfig,
    n: usize,
    random: bool,
    control_steps: usize,
) -> f64 {
    let mut worlds: Vec<World> = (0..n)
        .map(|_| World::new(model.clone(), cfg.clone(), &[]))
        .collect();
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let mut action = vec![0.0f32; model.num_dofs()];
    let start = Instant::now();
    let per_world = control_steps.div_ceil(n);
    for _ in 0..per_world {
        for w in &mut worlds {
            if random {
                for a in &mut action {
                    *a = rng.random_range(-0.5..0.5);
                }
            }
            w.step_control(&action);
            if w.has_fallen() {
                w.reset([0.0, 0.0], 0.0);
            }
        }
    }
    (per_world * n) as f64 / start.elapsed().as_secs_f64()
}

/// Options of [`bench`].
#[derive(Clone, Debug)]
pub struct BenchOptions {
    /// The character measured (default: the shipped humanoid).
    pub model: Arc<CharacterModel>,
    /// Simulation settings measured.
    pub cfg: SimConfig,
    /// Control steps per throughput measurement.
    pub control_steps: usize,
    /// Batch sizes measured.
    pub sizes: Vec<usize>,
    /// Also measure all threads of the global rayon pool with the vectorised environment.
    pub parallel: bool,
    /// Skip the PD-quality figures.
    pub skip_pd: bool,
}

impl Default for BenchOptions {
    fn default() -> Self {
        BenchOptions {
            model: CharacterModel::default_humanoid(),
            cfg: SimConfig::default(),
            control_steps: 3000,
            sizes: vec![1, 16, 64],
            parallel: true,
            skip_pd: false,
        }
    }
}

/// PD-quality figures: pendulum sag ratio, rest/second pose holding error, random-action stress.
#[derive(Clone, Copy, Debug)]
pub struct PdFigures {
    /// Pendulum (2 kg at 0.5 m, kp 100, kd 10): settled sag / ideal.
    pub pendulum_ratio: f32,
    /// Worst per-joint error holding the rest pose, root pinned, 10 s (rad).
    pub rest_pose_error: f32,
    /// Worst per-joint error holding the second pose, root pinned, 10 s after 1 s settling (rad).
    pub second_pose_error: f32,
    /// Random targets in +-1.5 rad every control step, free character, 10 s.
    pub stress: StressResult,
}

/// Measures the PD figures for `cfg`.
pub fn pd_figures(model: &Arc<CharacterModel>, cfg: &SimConfig) -> PdFigures {
    let p = pendulum(cfg, 100.0, 10.0, 5.0);
    let rest = hold_pose(model, cfg, &vec![0.0; model.num_dofs()], 0.0, 10.0);
    let second = hold_pose(model, cfg, &second_pose(model), 1.0, 10.0);
    let stress = random_actions(model, cfg, 1.5, 10.0, 1);
    PdFigures {
        pendulum_ratio: p.ratio(),
        rest_pose_error: rest,
        second_pose_error: second,
        stress,
    }
}

/// Runs the benchmark and prints a Markdown table to stdout.
pub fn bench(opts: &BenchOptions) {
    let model = opts.model.clone();
    let cfg = &opts.cfg;
    println!(
        "config: dt {:.5} s x {} per control step, solver iterations {}, pgs {}, warmstart joints {}, pd {:?}, armature as inertia {}",
        cfg.dt, cfg.steps_per_control, cfg.solver_iterations, cfg.pgs_iterations, cfg.warmstart_joints, cfg.pd_mode, cfg.armature_as_inertia
    );
    if !opts.skip_pd {
        let f = pd_figures(&model, cfg);
        println!("| PD figure | value | target |");
        println!("|---|---|---|");
        println!(
            "| pendulum sag / ideal (kp 100, kd 10, 2 kg at 0.5 m) | {:.3} | <= 1.5 |",
            f.pendulum_ratio
        );
        println!(
            "| rest pose, root pinned, worst joint error over 10 s | {:.4} rad | <= {POSE_ERROR_LIMIT} |",
            f.rest_pose_error
        );
        println!(
            "| second pose, root pinned, worst joint error over 10 s | {:.4} rad | <= {POSE_ERROR_LIMIT} |",
            f.second_pose_error
        );
        println!(
            "| random +-1.5 rad targets 10 s: max joint separation | {:.4} m | <= {SEPARATION_LIMIT} |",
            f.stress.max_separation
        );
        println!(
            "| random +-1.5 rad targets 10 s: max body speed | {:.2} m/s | <= {STRESS_SPEED_LIMIT} |",
            f.stress.max_speed
        );
    }
    println!("| N worlds | actions | threads | control steps/s | per core |");
    println!("|---|---|---|---|---|");
    for &n in &opts.sizes {
        for random in [false, true] {
            let sps = throughput_single_core(&model, cfg, n, random, opts.control_steps);
            println!(
                "| {n} | {} | 1 | {sps:.0} | {sps:.0} |",
                if random { "random" } else { "idle" }
            );
        }
    }
    if opts.parallel {
        let threads = rayon::current_num_threads();
        for &n in &opts.sizes {
            if n < 2 {
                continue;
            }
            for random in [false, true] {
                let sps = super::vec_env::throughput(&model, cfg, n, random, opts.control_steps);
                println!(
                    "| {n} | {} | {threads} | {sps:.0} | {:.0} |",
                    if random { "random" } else { "idle" },
                    sps / threads as f64
                );
            }
        }
    }
}
