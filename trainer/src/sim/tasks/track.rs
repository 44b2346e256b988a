//! Track: follow a motion clip (the tracking expert of the motion-capture BFM, DeepMimic / PHC
//! style; not one of the paper's five tasks).
//!
//! Each episode draws a clip and a start time, turns the clip to a random heading and starts the
//! character in the clip's pose and velocities at that time (reference-state initialisation,
//! [`World::set_kinematic_state`]). The expert observes, for two reference frames ahead
//! ([`TrackConfig::lookahead`]), where every body should be relative to where it is and to the
//! character's root, and its rotation error; it adds the reference's joint angles to its own
//! output ([`Task::reference_action`]). The reward is PHC's: body positions, rotations and
//! velocities against the reference's. By default the clips come with their mirror images and
//! each episode plays its clip 0.75-1.3x as fast ([`TrackConfig::time_warp`]). The episode ends
//! when the character drifts more than [`TrackConfig::max_drift`] from its reference (a failure;
//! by default when any body does, [`DriftRule`]), or when a clip that does not loop ends (a
//! success).

use std::sync::Arc;

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rapier3d::glamx::{Quat, Vec3};
use rapier3d::prelude::Pose;
use tasktokens_runtime::observation::BodyState;

use super::{
    heading_of, pos, rot, tan_norm, to_heading, Prompt, PromptTarget, Task, TaskStep, CONTROL_DT,
};
use crate::motion::standing::STAND;
use crate::motion::{bundled, kinematics, MotionClip};
use crate::sim::adaptive_starts::{draw_cell, StartGroup, StartLayout, StartWeights};
use crate::sim::character::BodyRole;
use crate::sim::world::World;

/// The Track task's numbers.
#[derive(Clone, Debug)]
pub struct TrackConfig {
    /// The clips, one drawn at each reset (by `clip_weights`).
    pub clips: Vec<Arc<MotionClip>>,
    /// Relative chance of each clip at a reset, one per clip; empty draws them uniformly.
    pub clip_weights: Vec<f32>,
    /// Control steps ahead of each observed reference frame.
    pub lookahead: [usize; 2],
    /// Control steps ahead of the reference pose whose joint angles are the reference action
    /// (1: the next step's). The PD lags a moving target by about `kd / kp` (0.1 s, 3 steps,
    /// on the shipped humanoid): a pose further ahead makes a zero residual lead by that lag.
    pub reference_lead: usize,
    /// Chance that a reset whose start time falls within a clip's searched path
    /// ([`MotionClip::pd_path`]) starts on that path instead of in the reference's state (0:
    /// never). Start times are drawn as usual, over the clip's whole start span. The path and
    /// the targets were searched at a time warp of 1; at other warps they are used as they are
    /// (the path's velocities scaled), and the policy's residual makes up the difference.
    pub path_starts: f32,
    /// A drift beyond this (m, measured by `drift_rule`) ends the episode as a failure.
    pub max_drift: f32,
    /// How the drift compared with `max_drift` is measured.
    pub drift_rule: DriftRule,
    /// Reward weights and error scales: `w exp(-k e)` for mean squared body position error
    /// (m^2), rotation error (rad^2), linear and angular velocity errors.
    pub weights: [f32; 4],
    /// See `weights`.
    pub scales: [f32; 4],
    /// Time kept clear of a non-looping clip's end when drawing a start (s).
    pub end_margin: f32,
    /// Start each episode at a random time of the clip (training); otherwise at its beginning
    /// (evaluation of whole clips).
    pub random_start: bool,
    /// Length of the cells the clips' start times are cut into for adaptive starts
    /// ([`Task::start_layout`], [`crate::sim::adaptive_starts`]; s of clip time).
    pub start_cell_seconds: f32,
    /// Range of the per-episode time warp: the clip plays this many times faster (uniform;
    /// `[1, 1]` plays it as recorded). 0.75-1.3 turns the 3.2 m/s run into 2.4-4.1 m/s.
    pub time_warp: [f32; 2],
    /// Switches to another clip per second (0: never): the reference jumps to the frame of
    /// another clip whose pose is nearest the current one, placed to continue from where the
    /// current reference stands and faces, so that the expert learns transitions.
    pub switch_rate: f32,
    /// Near target poses of the distillation prompt (control steps ahead, inclusive range) and
    /// the far one (s), as Goals' prompt has them.
    pub prompt_near_steps: [usize; 2],
    /// See `prompt_near_steps`.
    pub prompt_far_seconds: f32,
    /// Always prompt with this entry of [`PROMPT_BODY_SETS`] (evaluation of one prompt kind);
    /// `None` draws one per episode and at each clip switch.
    pub prompt_set: Option<usize>,
}

/// The drift from the reference that loses a Track episode by default, and the issue's
/// success test of a tracker (m): no body further than this.
pub const DEFAULT_MAX_DRIFT: f32 = 0.5;

/// How [`Track`] measures a character's drift from its reference at one step.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum DriftRule {
    /// The distance of the body furthest from its reference: the success test, and
    /// the tracker's training termination in ProtoMotions (`max_joint_err`, at 0.25 m).
    #[default]
    AnyBody,
    /// The mean over bodies of their distances to the reference: ProtoMotions' success test
    /// when it evaluates a tracker (a clip fails where this exceeds 0.5 m at any frame).
    MeanOfBodies,
}

/// The bodies a prompt may show (MaskedMimic's conditioning bodies): the full set, then the
/// sparse prompts a student must follow. One is drawn per episode and at each clip switch.
pub const PROMPT_BODY_SETS: [&[BodyRole]; 7] = [
    &BodyRole::CONDITIONING,
    &[BodyRole::Root],
    &[BodyRole::Root, BodyRole::Head],
    &[BodyRole::LeftHand],
    &[BodyRole::RightHand],
    &[BodyRole::LeftFoot],
    &[BodyRole::RightFoot],
];

impl TrackConfig {
    /// The bundled clips `names` with PHC's reward numbers, played as recorded.
    pub fn with_clips(names: &[&str]) -> anyhow::Result<Self> {
        let clips = names
            .iter()
            .map(|n| bundled(n).map(Arc::new))
            .collect::<anyhow::Result<_>>()?;
        Ok(TrackConfig {
            clips,
            clip_weights: Vec::new(),
            lookahead: [1, 5],
            reference_lead: 1,
            path_starts: 0.0,
            max_drift: DEFAULT_MAX_DRIFT,
            drift_rule: DriftRule::AnyBody,
            weights: [0.5, 0.3, 0.1, 0.1],
            scales: [100.0, 10.0, 0.1, 0.1],
            end_margin: 0.5,
            random_start: true,
            start_cell_seconds: 0.25,
            time_warp: [1.0, 1.0],
            switch_rate: 0.0,
            prompt_near_steps: [4, 10],
            prompt_far_seconds: 1.0,
            prompt_set: None,
        })
    }

