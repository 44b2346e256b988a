//! The five downstream tasks of the Task Tokens paper (docs/TASKS.md) behind one trait.
//!
//! Each task owns its per-episode state (targets, segment counters, success flag) and its
//! numbers in one `...Config` struct with the paper's values as `Default`. The heading-frame
//! helpers here are small private glam versions; they will give way to the runtime's
//! observation functions once those land (runtime/src/observation/).

pub mod ceiling;
mod direction;
mod goals;
mod long_jump;
mod reach;
pub mod segments;
pub mod speed_blocks;
mod steering;
mod strike;
mod track;

pub use direction::{speed_error, Direction, DirectionConfig};
pub use goals::{Goals, GoalsConfig};
pub use long_jump::{LongJump, LongJumpConfig};
pub use reach::{Reach, ReachConfig};
pub use segments::{Scoring, Segment, SegmentMeter, SegmentReach, SegmentSpeed};
pub use steering::{Steering, SteeringConfig};
pub use strike::{Strike, StrikeConfig};
pub use track::{
    place_states, DriftRule, Track, TrackConfig, DEFAULT_MAX_DRIFT, DEFAULT_TRACK_CLIPS,
};

use rand_chacha::ChaCha8Rng;
use rapier3d::glamx::{Quat, Vec2, Vec3};
use tasktokens_runtime::observation::BodyState;

use super::adaptive_starts::{StartLayout, StartWeights};
use super::character::BodyRole;
use super::world::{SceneObject, World};

/// Control time step (s): dt = 1/30 (docs/TASKS.md).
pub const CONTROL_DT: f32 = 1.0 / 30.0;

/// Index of the pelvis (root) body: body 0 of every character.
pub const PELVIS: usize = 0;

/// What a task reports after one control step.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct TaskStep {
    /// The task reward of this step.
    pub reward: f32,
    /// The task ends the episode (its own failure or completion rule).
    pub terminate: bool,
}

/// Random draws shared by every environment of a batch in one step: the authors draw one
/// "fresh target?" coin per call for all the environments that change their target together
/// (Direction's walking target, Steering's facing), not one per environment.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct BatchDraws {
    /// Uniform in [0, 1): `[walking target, facing target]`.
    pub coins: [f32; 2],
}

/// One target of a joint-conditioning prompt: where a body should be, some time ahead.
#[derive(Clone, Debug, PartialEq)]
pub struct PromptTarget {
    /// Time offset from now (s).
    pub time_offset: f32,
    /// The body, by its role (one of the conditioning bodies).
    pub body: BodyRole,
    /// Target world position, if constrained.
    pub position: Option<[f32; 3]>,
    /// Target world rotation (x, y, z, w), if constrained.
    pub rotation: Option<[f32; 4]>,
    /// Target root heading (yaw about world z, rad), if constrained.
    pub root_heading: Option<f32>,
    /// Target root xy velocity (m/s), if constrained.
    pub root_velocity: Option<[f32; 2]>,
}

/// A joint-conditioning prompt: pose targets plus an optional text prompt.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Prompt {
    /// Pose targets.
    pub targets: Vec<PromptTarget>,
    /// Text prompt, where the task uses one (Strike near the box).
    pub text: Option<&'static str>,
}

