//! The demo behind the README's first command (`cargo run --release --example demo`): one
//! simulated humanoid driven by BFM and task-encoder files through the runtime's
//! [`Controller`], switching tasks on a schedule (Direction, Steering, Reach, then Strike), then
//! following a motion-capture kick from its prompt alone, with the step latency and each
//! segment's outcome measured and the motion written as BVH, a PNG of the path and the raw
//! recording.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use anyhow::{Context, Result};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use tasktokens_runtime::controller::{CharacterId, CharacterInput, Controller, Prompt};
use tasktokens_runtime::{BfmFile, TaskEncoderFile};

use crate::export::{trajectory_png, write_bvh, Recording};
use crate::run_record::EncoderProvenance;
use crate::sim::tasks::{
    heading_of, rot, DriftRule, Reach, ReachConfig, Task, TaskKind, Track, CONTROL_DT,
};
use crate::sim::vec_env::StartPose;
use crate::sim::{SceneObject, SimConfig, World};
use crate::track_score::WholeClip;

/// The schedule: encoder file stem (`{models}/{stem}.safetensors`) and task, in order.
pub const SCHEDULE: [(&str, TaskKind); 4] = [
    ("direction", TaskKind::Direction),
    ("steering", TaskKind::Steering),
    ("reach", TaskKind::Reach),
    ("strike", TaskKind::Strike),
];

/// Where the scene objects of the tasks not running wait: far off the character's path (m).
const PARKED_OBJECTS: [f32; 2] = [1000.0, 1000.0];

/// The bundled clip the last segment plays from its prompt alone, with no task encoder: the
/// BFM is shown the clip's future poses (every conditioning body), as a game would drive it
/// from authored animation, and the segment succeeds where the character neither falls nor
/// strays 0.5 m from the clip with any body.
pub const PROMPTED_CLIP: &str = "kick";

/// Settings of [`run_demo`].
#[derive(Clone, Debug)]
pub struct DemoOptions {
    /// Folder with `bfm.safetensors` and one encoder per scheduled task.
    pub models: PathBuf,
    /// Output folder (`demo.bvh`, `trajectory.png`, `demo.safetensors`).
    pub out: PathBuf,
    /// Seconds per task.
    pub seconds: f32,
    /// Seed of the task targets and the character's stream.
    pub seed: u64,
    /// The character's MJCF (default: the shipped humanoid); it must be the BFM's skeleton.
    pub mjcf: Option<PathBuf>,
}

/// How one scheduled task went.
#[derive(Clone, Debug, PartialEq)]
pub struct SegmentReport {
    /// Encoder stem (task name).
    pub task: String,
    /// The task's success verdict (and no fall).
    pub success: bool,
    /// Mean task reward per step.
    pub mean_reward: f64,
    /// Falls (the character is stood up again where it fell).
    pub falls: usize,
    /// Distance between the pelvis at the segment's start and end (m).
    pub moved: f32,
    /// Control steps run.
    pub steps: usize,
}

/// What the demo measured and wrote.
#[derive(Clone, Debug)]
pub struct DemoReport {
    /// One entry per scheduled task.
    pub segments: Vec<SegmentReport>,
    /// Runtime step latencies (ms) of the task segments, sorted.
    pub latencies_ms: Vec<f64>,
    /// Latencies (ms) of the prompted segment's steps, each `Controller::set_prompt` with the
    /// step's new prompt and `Controller::step` (no task encoder), sorted.
    pub prompted_latencies_ms: Vec<f64>,
    /// The BVH file written.
    pub bvh: PathBuf,
    /// The PNG written.
    pub png: PathBuf,
    /// The recording written.
    pub recording: PathBuf,
}

/// The active task: any task through the trait, Reach kept concrete for its target marker;
/// the others with the number of scene objects they place (marked in the recording).
enum Active {
    Reach(Box<Reach>),
    Other(Box<dyn Task>, usize),
}

