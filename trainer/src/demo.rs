//! The demo behind the README's first command (`cargo run --release --example demo`): one
//! simulated humanoid driven by BFM and task-encoder files through the runtime's
//! [`Controller`], switching tasks on a schedule (Direction, then Steering, then Reach), with the
//! step latency and each segment's outcome measured and the motion written as BVH, a PNG of the
//! path and the raw recording.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use tasktokens_runtime::controller::{CharacterInput, Controller};
use tasktokens_runtime::{BfmFile, TaskEncoderFile};

use crate::export::{trajectory_png, write_bvh, Recording};
use crate::sim::tasks::{heading_of, rot, Reach, ReachConfig, Task, TaskKind};
use crate::sim::{SimConfig, World};

/// The schedule: encoder file stem (`{models}/{stem}.safetensors`) and task, in order.
pub const SCHEDULE: [(&str, TaskKind); 3] = [
    ("direction", TaskKind::Direction),
    ("steering", TaskKind::Steering),
    ("reach", TaskKind::Reach),
];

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
}

/// What the demo measured and wrote.
#[derive(Clone, Debug)]
pub struct DemoReport {
    /// One entry per scheduled task.
    pub segments: Vec<SegmentReport>,
    /// Runtime step latencies (ms), sorted.
    pub latencies_ms: Vec<f64>,
    /// The BVH file written.
    pub bvh: PathBuf,
    /// The PNG written.
    pub png: PathBuf,
    /// The recording written.
    pub recording: PathBuf,
}

/// The active task: any task through the trait, Reach kept concrete for its target marker.
enum Active {
    Reach(Reach),
    Other(Box<dyn Task>),
}

impl Active {
    fn new(kind: TaskKind) -> Self {
        match kind {
            TaskKind::Reach => Active::Reach(Reach::new(ReachConfig::default())),
            k => Active::Other(k.build()),
        }
    }
    fn task(&mut self) -> &mut dyn Task {
        match self {
            Active::Reach(r) => r,
            Active::Other(t) => t.as_mut(),
        }
    }
    fn marker(&self) -> Vec<[f32; 3]> {
        match self {
            Active::Reach(r) => vec![r.target()],
            Active::Other(_) => Vec::new(),
        }
    }
}

/// The `p` quantile of sorted values.
pub fn percentile(sorted: &[f64], p: f64) -> f64 {
    sorted[((sorted.len() - 1) as f64 * p).round() as usize]
}

fn load_models(models: &Path) -> Result<(Controller, Vec<tasktokens_runtime::controller::TaskId>)> {
    let bfm_path = models.join("bfm.safetensors");
    let bfm = BfmFile::load(&bfm_path)
        .with_context(|| format!("loading the BFM {}", bfm_path.display()))?;
    let mut ctl = Controller::new(bfm)?;
    let mut ids = Vec::new();
    for (stem, _) in SCHEDULE {
        let p = models.join(format!("{stem}.safetensors"));
        let enc = TaskEncoderFile::load(&p)
            .with_context(|| format!("loading the task encoder {}", p.display()))?;
        ids.push(ctl.add_task(&enc)?);
    }
    Ok((ctl, ids))
}

/// Runs the schedule and writes the motion; `progress` receives one line per event.
pub fn run_demo(o: &DemoOptions, mut progress: impl FnMut(&str)) -> Result<DemoReport> {
    if o.seconds.is_nan() || o.seconds <= 0.0 {
        anyhow::bail!("seconds per task must be positive, got {}", o.seconds);
    }
    let (mut ctl, task_ids) = load_models(&o.models)?;
    let a = ctl.bfm().config.action_size;
    let character = crate::cli::args::CharacterArgs {
        mjcf: o.mjcf.clone(),
        body_roles: Vec::new(),
    }
    .load()?;
    crate::sim_env::check_skeleton(&ctl.bfm().config.skeleton, &character)?;
    let mut world = World::new(character, SimConfig::default(), &[]);
    world.reset([0.0, 0.0], 0.0);
    let id = ctl.add_character(world.body_states(), o.seed)?;
    let mut rng = ChaCha8Rng::seed_from_u64(o.seed);
    let mut rec = Recording::for_world(&world);
    let steps = (o.seconds * 30.0).round().max(1.0) as usize;
    let mut means = vec![0f32; a];
    let mut obs = vec![0f32; 64];
    let mut latencies = Vec::with_capacity(steps * SCHEDULE.len());
    let mut segments = Vec::new();
    progress(&format!(
        "{} with {} task encoders; {steps} control steps (30 Hz) per task",
        o.models.join("bfm.safetensors").display(),
        SCHEDULE.len()
    ));
    for (k, (stem, kind)) in SCHEDULE.into_iter().enumerate() {
        let mut active = Active::new(kind);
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
            let marker = active.marker();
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
            moved: ((end[0] - start[0]).powi(2) + (end[1] - start[1]).powi(2)).sqrt(),
        };
        progress(&format!(
            "{:>9}: success {:5}  mean reward {:.3}  falls {}  pelvis moved {:.2} m",
            s.task, s.success, s.mean_reward, s.falls, s.moved
        ));
        segments.push(s);
    }
    latencies.sort_by(|x, y| x.total_cmp(y));
    progress(&format!(
        "runtime step latency (1 character, {} steps): median {:.3} ms, p99 {:.3} ms",
        latencies.len(),
        percentile(&latencies, 0.5),
        percentile(&latencies, 0.99)
    ));
    std::fs::create_dir_all(&o.out).with_context(|| format!("creating {}", o.out.display()))?;
    let report = DemoReport {
        segments,
        latencies_ms: latencies,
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