    /// Adds the left-right mirror image of every clip ([`MotionClip::mirrored`]), each
    /// weighted as its original.
    pub fn with_mirrors(mut self) -> anyhow::Result<Self> {
        let mirrors = self
            .clips
            .iter()
            .map(|c| c.mirrored().map(Arc::new))
            .collect::<anyhow::Result<Vec<_>>>()?;
        self.clips.extend(mirrors);
        self.clip_weights.extend_from_within(..);
        Ok(self)
    }

    /// Sets the relative chance at a reset of every clip named `name` and of its mirror image
    /// (`{name}_mirrored`); fails, naming the clips there are, when none is.
    pub fn with_clip_weight(mut self, name: &str, weight: f32) -> anyhow::Result<Self> {
        if !(weight >= 0.0 && weight.is_finite()) {
            anyhow::bail!("clip weight {name}={weight}: a weight is a finite number >= 0");
        }
        if self.clip_weights.is_empty() {
            self.clip_weights = vec![1.0; self.clips.len()];
        }
        let mirrored = format!("{name}_mirrored");
        let mut found = false;
        for (c, w) in self.clips.iter().zip(&mut self.clip_weights) {
            if c.name == name || c.name == mirrored {
                *w = weight;
                found = true;
            }
        }
        if !found {
            let names: Vec<&str> = self
                .clips
                .iter()
                .map(|c| c.name.as_str())
                .filter(|n| !n.ends_with("_mirrored"))
                .collect();
            anyhow::bail!(
                "clip weight {name}={weight}: no clip `{name}` (the clips: {})",
                names.join(", ")
            );
        }
        if self.clip_weights.iter().sum::<f32>() <= 0.0 {
            anyhow::bail!("clip weights: at least one clip needs a weight above 0");
        }
        Ok(self)
    }

    /// Each clip's [`MotionClip::content_hash`] by name, mirror images aside (a mirror is
    /// made from its original).
    pub fn clip_hashes(&self) -> std::collections::BTreeMap<String, String> {
        (self.clips.iter())
            .filter(|c| !c.name.ends_with("_mirrored"))
            .map(|c| (c.name.clone(), c.content_hash()))
            .collect()
    }

    /// [`Self::with_clip_weight`] for each `(name, weight)` in turn.
    pub fn with_clip_weights(self, weights: &[(String, f32)]) -> anyhow::Result<Self> {
        weights
            .iter()
            .try_fold(self, |t, (name, w)| t.with_clip_weight(name, *w))
    }

    /// The clips `names` with their relative chances at a reset.
    pub fn with_weighted_clips(clips: &[(&str, f32)]) -> anyhow::Result<Self> {
        let names: Vec<&str> = clips.iter().map(|(n, _)| *n).collect();
        Ok(TrackConfig {
            clip_weights: clips.iter().map(|(_, w)| *w).collect(),
            ..Self::with_clips(&names)?
        })
    }

    /// The default task's settings (mirror images, time warp, clip switches) on the motion
    /// files `paths` (`*.motion.safetensors`, e.g. from `tasktokens motion import`), each
    /// checked against the default humanoid, drawn uniformly.
    pub fn from_files(paths: &[std::path::PathBuf]) -> anyhow::Result<Self> {
        use anyhow::Context;
        anyhow::ensure!(!paths.is_empty(), "no motion files given");
        let model = crate::sim::CharacterModel::default_humanoid();
        let clips = paths
            .iter()
            .map(|p| {
                let clip =
                    MotionClip::load(p).with_context(|| format!("motion {}", p.display()))?;
                clip.validate(Some(&model))
                    .with_context(|| format!("motion {}", p.display()))?;
                Ok(Arc::new(clip))
            })
            .collect::<anyhow::Result<Vec<_>>>()?;
        let defaults = TrackConfig::default();
        TrackConfig {
            clips,
            clip_weights: Vec::new(),
            ..defaults
        }
        .with_mirrors()
    }

    /// The prompt's body set for a new episode or clip: `prompt_set`, else drawn.
    fn draw_prompt_set(&self, rng: &mut ChaCha8Rng) -> usize {
        self.prompt_set
            .unwrap_or_else(|| rng.random_range(0..PROMPT_BODY_SETS.len()))
    }

    /// The times a clip's episodes may start at: the whole of a looping clip, a non-looping
    /// one but for `end_margin` (s).
    fn start_span(&self, clip: &MotionClip) -> f32 {
        if clip.looping {
            clip.duration()
        } else {
            (clip.duration() - self.end_margin).max(0.0)
        }
    }

    /// Start cells of clip `clip` ([`Self::start_cell_seconds`]; at least 1; a last cell
    /// thinner than a thousandth of a cell is none), and the share of a whole cell the last
    /// covers.
    fn start_cells(&self, clip: &MotionClip) -> (usize, f32) {
        let length = self.start_span(clip) / self.start_cell_seconds;
        let cells = ((length - 1e-3).ceil() as usize).max(1);
        (cells, (length - (cells - 1) as f32).clamp(1e-3, 1.0))
    }

    /// Draws a clip index by `clip_weights`.
    fn draw_clip(&self, rng: &mut ChaCha8Rng) -> usize {
        if self.clip_weights.is_empty() {
            return rng.random_range(0..self.clips.len());
        }
        let total: f32 = self.clip_weights.iter().sum();
        let mut x = rng.random::<f32>() * total;
        for (c, w) in self.clip_weights.iter().enumerate() {
            if x < *w {
                return c;
            }
            x -= w;
        }
        self.clips.len() - 1
    }
}

/// The clips of the default Track task and their relative chances: standing still, walk, the
/// run (the hardest, so drawn most), the four walking turns, kick, punch and jump.
pub const DEFAULT_TRACK_CLIPS: [(&str, f32); 10] = [
    ("stand", 0.5),
    ("walk", 1.0),
    ("run", 3.0),
    ("turn_left0", 0.5),
    ("turn_left1", 0.5),
    ("turn_right0", 0.5),
    ("turn_right1", 0.5),
    ("kick", 1.0),
    ("punch", 1.0),
    ("jump", 1.0),
];