/// One of the five tasks: observation, reward, success, resampling, termination, prompt.
pub trait Task: Send {
    /// Task name as in the paper.
    fn name(&self) -> &'static str;
    /// Size of the task observation. The encoder input appends the current-pose values to it
    /// (`PoseInput`, composed by the runtime's `task_encoder_input`).
    fn obs_size(&self) -> usize;
    /// Scene objects the task's world must hold.
    fn scene(&self) -> Vec<SceneObject> {
        Vec::new()
    }
    /// Starts an episode: places the character (the world was just reset to the rest pose)
    /// and the scene objects, samples the first targets. By default the character stands at the
    /// origin with a random yaw and the task [`Task::begin`]s there.
    fn reset(&mut self, world: &mut World, rng: &mut ChaCha8Rng) {
        direction::reset_character(world, rng);
        self.begin(world, rng);
    }
    /// Starts the task on a character already moving in the world (a task switch at run time):
    /// samples targets and places scene objects relative to where the character is, without
    /// moving it. Tasks tied to a fixed layout (Long Jump's corridor) reset instead.
    fn begin(&mut self, world: &mut World, rng: &mut ChaCha8Rng);
    /// After a control step: reward, task termination, success bookkeeping, then resampling of
    /// targets whose time has come.
    fn step(&mut self, world: &World, rng: &mut ChaCha8Rng) -> TaskStep;
    /// Writes the task observation (`obs_size` floats).
    fn observe(&self, world: &World, out: &mut [f32]);
    /// Receives this step's batch-wide draws, before [`Task::step`] and [`Task::reset`]
    /// (ignored by tasks without shared draws).
    fn set_batch_draws(&mut self, _draws: &BatchDraws) {}
    /// Where this task's episodes can start, cut into cells for adaptive starts
    /// ([`crate::sim::adaptive_starts`]); `None` for tasks without such a timeline.
    fn start_layout(&self) -> Option<StartLayout> {
        None
    }
    /// The cell of [`Task::start_layout`] the episode is in now.
    fn start_cell(&self) -> Option<usize> {
        None
    }
    /// The start chances per cell that the next [`Task::reset`] draws from, where the batch
    /// adapts its starts (tasks with a layout; the others ignore them).
    fn set_start_weights(&mut self, _weights: &StartWeights) {}
    /// The strict per-episode verdict so far: every measured step of every target segment
    /// passed (per-episode tasks: their success test). Read at the episode's end or when an
    /// early-termination rule first fires.
    fn success(&self) -> bool;
    /// The per-episode verdict of the paper's evaluation, where it differs from [`Task::success`]
    /// (Strike: toppled at the last step; Long Jump: the last landing's length).
    fn protocol_success(&self) -> bool {
        self.success()
    }
    /// The episode ended: closes its open target segment and returns the episode's recorded
    /// segments. Tasks scored per episode return one segment holding
    /// [`Task::protocol_success`] (with 0 measured steps).
    fn end_episode(&mut self) -> Vec<Segment> {
        vec![Segment {
            passed: self.protocol_success(),
            measured_steps: 0,
            last: true,
            scored: true,
            speed: None,
            reach: None,
        }]
    }
    /// The joint-conditioning prompt for the current state (`None` where the task has none).
    fn prompt(&self, world: &World) -> Option<Prompt>;
    /// A reference action (69, action units) the policy adds to its own output, where the task
    /// authors one (Goals with a reference gait); `None` for the paper's tasks.
    fn reference_action(&self) -> Option<&[f32]> {
        None
    }
    /// The name of the motion clip the task's reference follows now (Track; a mirror image is
    /// `{name}_mirrored`); `None` for tasks without one.
    fn reference_clip(&self) -> Option<&str> {
        None
    }
    /// The velocity (m/s, world xy) the virtual assistant of pretraining pulls the pelvis
    /// towards ([`crate::sim::SimConfig::assist`]); `None` for the paper's tasks.
    fn assist_velocity(&self) -> Option<[f32; 2]> {
        None
    }
    /// Measurements of the episode beyond success and return, as `(name, value)` (Track: the
    /// mean body position error); read when the episode ends.
    fn metrics(&self) -> Vec<(&'static str, f32)> {
        Vec::new()
    }
    /// Whether the standard fall rule (docs/SIMULATOR.md) ends the episode (Long Jump has its own).
    fn uses_standard_fall(&self) -> bool {
        true
    }
}

/// The five tasks by name.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TaskKind {
    /// Walk in a target direction at a target speed.
    Direction,
    /// Walk in one direction while facing another.
    Steering,
    /// Touch a point with the right hand.
    Reach,
    /// Walk to a standing box and knock it over.
    Strike,
    /// Run down a corridor and jump past a line.
    LongJump,
    /// Follow random stand / walk-and-face goals: the pretraining task of our BFM (not one of
    /// the paper's five).
    Goals,
    /// Goals with the procedural reference gait (`crate::sim::gait`): the gait-assisted expert.
    GoalsGait,
    /// Follow the bundled walk and run clips, mirrored and time-warped
    /// (`crate::sim::tasks::Track`): the tracking expert of the motion-capture BFM.
    Track,
}

impl TaskKind {
    /// All five, in the paper's table order.
    pub const ALL: [TaskKind; 5] = [
        TaskKind::Reach,
        TaskKind::Direction,
        TaskKind::Steering,
        TaskKind::LongJump,
        TaskKind::Strike,
    ];

    /// A fresh task with the paper's numbers.
    pub fn build(self) -> Box<dyn Task> {
        match self {
            TaskKind::Direction => Box::new(Direction::new(DirectionConfig::default())),
            TaskKind::Steering => Box::new(Steering::new(SteeringConfig::default())),
            TaskKind::Reach => Box::new(Reach::new(ReachConfig::default())),
            TaskKind::Strike => Box::new(Strike::new(StrikeConfig::default())),
            TaskKind::LongJump => Box::new(LongJump::new(LongJumpConfig::default())),
            TaskKind::Goals => Box::new(Goals::new(GoalsConfig::default())),
            TaskKind::GoalsGait => Box::new(Goals::new(GoalsConfig::with_gait())),
            TaskKind::Track => Box::new(Track::new(TrackConfig::default())),
        }
    }