impl Active {
    fn new(kind: TaskKind) -> Self {
        match kind {
            TaskKind::Reach => Active::Reach(Box::new(Reach::new(ReachConfig::default()))),
            k => {
                let task = k.build();
                let objects = task.scene().len();
                Active::Other(task, objects)
            }
        }
    }
    fn task(&mut self) -> &mut dyn Task {
        match self {
            Active::Reach(r) => r.as_mut(),
            Active::Other(t, _) => t.as_mut(),
        }
    }
    /// The points to mark in the recording: Reach's target, or where the task's scene objects
    /// are (Strike's box, as it stands or falls).
    fn marker(&self, world: &World) -> Vec<[f32; 3]> {
        match self {
            Active::Reach(r) => vec![r.target()],
            Active::Other(_, objects) => (0..*objects)
                .map(|k| world.object_state(k).body.position)
                .collect(),
        }
    }
}

/// The scene objects of every scheduled task, in one world. A task places its objects by index
/// from 0, so at most one scheduled task may have any.
fn schedule_scene() -> Vec<SceneObject> {
    let scenes: Vec<Vec<SceneObject>> = SCHEDULE
        .iter()
        .map(|(_, kind)| kind.build().scene())
        .filter(|s| !s.is_empty())
        .collect();
    assert!(
        scenes.len() <= 1,
        "two scheduled tasks have scene objects; they would share indices"
    );
    scenes.into_iter().flatten().collect()
}

/// Moves every scene object off the character's way (at rest on the ground, far away), so that
/// the next task starts with the objects where it places them and the others out of reach.
fn park_objects(world: &mut World) {
    // Objects without a body (Long Jump's line) are not moved by `place_object`.
    let heights: Vec<f32> = world
        .objects()
        .map(|o| match o {
            SceneObject::Box { half_extents, .. } => half_extents[2],
            SceneObject::Line { .. } => 0.0,
        })
        .collect();
    for (k, z) in heights.into_iter().enumerate() {
        let [x, y] = PARKED_OBJECTS;
        world.place_object(k, [x + 10.0 * k as f32, y, z], 0.0);
    }
}

/// The `p` quantile of sorted values.
pub fn percentile(sorted: &[f64], p: f64) -> f64 {
    sorted[((sorted.len() - 1) as f64 * p).round() as usize]
}

/// The controller with the BFM and the scheduled encoders, their task ids, and the start pose
/// the encoders were trained from (their provenance; every one must name the same).
fn load_models(
    models: &Path,
) -> Result<(
    Controller,
    Vec<tasktokens_runtime::controller::TaskId>,
    StartPose,
)> {
    let bfm_path = models.join("bfm.safetensors");
    let bfm = BfmFile::load(&bfm_path)
        .with_context(|| format!("loading the BFM {}", bfm_path.display()))?;
    let mut ctl = Controller::new(bfm)?;
    let mut ids = Vec::new();
    let mut start: Option<(StartPose, PathBuf)> = None;
    for (stem, _) in SCHEDULE {
        let p = models.join(format!("{stem}.safetensors"));
        let enc = TaskEncoderFile::load(&p)
            .with_context(|| format!("loading the task encoder {}", p.display()))?;
        let pose = EncoderProvenance::read(&enc.config.provenance)
            .with_context(|| p.display().to_string())?
            .trained_start_pose();
        match &start {
            Some((first, q)) if *first != pose => anyhow::bail!(
                "{} was trained from the {first:?} start pose and {} from the {pose:?} one: the demo's character starts in one pose (train every encoder with the same `train --start-pose`)",
                q.display(),
                p.display()
            ),
            Some(_) => {}
            None => start = Some((pose, p)),
        }
        ids.push(ctl.add_task(&enc)?);
    }
    Ok((ctl, ids, start.map(|s| s.0).unwrap_or_default()))
}

/// The prompted segment: [`PROMPTED_CLIP`] played from where the character stands, the BFM
/// following its prompt alone.
struct PromptedClip<'a> {
    ctl: &'a mut Controller,
    id: CharacterId,
    world: &'a mut World,
    rng: &'a mut ChaCha8Rng,
    rec: &'a mut Recording,
    means: &'a mut [f32],
    latencies: &'a mut Vec<f64>,
}

/// The pelvis's ground-plane distance between two positions (m).
fn moved(start: [f32; 3], end: [f32; 3]) -> f32 {
    (end[0] - start[0]).hypot(end[1] - start[1])
}