impl Default for TrackConfig {
    /// [`DEFAULT_TRACK_CLIPS`] and their mirror images, time-warped 0.75-1.3x, switching clips
    /// every 5 s on average.
    fn default() -> Self {
        let cfg = Self::with_weighted_clips(&DEFAULT_TRACK_CLIPS)
            .and_then(Self::with_mirrors)
            .expect("the bundled clips load and mirror");
        TrackConfig {
            time_warp: [0.75, 1.3],
            switch_rate: 0.2,
            ..cfg
        }
    }
}

/// The reference at one time: world poses and velocities of every body.
#[derive(Clone, Debug, Default)]
struct Reference {
    poses: Vec<Pose>,
    linear: Vec<Vec3>,
    angular: Vec<Vec3>,
}

/// The Track task (see the module docs).
#[derive(Clone, Debug)]
pub struct Track {
    cfg: TrackConfig,
    clip: usize,
    /// Clip time of the current step (s).
    time: f32,
    /// This episode's time warp: clip seconds per second.
    warp: f32,
    /// Index into [`PROMPT_BODY_SETS`] of the bodies the prompt shows.
    prompt_bodies: usize,
    /// The clip's placement in the world (heading and start position).
    placement: Pose,
    /// Where, and facing which way, resets place the clip's start ([`Track::anchor_at`]);
    /// `None`: at the origin, facing a random way.
    anchor: Option<([f32; 2], f32)>,
    /// The reference now, and its body poses at each lookahead.
    now: Reference,
    ahead: [Vec<Pose>; 2],
    /// The reference's joint angles one step ahead, in action units (angle / pi).
    reference_action: Vec<f32>,
    /// The first start cell of each clip ([`Task::start_layout`]), and the chances per cell
    /// the next reset draws from, where the batch adapts its starts.
    cell_offsets: Vec<usize>,
    start_weights: Option<StartWeights>,
    failed: bool,
    /// The body furthest from its reference at the step the episode was lost, and that time
    /// into the episode (s).
    lost_by: Option<(usize, f32)>,
    /// Sum over steps of the mean body position error (m), the steps, and the largest drift.
    error_sum: f32,
    steps: usize,
    worst_drift: f32,
    /// The largest mean distance of the bodies from their references at a step this episode.
    worst_mean_drift: f32,
    /// The current speed window: where the character's and the reference's roots started it
    /// (ground plane), and its steps so far; then the windows completed and those whose speeds
    /// matched ([`SPEED_WINDOW_STEPS`], [`SPEED_TOLERANCE`]).
    window_start: [Vec3; 2],
    window_steps: usize,
    windows: usize,
    windows_matched: usize,
    /// Direction's per-step speed rule over the episode's blocks.
    blocks: super::speed_blocks::SpeedBlocks,
}

/// Control steps of one speed window (1 s).
pub const SPEED_WINDOW_STEPS: usize = 30;

/// A window's root speed matches the reference's within this fraction of it, or within
/// [`SPEED_FLOOR`] where that is more (a reference that stands still).
pub const SPEED_TOLERANCE: f32 = 0.2;

/// See [`SPEED_TOLERANCE`] (m/s).
pub const SPEED_FLOOR: f32 = 0.1;

impl Track {
    /// This episode's time warp (clip seconds per second).
    pub fn warp(&self) -> f32 {
        self.warp
    }

    /// A Track task over `cfg`'s clips.
    ///
    /// # Panics
    /// When `cfg` has no clips.
    pub fn new(cfg: TrackConfig) -> Self {
        assert!(!cfg.clips.is_empty(), "Track needs at least one clip");
        assert!(
            cfg.clip_weights.is_empty() || cfg.clip_weights.len() == cfg.clips.len(),
            "Track: {} clip weights for {} clips",
            cfg.clip_weights.len(),
            cfg.clips.len()
        );
        // Sized before the first reset: the environments read the sizes from a fresh task.
        let dofs = 3 * cfg.clips[0].num_joints();
        assert!(
            cfg.start_cell_seconds > 0.0,
            "Track: start cells of {} s",
            cfg.start_cell_seconds
        );
        let cell_offsets = cfg
            .clips
            .iter()
            .scan(0, |first, c| {
                let here = *first;
                *first += cfg.start_cells(c).0;
                Some(here)
            })
            .collect();
        Track {
            cell_offsets,
            start_weights: None,
            cfg,
            clip: 0,
            time: 0.0,
            warp: 1.0,
            prompt_bodies: 0,
            placement: Pose::IDENTITY,
            anchor: None,
            now: Reference::default(),
            ahead: Default::default(),
            reference_action: vec![0.0; dofs],
            failed: false,
            lost_by: None,
            error_sum: 0.0,
            steps: 0,
            worst_drift: 0.0,
            worst_mean_drift: 0.0,
            window_start: [Vec3::ZERO; 2],
            window_steps: 0,
            windows: 0,
            windows_matched: 0,
            blocks: Default::default(),
        }
    }

    /// Makes the next resets start the clip with its root at `xy` (world ground plane, m) and
    /// its pelvis facing `heading` (yaw about world z, rad), e.g. where a character stands,
    /// instead of at the origin facing a random way. The random draws stay the same.
    pub fn anchor_at(&mut self, xy: [f32; 2], heading: f32) {
        self.anchor = Some((xy, heading));
    }

    /// The clip's placement in the world this episode (clip frame to world frame).
    pub fn placement(&self) -> Pose {
        self.placement
    }

    /// The mean over this episode's steps of the mean body position error (m; the
    /// `mean_body_error_m` metric).
    pub fn mean_error(&self) -> f32 {
        self.error_sum / self.steps.max(1) as f32
    }

    /// The clip being tracked.
    pub fn clip(&self) -> &MotionClip {
        &self.cfg.clips[self.clip]
    }

    /// The clip time of the current step (s).
    pub fn time(&self) -> f32 {
        self.time
    }

    /// The reference at clip time `t`, placed in the world (velocities in world time, so
    /// scaled by the time warp).
    fn reference(&self, world: &World, t: f32) -> Reference {
        let h = 0.5 * CONTROL_DT;
        let at = |t: f32| self.reference_poses(world, t);
        let (poses, before, after) = (at(t), at(t - h), at(t + h));
        let linear = before
            .iter()
            .zip(&after)
            .map(|(a, b)| (b.translation - a.translation) * self.warp / (2.0 * h))
            .collect();
        let angular = before
            .iter()
            .zip(&after)
            .map(|(a, b)| kinematics::angular_velocity(a.rotation, b.rotation, 2.0 * h) * self.warp)
            .collect();
        Reference {
            poses,
            linear,
            angular,
        }
    }