    /// [`Self::build`] with the task settings `cfg` holds (Direction's prompt turn rate).
    pub fn build_for(self, cfg: &crate::sim::vec_env::VecEnvConfig) -> Box<dyn Task> {
        match self {
            TaskKind::Direction if cfg.prompt_turn_rate.is_some() => {
                Box::new(Direction::new(DirectionConfig {
                    prompt_turn_rate: cfg.prompt_turn_rate,
                    ..DirectionConfig::default()
                }))
            }
            _ => self.build(),
        }
    }

    /// Parses a task name (case-insensitive; "long_jump" or "longjump"; "goals" for the
    /// pretraining task, "goals_gait" for it with the reference gait, "track" for the tracking
    /// task).
    pub fn parse(name: &str) -> Option<Self> {
        match name
            .to_ascii_lowercase()
            .replace(['_', '-', ' '], "")
            .as_str()
        {
            "direction" => Some(TaskKind::Direction),
            "steering" => Some(TaskKind::Steering),
            "reach" => Some(TaskKind::Reach),
            "strike" => Some(TaskKind::Strike),
            "longjump" => Some(TaskKind::LongJump),
            "goals" => Some(TaskKind::Goals),
            "goalsgait" => Some(TaskKind::GoalsGait),
            "track" => Some(TaskKind::Track),
            _ => None,
        }
    }
}

// ---- small glam helpers (to be replaced by the runtime's observation functions) ----

pub(crate) fn pos(b: &BodyState) -> Vec3 {
    Vec3::from_array(b.position)
}

pub(crate) fn rot(b: &BodyState) -> Quat {
    Quat::from_array(b.rotation)
}

/// Heading (yaw) of a rotation: the angle of its x axis projected on the ground plane.
pub fn heading_of(q: Quat) -> f32 {
    let x = q * Vec3::X;
    x.y.atan2(x.x)
}

/// Rotates a world vector into the heading frame of yaw `heading`.
pub(crate) fn to_heading(heading: f32, v: Vec3) -> Vec3 {
    Quat::from_rotation_z(-heading) * v
}

/// Unit vector of a ground-plane angle.
pub(crate) fn dir2(angle: f32) -> Vec2 {
    Vec2::new(angle.cos(), angle.sin())
}

/// Tangent-normal 6-D of a rotation: [R*(1,0,0), R*(0,0,1)].
pub(crate) fn tan_norm(q: Quat) -> [f32; 6] {
    let t = q * Vec3::X;
    let n = q * Vec3::Z;
    [t.x, t.y, t.z, n.x, n.y, n.z]
}

/// Rotation about world z by `yaw` as x, y, z, w.
pub(crate) fn yaw_quat(yaw: f32) -> [f32; 4] {
    Quat::from_rotation_z(yaw).to_array()
}

/// Wraps an angle to [-pi, pi].
pub(crate) fn wrap(a: f32) -> f32 {
    let two_pi = 2.0 * std::f32::consts::PI;
    let mut a = (a + std::f32::consts::PI) % two_pi;
    if a < 0.0 {
        a += two_pi;
    }
    a - std::f32::consts::PI
}

#[cfg(test)]
pub(crate) mod test_util {
    use std::sync::Arc;

    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    use crate::sim::character::{CharacterModel, SimConfig};
    use crate::sim::world::World;

    use super::Task;

    /// A world for `task`, reset and with the task reset, and its rng.
    pub fn world_for(task: &mut dyn Task) -> (World, ChaCha8Rng) {
        let model: Arc<CharacterModel> = CharacterModel::default_humanoid();
        let mut world = World::new(model, SimConfig::default(), &task.scene());
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        world.reset([0.0, 0.0], 0.0);
        task.reset(&mut world, &mut rng);
        (world, rng)
    }

    /// Moves the whole character rigidly by `dxyz` and sets every body's linear velocity.
    pub fn shift_character(world: &mut World, d: [f32; 3], vel: [f32; 3]) {
        use rapier3d::glamx::Vec3;
        let handles = world.character.bodies.clone();
        for h in handles {
            let rb = &mut world.rigid_bodies_mut()[h];
            let mut p = *rb.position();
            p.translation += Vec3::from_array(d);
            rb.set_position(p, true);
            rb.set_linvel(Vec3::from_array(vel), true);
        }
        world.refresh();
    }
}