impl PromptedClip<'_> {
    /// Plays the clip until it ends, the character loses it or falls; returns the segment's
    /// report and a line saying how it went (tracked with its mean body error, or where lost).
    fn play(self) -> Result<(SegmentReport, String)> {
        let clip = crate::motion::bundled(PROMPTED_CLIP)?;
        let whole = WholeClip::new(Arc::new(clip), 1.0, 0.0, 1, 0, DriftRule::AnyBody);
        let mut track = Track::new(whole.track.clone());
        let pelvis = &self.world.body_states()[0];
        let start = pelvis.position;
        track.anchor_at([start[0], start[1]], heading_of(rot(pelvis)));
        // The character is set in the clip's first pose where it stands.
        track.begin(self.world, self.rng);
        self.ctl.set_task(self.id, None)?;
        self.ctl
            .reset_character(self.id, self.world.body_states())?;
        let config = self.ctl.bfm().config.clone();
        let (mut reward, mut steps, mut fell) = (0f64, 0usize, false);
        let label = format!("{PROMPTED_CLIP} (prompt)");
        for _ in 0..whole.steps {
            let prompt = track.prompt(self.world).unwrap_or_default();
            let prompt = crate::sim_env::runtime_prompt(&config, TaskKind::Track, &prompt)?;
            let input = CharacterInput {
                id: self.id,
                bodies: self.world.body_states(),
                ground_height: self.world.ground_height(),
                task_obs: &[],
            };
            // A game streaming a prompt pays for setting it (checked as it is set) every step.
            let t0 = Instant::now();
            self.ctl.set_prompt(self.id, prompt)?;
            self.ctl.step(&[input], self.means, None)?;
            self.latencies.push(t0.elapsed().as_secs_f64() * 1e3);
            self.world.step_control(self.means);
            let step = track.step(self.world, self.rng);
            reward += step.reward as f64;
            steps += 1;
            self.rec.push(self.world, Some(&label), &[]);
            fell = self.world.has_fallen();
            if step.terminate || fell {
                break;
            }
        }
        self.ctl.set_prompt(self.id, Prompt::default())?;
        let end = self.world.body_states()[0].position;
        let tracked = track.success() && !fell;
        let (body, drift) = track.furthest_body(self.world);
        let seconds = steps as f32 * CONTROL_DT;
        let how = if tracked {
            format!(
                "tracked to the clip's end ({seconds:.1} s), mean body error {:.1} cm",
                100.0 * track.mean_error()
            )
        } else if track.success() {
            format!("fell after {seconds:.2} s of {:.2} s", whole.seconds)
        } else {
            format!(
                "lost after {seconds:.2} s of {:.2} s ({} {drift:.2} m from the clip)",
                whole.seconds, self.world.model.mjcf.bodies[body].name
            )
        };
        let report = SegmentReport {
            task: label,
            success: tracked,
            mean_reward: reward / steps.max(1) as f64,
            falls: fell as usize,
            moved: moved(start, end),
            steps,
        };
        Ok((report, how))
    }
}