    /// The reference's body poses at clip time `t`, placed in the world.
    /// The reference root's heading (rad) and ground velocity (m/s of wall time, over the next
    /// control step) at clip time `t`.
    fn reference_root_motion(&self, t: f32) -> (f32, [f32; 2]) {
        let at = |t: f32| self.placement * self.clip().sample(t).0;
        let (now, next) = (at(t), at(t + CONTROL_DT * self.warp));
        let v = (next.translation - now.translation) / CONTROL_DT;
        (heading_of(now.rotation), [v.x, v.y])
    }

    fn reference_poses(&self, world: &World, t: f32) -> Vec<Pose> {
        let (root, local) = self.clip().sample(t);
        kinematics::body_poses(&world.model, self.placement * root, &local)
    }

    /// Recomputes what looks ahead of the current time: the observed reference frames and the
    /// reference action (`now` is the caller's).
    fn update_ahead(&mut self, world: &World) {
        for k in 0..2 {
            let ahead = self.cfg.lookahead[k] as f32 * CONTROL_DT * self.warp;
            self.ahead[k] = self.reference_poses(world, self.time + ahead);
        }
        // Searched targets where the clip has them, else the reference's pose `lead` steps on.
        let local = self.clip().sample_targets(self.time).unwrap_or_else(|| {
            let lead = self.cfg.reference_lead as f32 * CONTROL_DT * self.warp;
            self.clip().sample(self.time + lead).1
        });
        self.reference_action = kinematics::joint_angles(&world.model, &local)
            .into_iter()
            .map(|a| a / std::f32::consts::PI)
            .collect();
    }

    /// Jumps to the frame of another clip whose pose is nearest the current reference's (joint
    /// rotations and root height), placed so that its root continues from the current
    /// reference's ground position and heading.
    fn switch_clip(&mut self) {
        let (root, local) = self.clip().sample(self.time);
        let mut best: Option<(f32, usize, usize)> = None;
        for (c, clip) in self.cfg.clips.iter().enumerate() {
            if c == self.clip {
                continue;
            }
            for f in 0..clip.num_frames().saturating_sub(1) {
                let pose: f32 = local
                    .iter()
                    .zip(clip.local(f))
                    .map(|(a, b)| a.angle_between(*b).powi(2))
                    .sum();
                let height = root.translation.z - clip.root_position[f].z;
                let d = pose + 10.0 * height * height;
                if best.is_none_or(|(bd, _, _)| d < bd) {
                    best = Some((d, c, f));
                }
            }
        }
        let Some((_, c, f)) = best else { return };
        let ground = |p: Pose| {
            Pose::from_parts(
                Vec3::new(p.translation.x, p.translation.y, 0.0),
                Quat::from_rotation_z(heading_of(p.rotation)),
            )
        };
        let next = &self.cfg.clips[c];
        let t = f as f32 * next.frame_time;
        let (next_root, _) = next.sample(t);
        self.placement = ground(self.placement * root) * ground(next_root).inverse();
        self.clip = c;
        self.time = t;
    }

    /// Whether a non-looping clip has reached its end.
    fn clip_over(&self) -> bool {
        !self.clip().looping && self.time >= self.clip().duration()
    }

    /// Starts a speed window at the current step.
    fn start_window(&mut self, world: &World) {
        self.window_start = [pos(&world.body_states()[0]), self.now.poses[0].translation];
        self.window_steps = 0;
    }

    /// The body furthest from its reference now, and its distance (m).
    pub fn furthest_body(&self, world: &World) -> (usize, f32) {
        world
            .body_states()
            .iter()
            .zip(&self.now.poses)
            .map(|(b, r)| (pos(b) - r.translation).length())
            .enumerate()
            .fold((0, 0.0), |a, (i, d)| if d >= a.1 { (i, d) } else { a })
    }

    /// The largest distance of a body from its reference now (m).
    pub fn max_drift(&self, world: &World) -> f32 {
        self.furthest_body(world).1
    }
}

/// Body states given in a frame `p` maps to the world: poses moved by `p`, velocities turned
/// by it and scaled by `velocity_scale` (a time warp).
pub fn place_states(p: Pose, velocity_scale: f32, states: &[BodyState]) -> Vec<BodyState> {
    let turn = |v: [f32; 3]| (p.rotation * Vec3::from_array(v) * velocity_scale).to_array();
    states
        .iter()
        .map(|s| BodyState {
            position: (p * Vec3::from_array(s.position)).to_array(),
            rotation: (p.rotation * Quat::from_array(s.rotation)).to_array(),
            linear_velocity: turn(s.linear_velocity),
            angular_velocity: turn(s.angular_velocity),
        })
        .collect()
}

impl Task for Track {
    fn name(&self) -> &'static str {
        "Track"
    }

    /// Per lookahead frame and body: the reference position minus the body's, and the
    /// reference position minus the root's (both in the root's heading frame), and the rotation
    /// from the body's to the reference's (tangent-normal 6-D): 2 x 24 x 12.
    fn obs_size(&self) -> usize {
        2 * self.clip().num_joints().saturating_add(1) * 12
    }

    fn reset(&mut self, world: &mut World, rng: &mut ChaCha8Rng) {
        match (&self.start_weights, self.cfg.random_start) {
            (Some(weights), true) => {
                // Adaptive starts: a cell by the batch's chances, a time within it.
                let cell = draw_cell(weights, rng);
                self.clip = self.cell_offsets.partition_point(|f| *f <= cell) - 1;
                let clip = &self.cfg.clips[self.clip];
                let k = cell - self.cell_offsets[self.clip];
                let (cells, last_width) = self.cfg.start_cells(clip);
                let width = if k + 1 == cells { last_width } else { 1.0 };
                let t = (k as f32 + width * rng.random::<f32>()) * self.cfg.start_cell_seconds;
                self.time = t.min(self.cfg.start_span(clip));
            }
            _ => {
                self.clip = self.cfg.draw_clip(rng);
                let span = self.cfg.start_span(&self.cfg.clips[self.clip]);
                self.time = if self.cfg.random_start {
                    rng.random::<f32>() * span
                } else {
                    0.0
                };
            }
        }
        let clip = self.cfg.clips[self.clip].clone();
        self.prompt_bodies = self.cfg.draw_prompt_set(rng);
        let [lo, hi] = self.cfg.time_warp;
        self.warp = lo + (hi - lo) * rng.random::<f32>();
        let yaw = rng.random::<f32>() * std::f32::consts::TAU;
        let (root, _) = clip.sample(self.time);
        let start = root.translation;
        let to_origin = Pose::from_translation(Vec3::new(-start.x, -start.y, 0.0));
        self.placement = match self.anchor {
            None => Pose::from_rotation(Quat::from_rotation_z(yaw)) * to_origin,
            Some((xy, heading)) => {
                let turn = heading - heading_of(root.rotation);
                Pose::from_translation(Vec3::new(xy[0], xy[1], 0.0))
                    * Pose::from_rotation(Quat::from_rotation_z(turn))
                    * to_origin
            }
        };
        self.failed = false;
        self.lost_by = None;
        (self.error_sum, self.steps) = (0.0, 0);
        (self.worst_drift, self.worst_mean_drift) = (0.0, 0.0);
        self.now = self.reference(world, self.time);
        self.update_ahead(world);
        // A start on the searched path (drawn only where one can be: other runs' draws stay).
        let on_path = (self.cfg.path_starts > 0.0)
            .then(|| clip.sample_path(self.time))
            .flatten()
            .filter(|_| rng.random::<f32>() < self.cfg.path_starts);
        match on_path {
            Some(states) => {
                world.set_body_states(&place_states(self.placement, self.warp, &states))
            }
            None => world
                .set_kinematic_state(&self.now.poses, Some((&self.now.linear, &self.now.angular))),
        }
        (self.windows, self.windows_matched) = (0, 0);
        self.start_window(world);
        self.blocks.start(
            pos(&world.body_states()[0]).truncate(),
            self.now.poses[0].translation.truncate(),
        );
    }

    fn begin(&mut self, world: &mut World, rng: &mut ChaCha8Rng) {
        // A tracking episode starts from the clip's own pose.
        self.reset(world, rng);
    }

    fn step(&mut self, world: &World, rng: &mut ChaCha8Rng) -> TaskStep {
        self.time += CONTROL_DT * self.warp;
        self.now = self.reference(world, self.time);
        let states = world.body_states();
        let n = states.len() as f32;
        let mut e = [0f32; 4];
        let mut distance = 0f32;
        // The body furthest from its reference, and its distance (the drift by one body).
        let mut furthest = (0usize, 0f32);
        for (b, s) in states.iter().enumerate() {
            let d = (pos(s) - self.now.poses[b].translation).length();
            distance += d;
            if d >= furthest.1 {
                furthest = (b, d);
            }
            e[0] += d * d;
            e[1] += rot(s).angle_between(self.now.poses[b].rotation).powi(2);
            e[2] += (Vec3::from_array(s.linear_velocity) - self.now.linear[b]).length_squared();
            e[3] += (Vec3::from_array(s.angular_velocity) - self.now.angular[b]).length_squared();
        }
        let reward = (0..4)
            .map(|k| self.cfg.weights[k] * (-self.cfg.scales[k] * e[k] / n).exp())
            .sum();
        self.window_steps += 1;
        if self.window_steps == SPEED_WINDOW_STEPS {
            let [character, reference] = self.window_start;
            let flat = |v: Vec3| Vec3::new(v.x, v.y, 0.0);
            let seconds = SPEED_WINDOW_STEPS as f32 * CONTROL_DT;
            let speed = flat(pos(&states[0]) - character).length() / seconds;
            let wanted = flat(self.now.poses[0].translation - reference).length() / seconds;
            self.windows += 1;
            let tolerance = (SPEED_TOLERANCE * wanted).max(SPEED_FLOOR);
            self.windows_matched += ((speed - wanted).abs() <= tolerance) as usize;
            self.start_window(world);
        }
        self.blocks.push(
            pos(&states[0]).truncate(),
            self.now.poses[0].translation.truncate(),
        );
        let drift = furthest.1;
        let mean_drift = distance / n;
        self.error_sum += mean_drift;
        self.steps += 1;
        self.worst_drift = self.worst_drift.max(drift);
        self.worst_mean_drift = self.worst_mean_drift.max(mean_drift);
        let drifted = match self.cfg.drift_rule {
            DriftRule::AnyBody => drift,
            DriftRule::MeanOfBodies => mean_drift,
        } > self.cfg.max_drift;
        if drifted && !self.failed {
            self.lost_by = Some((furthest.0, self.steps as f32 * CONTROL_DT));
        }
        self.failed |= drifted;
        let over = self.clip_over();
        if !over && rng.random::<f32>() < self.cfg.switch_rate * CONTROL_DT {
            self.switch_clip();
            self.prompt_bodies = self.cfg.draw_prompt_set(rng);
            self.now = self.reference(world, self.time);
        }
        self.update_ahead(world);
        TaskStep {
            reward,
            terminate: drifted || over,
        }
    }

    fn observe(&self, world: &World, out: &mut [f32]) {
        let states = world.body_states();
        let root = &states[0];
        let heading = heading_of(rot(root));
        let mut k = 0;
        for reference in &self.ahead {
            for (b, s) in states.iter().enumerate() {
                let r = &reference[b];
                let d = to_heading(heading, r.translation - pos(s));
                let rel = to_heading(heading, r.translation - pos(root));
                let turn = Quat::from_rotation_z(-heading)
                    * (r.rotation * rot(s).inverse())
                    * Quat::from_rotation_z(heading);
                out[k..k + 3].copy_from_slice(&d.to_array());
                out[k + 3..k + 6].copy_from_slice(&rel.to_array());
                out[k + 6..k + 12].copy_from_slice(&tan_norm(turn));
                k += 12;
            }
        }
    }

    fn reference_action(&self) -> Option<&[f32]> {
        Some(&self.reference_action)
    }

    /// One group per clip, cut into [`TrackConfig::start_cell_seconds`] cells over the times
    /// an episode may start at, weighted as `clip_weights`; `None` where episodes start at a
    /// clip's beginning (evaluation).
    fn start_layout(&self) -> Option<StartLayout> {
        self.cfg.random_start.then(|| StartLayout {
            cell_seconds: self.cfg.start_cell_seconds,
            groups: self
                .cfg
                .clips
                .iter()
                .enumerate()
                .map(|(c, clip)| {
                    let (cells, last_width) = self.cfg.start_cells(clip);
                    StartGroup {
                        name: clip.name.clone(),
                        cells,
                        last_width,
                        looping: clip.looping,
                        weight: self.cfg.clip_weights.get(c).copied().unwrap_or(1.0),
                    }
                })
                .collect(),
        })
    }

    /// The cell of the current clip time (a looping clip's time taken within its cycle, a
    /// time past the start span in the last cell).
    fn start_cell(&self) -> Option<usize> {
        let clip = self.clip();
        let t = if clip.looping {
            self.time.rem_euclid(clip.duration().max(f32::MIN_POSITIVE))
        } else {
            self.time
        };
        let (cells, _) = self.cfg.start_cells(clip);
        let k = ((t.max(0.0) / self.cfg.start_cell_seconds) as usize).min(cells - 1);
        Some(self.cell_offsets[self.clip] + k)
    }

    fn set_start_weights(&mut self, weights: &StartWeights) {
        self.start_weights = Some(weights.clone());
    }

    fn success(&self) -> bool {
        !self.failed
    }

    fn reference_clip(&self) -> Option<&str> {
        Some(&self.clip().name)
    }

    /// `mean_body_error_m`: the mean over steps and bodies of the distance to the reference;
    /// `max_drift_m`: the largest distance of any body at any step; `max_mean_drift_m`: the
    /// largest mean distance of the bodies at a step; `lost_body` and `lost_at_s`: the body
    /// furthest from its reference when the episode was lost and when (-1 when it was not);
    /// `speed_windows`: the 1-s
    /// windows completed, `speed_windows_matched`: those whose root speed (ground plane) was
    /// within 20% of the reference's (or 0.1 m/s); `speed_blocks`: the 140-step blocks
    /// completed ([`super::speed_blocks`]), `speed_blocks_passed`: those that passed
    /// Direction's per-step rule at the reference's mean speed, `speed_blocks_passed_own`: at
    /// the character's own.
    fn metrics(&self) -> Vec<(&'static str, f32)> {
        vec![
            ("speed_windows", self.windows as f32),
            ("speed_windows_matched", self.windows_matched as f32),
            ("speed_blocks", self.blocks.blocks as f32),
            ("speed_blocks_passed", self.blocks.passed as f32),
            ("speed_blocks_passed_own", self.blocks.passed_own as f32),
            ("mean_body_error_m", self.mean_error()),
            ("max_drift_m", self.worst_drift),
            ("max_mean_drift_m", self.worst_mean_drift),
            ("lost_body", self.lost_by.map_or(-1.0, |(b, _)| b as f32)),
            ("lost_at_s", self.lost_by.map_or(-1.0, |(_, t)| t)),
        ]
    }

    /// The reference's future poses of this episode's prompt bodies ([`PROMPT_BODY_SETS`]):
    /// positions and rotations at the near steps and the far time, for distillation; empty
    /// while the reference is the standing clip ([`crate::motion::standing`]).
    fn prompt(&self, world: &World) -> Option<Prompt> {
        if self.clip().name.starts_with(STAND) {
            // Standing still is what the BFM does when nothing is asked of it.
            return Some(Prompt {
                targets: Vec::new(),
                text: None,
            });
        }
        let c = &self.cfg;
        let offsets = (c.prompt_near_steps[0]..=c.prompt_near_steps[1])
            .map(|s| s as f32 * CONTROL_DT)
            .chain(std::iter::once(c.prompt_far_seconds));
        let bodies = PROMPT_BODY_SETS[self.prompt_bodies];
        let mut targets = Vec::new();
        for dt in offsets {
            let reference = self.reference_poses(world, self.time + dt * self.warp);
            for &body in bodies {
                let p = reference[world.model.body_of(body)];
                // With the pelvis, the root pseudo-body too (heading and ground velocity, as a
                // Direction- or Steering-style prompt gives them).
                let (root_heading, root_velocity) = if body == BodyRole::Root {
                    let (h, v) = self.reference_root_motion(self.time + dt * self.warp);
                    (Some(h), Some(v))
                } else {
                    (None, None)
                };
                targets.push(PromptTarget {
                    time_offset: dt,
                    body,
                    position: Some(p.translation.to_array()),
                    rotation: Some(p.rotation.to_array()),
                    root_heading,
                    root_velocity,
                });
            }
        }
        Some(Prompt {
            targets,
            text: None,
        })
    }
}