/// Runs the schedule and writes the motion; `progress` receives one line per event.
pub fn run_demo(o: &DemoOptions, mut progress: impl FnMut(&str)) -> Result<DemoReport> {
    if o.seconds.is_nan() || o.seconds <= 0.0 {
        anyhow::bail!("seconds per task must be positive, got {}", o.seconds);
    }
    let (mut ctl, task_ids, start_pose) = load_models(&o.models)?;
    let a = ctl.bfm().config.action_size;
    let character = crate::cli::args::CharacterArgs {
        mjcf: o.mjcf.clone(),
        body_roles: Vec::new(),
    }
    .load()?;
    crate::sim_env::check_skeleton(&ctl.bfm().config.skeleton, &character)?;
    let mut world = World::new(character, SimConfig::default(), &schedule_scene());
    park_objects(&mut world);
    start_pose.apply(&mut world);
    world.reset([0.0, 0.0], 0.0);
    let id = ctl.add_character(world.body_states(), o.seed)?;
    let mut rng = ChaCha8Rng::seed_from_u64(o.seed);
    let mut rec = Recording::for_world(&world);
    let steps = (o.seconds * 30.0).round().max(1.0) as usize;
    let mut means = vec![0f32; a];
    let mut obs = vec![0f32; 64];
    let mut latencies = Vec::with_capacity(steps * SCHEDULE.len());
    let mut prompted_latencies = Vec::new();
    let mut segments = Vec::new();
    progress(&format!(
        "{} with {} task encoders; {steps} control steps (30 Hz) per task, from the {start_pose:?} pose; then the {PROMPTED_CLIP} clip from its prompt alone",
        o.models.join("bfm.safetensors").display(),
        SCHEDULE.len()
    ));
    for (k, (stem, kind)) in SCHEDULE.into_iter().enumerate() {
        let mut active = Active::new(kind);
        park_objects(&mut world);
        active.task().begin(&mut world, &mut rng);
        ctl.set_task(id, Some(task_ids[k]))?;
        let start = world.body_states()[0].position;
        let (mut reward, mut falls) = (0f64, 0usize);
        for _ in 0..steps {
            let task = active.task();
            let n = task.obs_size();
            task.observe(&world, &mut obs[..n]);
            let input = CharacterInput {
                id,
                bodies: world.body_states(),
                ground_height: world.ground_height(),
                task_obs: &obs[..n],
            };
            let t0 = Instant::now();
            ctl.step(&[input], &mut means, None)?;
            latencies.push(t0.elapsed().as_secs_f64() * 1e3);
            world.step_control(&means);
            reward += active.task().step(&world, &mut rng).reward as f64;
            let marker = active.marker(&world);
            rec.push(&world, Some(stem), &marker);
            if world.has_fallen() {
                // Stand the character up where it fell and carry on with the same task.
                falls += 1;
                let pelvis = &world.body_states()[0];
                let (p, yaw) = (pelvis.position, heading_of(rot(pelvis)));
                world.reset([p[0], p[1]], yaw);
                ctl.reset_character(id, world.body_states())?;
                active.task().begin(&mut world, &mut rng);
            }
        }
        let end = world.body_states()[0].position;
        let s = SegmentReport {
            task: stem.to_string(),
            success: active.task().success() && falls == 0,
            mean_reward: reward / steps as f64,
            falls,
            moved: moved(start, end),
            steps,
        };
        progress(&format!(
            "{:>9}: success {:5}  mean reward {:.3}  falls {}  pelvis moved {:.2} m",
            s.task, s.success, s.mean_reward, s.falls, s.moved
        ));
        segments.push(s);
    }
    park_objects(&mut world);
    let (s, how) = PromptedClip {
        ctl: &mut ctl,
        id,
        world: &mut world,
        rng: &mut rng,
        rec: &mut rec,
        means: &mut means,
        latencies: &mut prompted_latencies,
    }
    .play()?;
    progress(&format!(
        "{:>9}: success {:5}  {how}  pelvis moved {:.2} m",
        s.task, s.success, s.moved
    ));
    segments.push(s);
    latencies.sort_by(|x, y| x.total_cmp(y));
    prompted_latencies.sort_by(|x, y| x.total_cmp(y));
    progress(&format!(
        "runtime step latency (1 character): {} task steps median {:.3} ms, p99 {:.3} ms; {} prompted steps (set_prompt + step) median {:.3} ms, p99 {:.3} ms",
        latencies.len(),
        percentile(&latencies, 0.5),
        percentile(&latencies, 0.99),
        prompted_latencies.len(),
        percentile(&prompted_latencies, 0.5),
        percentile(&prompted_latencies, 0.99)
    ));
    std::fs::create_dir_all(&o.out).with_context(|| format!("creating {}", o.out.display()))?;
    let report = DemoReport {
        segments,
        latencies_ms: latencies,
        prompted_latencies_ms: prompted_latencies,
        bvh: o.out.join("demo.bvh"),
        png: o.out.join("trajectory.png"),
        recording: o.out.join("demo.safetensors"),
    };
    write_bvh(&rec, &report.bvh)?;
    trajectory_png(&rec, &report.png)?;
    rec.save(&report.recording)?;
    progress(&format!(
        "wrote {} (motion), {} (path from above) and {} (recording)",
        report.bvh.display(),
        report.png.display(),
        report.recording.display()
    ));
    Ok(report)
}