#[cfg(test)]
mod tests {
    use rand::SeedableRng;

    use super::*;
    use crate::sim::tasks::test_util::world_for;
    use crate::sim::{CharacterModel, SimConfig};

    fn world_and_task(clips: &[&str]) -> (World, Track, ChaCha8Rng) {
        let mut task = Track::new(TrackConfig::with_clips(clips).unwrap());
        let (world, rng) = world_for(&mut task);
        (world, task, rng)
    }

    /// An anchored reset starts the clip where asked, facing the way asked: the pelvis over the
    /// anchor and its heading the anchor's, whichever way the clip faces at the drawn start.
    #[test]
    fn an_anchored_reset_starts_the_clip_at_the_anchor_facing_its_heading() {
        let (mut world, mut task, mut rng) = world_and_task(&["kick"]);
        task.anchor_at([3.0, -2.0], 1.2);
        for _ in 0..3 {
            task.reset(&mut world, &mut rng);
            let pelvis = &world.body_states()[0];
            let p = pos(pelvis);
            assert!(
                (p.x - 3.0).abs() < 1e-4 && (p.y + 2.0).abs() < 1e-4,
                "pelvis at {p:?}"
            );
            let heading = heading_of(rot(pelvis));
            assert!(
                super::super::wrap(heading - 1.2).abs() < 1e-3,
                "heading {heading}"
            );
        }
    }

    /// The start layout cuts each clip's start span into cells; start chances given to one
    /// cell start every episode in that cell, and the task reports the cell it is in.
    #[test]
    fn start_chances_pick_the_clip_and_time_of_a_cell() {
        let (mut world, mut task, mut rng) = world_and_task(&["walk", "kick"]);
        let layout = task.start_layout().unwrap();
        let cells = |name: &str| {
            let clip = bundled(name).unwrap();
            let span = clip.duration() - if clip.looping { 0.0 } else { 0.5 };
            ((span / 0.25 - 1e-3).ceil() as usize).max(1)
        };
        assert_eq!(layout.groups.len(), 2);
        assert_eq!(
            (layout.groups[0].cells, layout.groups[1].cells),
            (cells("walk"), cells("kick"))
        );
        let target = layout.groups[0].cells + 2;
        let mut weights = vec![0.0; layout.num_cells()];
        weights[target] = 1.0;
        task.set_start_weights(&weights.into());
        for _ in 0..5 {
            task.reset(&mut world, &mut rng);
            assert_eq!(task.clip().name, "kick");
            assert!((0.5..=0.75).contains(&task.time()), "{}", task.time());
            assert_eq!(task.start_cell(), Some(target));
            assert!(
                task.max_drift(&world) < 1e-4,
                "starts in the reference pose"
            );
        }
        // Evaluation starts at a clip's beginning and has no layout to adapt.
        let eval = Track::new(TrackConfig {
            random_start: false,
            ..TrackConfig::with_clips(&["walk"]).unwrap()
        });
        assert!(eval.start_layout().is_none());
    }

    #[test]
    fn an_episode_starts_in_the_reference_pose_with_full_reward() {
        let (world, task, _) = world_and_task(&["walk"]);
        assert!(task.max_drift(&world) < 1e-4, "{}", task.max_drift(&world));
        let mut obs = vec![f32::NAN; task.obs_size()];
        task.observe(&world, &mut obs);
        assert!(obs.iter().all(|v| v.is_finite()));
        assert_eq!(task.reference_action().unwrap().len(), 69);
    }

    /// The reference action holds the joint angles of the reference `reference_lead` control
    /// steps ahead of the episode's time.
    #[test]
    fn the_reference_action_looks_reference_lead_steps_ahead() {
        for lead in [1usize, 3] {
            let mut cfg = TrackConfig::with_clips(&["run"]).unwrap();
            cfg.reference_lead = lead;
            let mut task = Track::new(cfg);
            let (world, _) = world_for(&mut task);
            let (_, local) = task.clip().sample(task.time() + lead as f32 * CONTROL_DT);
            let want: Vec<f32> = kinematics::joint_angles(&world.model, &local)
                .into_iter()
                .map(|a| a / std::f32::consts::PI)
                .collect();
            assert_eq!(
                task.reference_action().unwrap(),
                want.as_slice(),
                "lead {lead}"
            );
        }
    }

    /// Playing the reference's own joint angles as PD targets (the PD alone, no policy) tracks
    /// the walk better over its first steps than holding the rest pose; held at the rest pose,
    /// a runner drifts off its reference and the episode ends as a failure.
    #[test]
    fn the_reference_action_tracks_better_than_standing_still() {
        let play = |reference: bool| {
            let (mut world, mut task, mut rng) = world_and_task(&["walk"]);
            (0..5)
                .map(|_| {
                    let a = if reference {
                        task.reference_action().unwrap().to_vec()
                    } else {
                        vec![0.0; 69]
                    };
                    world.step_control(&a);
                    task.step(&world, &mut rng).reward
                })
                .sum::<f32>()
        };
        let (with, without) = (play(true), play(false));
        assert!(
            with > without + 0.2,
            "reference {with}, rest pose {without}"
        );
        assert!(with > 3.0, "reference {with} over 5 steps");

        let (mut world, mut task, mut rng) = world_and_task(&["run"]);
        let zero = vec![0.0; 69];
        let ended = (0..60).any(|_| {
            world.step_control(&zero);
            task.step(&world, &mut rng).terminate
        });
        assert!(
            ended,
            "a runner held at the rest pose must drift off its reference"
        );
        assert!(!task.success());
    }

    /// One hand 0.8 m off its reference loses the episode by the body rule but not by the
    /// bodies' mean (ProtoMotions' evaluation rule); the whole character 0.6 m off loses it by
    /// both. The metrics report both drifts either way.
    #[test]
    fn the_drift_rules_measure_one_body_or_the_mean() {
        let hand = CharacterModel::default_humanoid().body_of(BodyRole::RightHand);
        for (rule, shift_all, lost) in [
            (DriftRule::AnyBody, false, true),
            (DriftRule::MeanOfBodies, false, false),
            (DriftRule::MeanOfBodies, true, true),
        ] {
            let mut cfg = TrackConfig::with_clips(&["stand"]).unwrap();
            cfg.drift_rule = rule;
            let mut task = Track::new(cfg);
            let (mut world, mut rng) = world_for(&mut task);
            let mut poses = task.now.poses.clone();
            for (b, p) in poses.iter_mut().enumerate() {
                if shift_all || b == hand {
                    p.translation += Vec3::new(if shift_all { 0.6 } else { 0.8 }, 0.0, 0.0);
                }
            }
            world.set_kinematic_state(&poses, None);
            let step = task.step(&world, &mut rng);
            assert_eq!(step.terminate, lost, "{rule:?}, all shifted {shift_all}");
            assert_eq!(task.success(), !lost);
            let lost_body = task
                .metrics()
                .iter()
                .find(|(m, _)| *m == "lost_body")
                .unwrap()
                .1;
            match (lost, shift_all) {
                (false, _) => assert_eq!(lost_body, -1.0),
                (true, false) => assert_eq!(lost_body, hand as f32),
                (true, true) => assert!(lost_body >= 0.0),
            }
            let metric = |k: &str| task.metrics().iter().find(|(m, _)| *m == k).unwrap().1;
            let (worst, mean) = (metric("max_drift_m"), metric("max_mean_drift_m"));
            if shift_all {
                assert!((mean - 0.6).abs() < 0.02, "{mean}");
            } else {
                assert!((worst - 0.8).abs() < 0.02 && mean < 0.05, "{worst} {mean}");
            }
        }
    }

    /// The default task holds its clips and their mirrors, draws them by their weights, and a
    /// warped episode's reference moves proportionally faster.
    #[test]
    fn the_default_task_mirrors_and_time_warps() {
        let cfg = TrackConfig::default();
        let names: Vec<&str> = cfg.clips.iter().map(|c| c.name.as_str()).collect();
        let expected: Vec<String> = DEFAULT_TRACK_CLIPS
            .iter()
            .map(|(n, _)| n.to_string())
            .chain(
                DEFAULT_TRACK_CLIPS
                    .iter()
                    .map(|(n, _)| format!("{n}_mirrored")),
            )
            .collect();
        assert_eq!(names, expected);
        assert_eq!(cfg.clip_weights.len(), names.len());
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let mut counts = vec![0usize; names.len()];
        for _ in 0..20_000 {
            counts[cfg.draw_clip(&mut rng)] += 1;
        }
        let total: f32 = cfg.clip_weights.iter().sum();
        for (c, w) in cfg.clip_weights.iter().enumerate() {
            let share = counts[c] as f32 / 20_000.0;
            assert!(
                (share - w / total).abs() < 0.01,
                "{}: {share} for weight {w}",
                names[c]
            );
        }
        let mut task = Track::new(TrackConfig {
            clips: vec![cfg.clips[1].clone()],
            clip_weights: Vec::new(),
            random_start: false,
            ..cfg
        });
        let mut world = World::new(
            CharacterModel::default_humanoid(),
            SimConfig::default(),
            &[],
        );
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let mut speeds = Vec::new();
        for _ in 0..8 {
            world.reset([0.0, 0.0], 0.0);
            task.reset(&mut world, &mut rng);
            let v = task.now.linear[0];
            speeds.push((task.warp(), Vec3::new(v.x, v.y, 0.0).length()));
        }
        assert!(
            speeds.iter().all(|(w, _)| (0.75..=1.3).contains(w)),
            "{speeds:?}"
        );
        // The run's start speed scales with the warp.
        let ratio: Vec<f32> = speeds.iter().map(|(w, s)| s / w).collect();
        let (lo, hi) = ratio
            .iter()
            .fold((f32::MAX, f32::MIN), |(a, b), &r| (a.min(r), b.max(r)));
        assert!(
            hi - lo < 1e-3 * hi,
            "speed / warp differs between episodes: {speeds:?}"
        );
    }

    /// A clip's weight applies to its mirror image too and changes only those two; an unknown
    /// name or a negative weight is refused by name.
    #[test]
    fn clip_weights_reweigh_a_clip_and_its_mirror_image() {
        let base = TrackConfig::default();
        let cfg = base.clone().with_clip_weight("kick", 4.0).unwrap();
        for (c, (w, w0)) in cfg
            .clips
            .iter()
            .zip(cfg.clip_weights.iter().zip(&base.clip_weights))
        {
            if c.name == "kick" || c.name == "kick_mirrored" {
                assert_eq!(*w, 4.0, "{}", c.name);
            } else {
                assert_eq!(w, w0, "{}", c.name);
            }
        }
        let err = base
            .clone()
            .with_clip_weight("kik", 1.0)
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("no clip `kik`") && err.contains("kick"),
            "{err}"
        );
        let err = base.with_clip_weight("kick", -1.0).unwrap_err().to_string();
        assert!(err.contains("kick=-1"), "{err}");
    }

    /// A switch continues the reference from where it stands: the root moves less than a
    /// running step between the frames before and after, and the clip changes.
    #[test]
    fn a_clip_switch_continues_from_the_current_reference() {
        let mut cfg = TrackConfig::with_clips(&["walk", "run"]).unwrap();
        cfg.switch_rate = 0.0;
        let mut task = Track::new(cfg);
        let (world, _) = world_for(&mut task);
        let before = task.now.poses[0];
        let clip = task.clip;
        task.switch_clip();
        task.now = task.reference(&world, task.time);
        task.update_ahead(&world);
        let after = task.now.poses[0];
        assert_ne!(task.clip, clip);
        let moved = Vec3::new(
            after.translation.x - before.translation.x,
            after.translation.y - before.translation.y,
            0.0,
        )
        .length();
        assert!(
            moved < 1e-3,
            "the root jumped {moved} m in the ground plane"
        );
        let turn = heading_of(after.rotation) - heading_of(before.rotation);
        assert!(turn.sin().abs() < 1e-3, "the heading jumped {turn} rad");
    }

    /// The distillation prompt: the reference's future poses of the episode's prompt bodies at
    /// 8 distinct times, which the simulator environment turns into target-pose tokens.
    #[test]
    fn the_prompt_holds_the_reference_future_poses() {
        let (world, mut task, _) = world_and_task(&["walk"]);
        for (set, bodies) in PROMPT_BODY_SETS.iter().enumerate() {
            task.prompt_bodies = set;
            let p = task.prompt(&world).unwrap();
            assert_eq!(p.targets.len(), 8 * bodies.len());
            let mut times: Vec<f32> = p.targets.iter().map(|t| t.time_offset).collect();
            times.dedup();
            assert_eq!(times.len(), 8);
        }
        task.prompt_bodies = 1;
        let p = task.prompt(&world).unwrap();
        let far = p.targets.last().unwrap();
        let expected = task.reference(&world, task.time + far.time_offset).poses[0];
        assert_eq!(far.position, Some(expected.translation.to_array()));
        // The pelvis brings the root pseudo-body: the reference's heading and its ground
        // speed (the walk clip: about 1 m/s); other bodies do not.
        for t in &p.targets {
            let v = t
                .root_velocity
                .expect("the pelvis carries the root velocity");
            let speed = (v[0] * v[0] + v[1] * v[1]).sqrt();
            assert!((0.6..1.5).contains(&speed), "walk at {speed} m/s");
            let heading = t.root_heading.unwrap();
            let reference = task
                .reference(&world, task.time + t.time_offset * task.warp)
                .poses[0];
            assert!((heading - heading_of(reference.rotation)).abs() < 1e-5);
        }
        task.prompt_bodies = 3;
        let p = task.prompt(&world).unwrap();
        assert!(p
            .targets
            .iter()
            .all(|t| t.root_heading.is_none() && t.root_velocity.is_none()));
        let config = tasktokens_runtime::config::BfmConfig::compact_smpl();
        let cfg = crate::sim::vec_env::VecEnvConfig {
            num_envs: 2,
            task: crate::sim::tasks::TaskKind::Track,
            ..Default::default()
        };
        let mut env = crate::sim_env::SimTaskEnv::new(cfg, &config)
            .unwrap()
            .with_prompt(true)
            .unwrap();
        use crate::ppo::VecEnv as _;
        let obs = env.observe().unwrap();
        assert!(obs.iter().all(|f| f.iter().all(|v| v.is_finite())));
    }

    /// The standing clip asks nothing: its prompt is empty, and holding its pose with the PD
    /// alone (the reference's joint angles, no policy) keeps the character standing on its
    /// reference for 10 s, as still as the reference in every 1-s speed window.
    #[test]
    fn standing_has_an_empty_prompt_and_the_pd_alone_holds_it() {
        let (mut world, mut task, mut rng) = world_and_task(&["stand"]);
        assert!(task.prompt(&world).unwrap().targets.is_empty());
        for step in 0..300 {
            let a = task.reference_action().unwrap().to_vec();
            world.step_control(&a);
            let s = task.step(&world, &mut rng);
            assert!(
                !s.terminate,
                "fell off the standing reference at step {step}"
            );
        }
        assert!(task.max_drift(&world) < 0.1, "{}", task.max_drift(&world));
        // Ten 1-s windows, each standing as still as the reference.
        let metrics = task.metrics();
        let metric = |k: &str| metrics.iter().find(|(m, _)| *m == k).unwrap().1;
        assert_eq!(metric("speed_windows"), 10.0);
        assert_eq!(metric("speed_windows_matched"), 10.0);
        // Two 140-step blocks, standing within Direction's stop rule throughout.
        assert_eq!(metric("speed_blocks"), 2.0);
        assert_eq!(metric("speed_blocks_passed"), 2.0);
    }
}
