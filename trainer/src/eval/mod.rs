//! The `eval` command: success of a policy under the paper's evaluation protocol, with the
//! strict per-episode rule beside it, and the paper's out-of-distribution sweeps (Figure 4:
//! success as ground friction and gravity are scaled).
//!
//! The protocol is the authors' `eval_checkpoints.py` (docs/TASKS.md): `--num-envs` environments
//! run `--games` episodes each in lock step, 299 steps each, with deterministic actions (the
//! action means) and no early termination (falls and the tasks' failure rules are recorded, not
//! acted on); Direction and Steering targets persist from one episode to the next. Success is
//! counted per target segment for Direction, Steering and Reach and per episode for Strike and
//! Long Jump, pooled over every environment and episode, with a Wilson 95% interval.
//! `--early-termination` runs the training rules instead (a fall or a task failure ends the
//! episode).
//!
//! Policies: a trained task encoder through the frozen BFM (`--encoder`), a from-scratch MLP
//! restored from a training checkpoint (`--mlp-checkpoint`), or, with neither, the frozen BFM
//! with no task token: fed the task's joint-conditioning prompt through its target-pose tokens
//! (`--prompt task`, the "J.C. only" row) or nothing (`--prompt none`). With `--encoder`,
//! `--prompt` also feeds the prompt (an encoder trained with `train --prompt`, the "+ J.C."
//! rows).

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use tasktokens_runtime::config::{BfmConfig, PoseInput};
use tasktokens_runtime::TaskEncoderFile;

use crate::checkpoint;
use crate::cli::args::{BfmArgs, CharacterArgs, PromptChoice, SolverArgs};
use crate::export::Recording;
use crate::motion::quality::{measure, PoseLibrary, Quality};
use crate::ppo::{FrozenBfmPolicy, ObsSpec, Policy, TaskTokensPolicy, VecEnv as _};
use crate::run_record::{EncoderProvenance, Method, RunRecord};
use crate::sim::tasks::ceiling::{
    forward_walk_ceiling, segments_ceiling, success_ceiling, Ability, Shape,
};
use crate::sim::tasks::{DirectionConfig, Segment, TaskKind};
use crate::sim::vec_env::{EpisodeEnd, StartPose, VecEnvConfig};
use crate::sim::SimConfig;
use crate::sim_env::SimTaskEnv;

mod bands;
pub mod curve;
use bands::{print_reaches, print_speeds};
pub use bands::{reach_bands, speed_bands, ReachBand, SpeedBand};

/// Name of the evaluation protocol the headline success follows.
pub const PROTOCOL: &str = "task-tokens eval_checkpoints: per target segment (Direction, Steering, Reach) or episode (Strike, Long Jump), early rules off, persisting targets";

/// Steps of an episode under the protocol (the authors' 299).
pub const PROTOCOL_EPISODE_STEPS: usize = 299;

/// Arguments of `tasktokens eval`.
#[derive(clap::Args, Clone, Debug)]
pub struct EvalArgs {
    /// Task: direction, steering, reach, strike or long_jump (the paper's Figure 4 is steering).
    #[arg(long, default_value = "direction")]
    pub task: String,
    /// The frozen BFM (a from-scratch MLP, `--mlp-checkpoint`, needs none). `--random-bfm` is
    /// seeded with `--bfm-seed`.
    #[command(flatten)]
    pub bfm: BfmArgs,
    /// Seed of the random BFM (`train --random-bfm` uses its `--seed`).
    #[arg(long, default_value_t = 0)]
    pub bfm_seed: u64,
    /// The trained task encoder (runtime task-encoder format, e.g. `runs/train/encoder.safetensors`).
    #[arg(long, group = "policy")]
    pub encoder: Option<PathBuf>,
    /// With `--encoder`: the fine-tune baseline, every BFM weight (and the encoder) restored from
    /// this `train --method fine-tune` checkpoint.
    #[arg(long, requires = "encoder")]
    pub finetune_checkpoint: Option<PathBuf>,
    /// A from-scratch MLP policy restored from this training checkpoint (`train --method
    /// from-scratch`).
    #[arg(long, group = "policy")]
    pub mlp_checkpoint: Option<PathBuf>,
    /// Whether the BFM's target-pose tokens get the task's joint-conditioning prompt (`--prompt`
    /// alone: `task`). With `--encoder`, `task` is for encoders trained with `train --prompt`
    /// (default `none`). Without `--encoder` or `--mlp-checkpoint` the frozen BFM acts with no
    /// task token and this is required: `task` is the "J.C. only" baseline, `none` the BFM on
    /// its own (every optional token masked). Not with `--mlp-checkpoint`.
    #[arg(
        long,
        value_enum,
        num_args = 0..=1,
        default_missing_value = "task",
        required_unless_present = "policy",
        conflicts_with = "mlp_checkpoint"
    )]
    pub prompt: Option<PromptChoice>,
    /// A text embedding for the text token (see `train --text-embedding`).
    #[arg(long)]
    pub text_embedding: Option<PathBuf>,
    /// Environments simulated together, in lock step (the authors: 1024).
    #[arg(long, default_value_t = 128)]
    pub num_envs: usize,
    /// Episodes per environment, one after the other, targets persisting (the authors: 5).
    /// The default 4 x 128 environments gives 512 episodes: >= 512 scored units on every task.
    #[arg(long, default_value_t = 4)]
    pub games: usize,
    /// Steps per episode (the authors: 299).
    #[arg(long, default_value_t = PROTOCOL_EPISODE_STEPS)]
    pub episode_steps: usize,
    /// End an episode when the character falls or a task failure rule fires (the training
    /// rules; the authors' `termination=True`) instead of scoring the whole episode.
    #[arg(long)]
    pub early_termination: bool,
    /// Seed of the episodes.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// The pose every episode starts in (see `train --start-pose`). Default: the one the
    /// encoder was trained from (its provenance), else `rest`.
    #[arg(long, value_enum)]
    pub start_pose: Option<StartPose>,
    /// Direction's prompt turn rate (see `train --prompt-turn-rate`; degrees per second).
    #[arg(long, value_name = "DEG_PER_S")]
    pub prompt_turn_rate: Option<f32>,
    /// Print the success ceiling of a BFM whose top speed is this (m/s) beside the result.
    #[arg(long)]
    pub top_speed: Option<f32>,
    /// With `--top-speed`: the lowest and highest hand height the BFM reaches (m), for Reach.
    #[arg(long, value_delimiter = ',', default_values_t = [0.05f32, 1.6])]
    pub hand_heights: Vec<f32>,
    /// Ground-friction scales to sweep (comma separated), gravity unchanged.
    #[arg(long, value_delimiter = ',')]
    pub friction_scale: Vec<f32>,
    /// Gravity scales to sweep (comma separated), friction unchanged.
    #[arg(long, value_delimiter = ',')]
    pub gravity_scale: Vec<f32>,
    /// Environments whose episodes are recorded for the motion quality printed beside the
    /// success (the first this many; 0: none): the distance of their poses to the nearest
    /// motion-capture pose, pelvis height, foot skating and jerk (`tasktokens motion quality`).
    #[arg(long, default_value_t = 8)]
    pub quality_envs: usize,
    /// Write the first environment's episodes as a recording (`tasktokens export --recording
    /// FILE --sheet PNG` draws a contact sheet; needs `--quality-envs` >= 1; without sweeps).
    #[arg(long)]
    pub record: Option<PathBuf>,
    /// Also write every result as JSON to this file.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// The simulated character.
    #[command(flatten)]
    pub character: CharacterArgs,
    /// The simulator's solver iterations (stiffer joints and contacts with more; for checking
    /// how much a policy relies on the simulator's compliance).
    #[command(flatten)]
    pub solver: SolverArgs,
}

/// A success rate with its Wilson 95% interval.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Rate {
    /// Units that passed.
    pub passed: usize,
    /// Units counted.
    pub count: usize,
    /// `passed / count` (0 when nothing was counted).
    pub rate: f64,
    /// Wilson score interval at 95% (z = 1.96).
    pub interval: [f64; 2],
}

impl Rate {
    /// The rate of `passed` out of `count`.
    pub fn new(passed: usize, count: usize) -> Self {
        Rate {
            passed,
            count,
            rate: if count > 0 {
                passed as f64 / count as f64
            } else {
                0.0
            },
            interval: wilson(passed, count),
        }
    }
}

/// The Wilson score interval at 95% of `passed` successes in `count` trials (`[0, 1]` when
/// `count` is 0). The units are pooled as independent trials; segments of one episode, and
/// Direction's batch-wide coins, make the true spread somewhat wider.
pub fn wilson(passed: usize, count: usize) -> [f64; 2] {
    if count == 0 {
        return [0.0, 1.0];
    }
    let (n, z) = (count as f64, 1.96f64);
    let p = passed as f64 / n;
    let centre = (p + z * z / (2.0 * n)) / (1.0 + z * z / n);
    let half = z * (p * (1.0 - p) / n + z * z / (4.0 * n * n)).sqrt() / (1.0 + z * z / n);
    [(centre - half).max(0.0), (centre + half).min(1.0)]
}

/// What an evaluation measured.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct EvalResult {
    /// The protocol of `success` ([`PROTOCOL`], or the early-termination variant).
    pub protocol: String,
    /// What `success` counts: `segment` or `episode`.
    pub unit: String,
    /// The headline: scored segments (or episodes) that passed.
    pub success: Rate,
    /// Every recorded segment, scored by the protocol or not (differs from `success` only for
    /// Steering, whose protocol scores the last segment of each episode only).
    pub every_segment: Rate,
    /// The strict per-episode rule: every measured step of every segment passed and no fall or
    /// task failure rule fired.
    pub strict_episode: Rate,
    /// The most `success` a BFM of the `--top-speed` given could reach (if given): the share of
    /// this evaluation's scored segments whose target it could hold (Direction, Steering,
    /// Reach); for Strike, on a draw of the box distances in this evaluation's shape.
    pub ceiling: Option<f64>,
    /// Steering: the ceiling of a BFM of that top speed that walks only forwards (facing where
    /// it walks, as the bundled clips do), on the same segments.
    pub forward_ceiling: Option<f64>,
    /// Episodes run.
    pub episodes: usize,
    /// Mean undiscounted return.
    pub mean_return: f64,
    /// Mean length in control steps.
    pub mean_length: f64,
    /// Fraction of episodes in which a fall or a task failure rule fired.
    pub rule_fired_rate: f64,
    /// Fraction of episodes that such a rule ended early (with `--early-termination` only).
    pub terminated_rate: f64,
    /// Direction and Steering: the scored segments by target speed, with the speed kept
    /// (empty for the other tasks).
    pub speeds: Vec<SpeedBand>,
    /// Reach: the scored segments by target height, with how the hand kept to them (empty for
    /// the other tasks).
    pub reaches: Vec<ReachBand>,
    /// Motion quality of the recorded environments' episodes (`EvalOptions::quality_envs`).
    pub quality: Option<Quality>,
    /// The first recorded environment's episodes, one label per episode.
    #[serde(skip)]
    pub recording: Option<Recording>,
}

/// One row of a sweep.
#[derive(Clone, Debug, Serialize)]
pub struct SweepRow {
    /// `none`, `friction` or `gravity`.
    pub parameter: String,
    /// Scale of the default value.
    pub scale: f32,
    /// The result at that scale.
    pub result: EvalResult,
}

/// Settings of [`evaluate`].
#[derive(Clone, Debug)]
pub struct EvalOptions {
    /// The task.
    pub task: TaskKind,
    /// Environments in lock step.
    pub num_envs: usize,
    /// Episodes per environment.
    pub games: usize,
    /// Steps per episode.
    pub episode_steps: usize,
    /// Whether falls and task failure rules end episodes.
    pub early_termination: bool,
    /// Seed.
    pub seed: u64,
    /// Simulation settings (friction, gravity).
    pub sim: SimConfig,
    /// The simulated character.
    pub character: std::sync::Arc<crate::sim::CharacterModel>,
    /// Observe the task's joint-conditioning prompt (`target_pose` fields).
    pub prompt: bool,
    /// A text embedding for the text token (see `train --text-embedding`).
    pub text: Option<Vec<f32>>,
    /// The BFM's ability, for the success ceiling.
    pub ability: Option<Ability>,
    /// The current-pose part of the encoder input (the encoder file's).
    pub pose_input: PoseInput,
    /// The pose every episode starts in.
    pub start_pose: StartPose,
    /// Direction's prompt turn rate (rad/s; `None`: the authors' prompt).
    pub prompt_turn_rate: Option<f32>,
    /// Environments whose episodes are recorded and measured for motion quality (the first
    /// this many, at most `num_envs`), against this library of motion-capture poses (`None`:
    /// recorded, not measured).
    pub quality_envs: usize,
    /// See `quality_envs`.
    pub pose_library: Option<std::sync::Arc<PoseLibrary>>,
}

/// The observation layout the simulator gives `config`'s model on `task` with `character`
/// (with the prompt fields when `prompt`).
pub fn obs_spec(
    task: TaskKind,
    config: &BfmConfig,
    character: std::sync::Arc<crate::sim::CharacterModel>,
    prompt: bool,
    text: Option<Vec<f32>>,
    pose_input: PoseInput,
) -> Result<(ObsSpec, usize)> {
    let env = SimTaskEnv::new(
        VecEnvConfig {
            num_envs: 1,
            task,
            pose_input,
            character,
            ..VecEnvConfig::default()
        },
        config,
    )?
    .with_prompt(prompt)?
    .with_text(text)?;
    Ok((env.obs_spec(), env.action_size()))
}

/// Tallies of the episodes an evaluation counted.
#[derive(Default)]
struct Tally {
    /// The segments that say what was asked and kept (speed or reach), for the band tables.
    segments: Vec<Segment>,
    scored: (usize, usize),
    every: (usize, usize),
    strict: usize,
    fired: usize,
    terminated: usize,
    ret: f64,
    len: f64,
    episodes: usize,
}

impl Tally {
    fn add(&mut self, e: &EpisodeEnd) {
        for s in &e.segments {
            self.every.0 += s.passed as usize;
            self.every.1 += 1;
            if s.scored {
                self.scored.0 += s.passed as usize;
                self.scored.1 += 1;
            }
        }
        self.segments
            .extend((e.segments.iter()).filter(|s| s.speed.is_some() || s.reach.is_some()));
        self.strict += e.success as usize;
        self.fired += e.rule_fired as usize;
        self.terminated += e.terminated as usize;
        self.ret += e.episode_return as f64;
        self.len += e.length as f64;
        self.episodes += 1;
    }
}

/// Whether `task` is scored per target segment (else per episode).
pub fn per_segment(task: TaskKind) -> bool {
    matches!(
        task,
        TaskKind::Direction | TaskKind::Steering | TaskKind::Reach
    )
}

/// Runs `o.games` episodes in each of `o.num_envs` environments with deterministic actions and
/// scores them (see the module documentation).
pub fn evaluate(policy: &dyn Policy, config: &BfmConfig, o: &EvalOptions) -> Result<EvalResult> {
    if o.games == 0 || o.num_envs == 0 || o.episode_steps == 0 {
        bail!("--games, --num-envs and --episode-steps must be positive");
    }
    let n = o.num_envs;
    let env_cfg = VecEnvConfig {
        num_envs: n,
        task: o.task,
        seed: o.seed,
        max_episode_steps: o.episode_steps,
        early_termination: o.early_termination,
        pose_input: o.pose_input,
        sim: o.sim.clone(),
        character: o.character.clone(),
        // Evaluation runs the simulator as configured, never randomised.
        randomization: Default::default(),
        start_pose: o.start_pose,
        prompt_turn_rate: o.prompt_turn_rate,
        adaptive_starts: None,
    };
    let mut env = SimTaskEnv::new(env_cfg, config)?
        .with_prompt(o.prompt)?
        .with_text(o.text.clone())?;
    let spec = env.obs_spec();
    let mut counted = vec![0usize; n];
    let mut t = Tally::default();
    let recorded = o.quality_envs.min(n);
    let mut recordings: Vec<Recording> = (0..recorded)
        .map(|i| Recording::for_world(env.sim().world(i)))
        .collect();
    while counted.iter().any(|&c| c < o.games) {
        let obs = env.observe()?;
        let fields = spec.tensors(&obs)?;
        let mu: Vec<f32> = policy.mean(&fields)?.flatten_all()?.to_vec1()?;
        env.step(&mu)?;
        // The state after the step (an ended episode's last step shows the next one's start).
        for (i, rec) in recordings.iter_mut().enumerate() {
            if counted[i] < o.games {
                let label = format!("episode {}", counted[i] + 1);
                rec.push_states(env.sim().world(i).body_states(), Some(&label), &[])?;
            }
        }
        for (i, end) in env.sim().episode_ends().iter().enumerate() {
            if let (Some(e), true) = (end, counted[i] < o.games) {
                counted[i] += 1;
                t.add(e);
            }
        }
    }
    let quality = match &o.pose_library {
        Some(library) => motion_quality(&o.character, library, &recordings)?,
        None => None,
    };
    let c = t.episodes as f64;
    // The ceiling of the protocol's segments, so it is reported only under the protocol: on
    // this evaluation's own segments where they record their targets, else (Strike) on a draw
    // of the task's targets in this evaluation's shape.
    let ceiling = o.ability.filter(|_| !o.early_termination).and_then(|a| {
        let shape = Shape {
            num_envs: n,
            games: o.games,
            episode_steps: o.episode_steps,
            seed: o.seed,
        };
        segments_ceiling(o.task, &a, &t.segments).or_else(|| success_ceiling(o.task, &a, &shape))
    });
    let forward_ceiling = (o.ability)
        .filter(|_| !o.early_termination && o.task == TaskKind::Steering)
        .and_then(|a| forward_walk_ceiling(&a, &t.segments));
    Ok(EvalResult {
        protocol: if o.early_termination {
            format!(
                "{PROTOCOL}; here with early termination (a fall or failure rule ends the episode)"
            )
        } else {
            PROTOCOL.to_string()
        },
        unit: if per_segment(o.task) {
            "segment"
        } else {
            "episode"
        }
        .into(),
        success: Rate::new(t.scored.0, t.scored.1),
        every_segment: Rate::new(t.every.0, t.every.1),
        strict_episode: Rate::new(t.strict, t.episodes),
        ceiling,
        forward_ceiling,
        episodes: t.episodes,
        mean_return: t.ret / c,
        mean_length: t.len / c,
        rule_fired_rate: t.fired as f64 / c,
        terminated_rate: t.terminated as f64 / c,
        speeds: speed_bands(&t.segments, DirectionConfig::default().max_error),
        reaches: reach_bands(&t.segments),
        quality,
        recording: recordings.into_iter().next(),
    })
}

/// The motion quality of every frame of `recordings` together (each environment's frames
/// measured apart, then pooled: frame-weighted means, and the medians' frame-weighted mean), or
/// `None` without recordings.
fn motion_quality(
    model: &crate::sim::CharacterModel,
    library: &PoseLibrary,
    recordings: &[Recording],
) -> Result<Option<Quality>> {
    if recordings.iter().all(|r| r.num_frames() == 0) {
        return Ok(None);
    }
    let mut rows = Vec::new();
    for rec in recordings {
        if let Some(all) = measure(model, library, rec)?.into_iter().next() {
            rows.push(all);
        }
    }
    let frames: usize = rows.iter().map(|q| q.frames).sum();
    let pooled = |f: &dyn Fn(&Quality) -> f32| {
        let (sum, weight) = rows
            .iter()
            .map(|q| (f(q), q.frames as f64))
            .filter(|(v, _)| v.is_finite())
            .fold((0f64, 0f64), |(s, w), (v, n)| (s + v as f64 * n, w + n));
        if weight > 0.0 {
            (sum / weight) as f32
        } else {
            f32::NAN
        }
    };
    Ok(Some(Quality {
        label: format!("{} environments", rows.len()),
        frames,
        pose_distance: pooled(&|q| q.pose_distance),
        pose_distance_median: pooled(&|q| q.pose_distance_median),
        pelvis_height: pooled(&|q| q.pelvis_height),
        skating: pooled(&|q| q.skating),
        jerk: pooled(&|q| q.jerk),
    }))
}

fn percent(r: &Rate) -> String {
    format!(
        "{:.1}% [{:.1}, {:.1}]",
        100.0 * r.rate,
        100.0 * r.interval[0],
        100.0 * r.interval[1]
    )
}

fn print_table(parameter: &str, rows: &[SweepRow]) {
    println!();
    println!(
        "| {parameter} scale | success % [95% CI] | {} | strict per-episode % | mean return | fell or failed % |",
        rows.first().map_or("units", |r| if r.result.unit == "segment" { "segments" } else { "episodes" })
    );
    println!("|---|---|---|---|---|---|");
    for r in rows {
        println!(
            "| {:.2} | {} | {} | {:.1} | {:.2} | {:.1} |",
            r.scale,
            percent(&r.result.success),
            r.result.success.count,
            100.0 * r.result.strict_episode.rate,
            r.result.mean_return,
            100.0 * r.result.rule_fired_rate
        );
    }
}

/// The motion-quality line under a result.
fn print_quality(q: &Option<Quality>) {
    if let Some(q) = q {
        println!(
            "motion quality ({}, {} frames): pose distance {:.1} deg (median {:.1}) to the nearest motion-capture pose, pelvis {:.3} m, foot skating {:.3} m/s, jerk {:.0} m/s^3",
            q.label, q.frames, q.pose_distance, q.pose_distance_median, q.pelvis_height, q.skating, q.jerk
        );
    }
}

fn print_result(r: &EvalResult) {
    println!(
        "success {} over {} scored {}s (the paper's protocol){}",
        percent(&r.success),
        r.success.count,
        r.unit,
        r.ceiling
            .map(|c| format!("; ceiling at this top speed {:.1}%", 100.0 * c))
            .unwrap_or_default()
            + &r.forward_ceiling
                .map(|c| format!(", walking forwards only {:.1}%", 100.0 * c))
                .unwrap_or_default()
    );
    if r.unit == "segment" && r.every_segment.count != r.success.count {
        println!(
            "every recorded segment {} over {}",
            percent(&r.every_segment),
            r.every_segment.count
        );
    }
    println!(
        "strict per-episode {} over {} episodes; mean return {:.3}, mean length {:.1}, fell or failed {:.1}%{}",
        percent(&r.strict_episode),
        r.episodes,
        r.mean_return,
        r.mean_length,
        100.0 * r.rule_fired_rate,
        if r.terminated_rate > 0.0 {
            format!(", ended early {:.1}%", 100.0 * r.terminated_rate)
        } else {
            String::new()
        }
    );
}

/// The pose episodes start in: the one asked for, else the one `encoder` (its path, for the
/// error) was trained from, else the rest pose.
fn start_pose_for(
    asked: Option<StartPose>,
    encoder: Option<(&Path, &TaskEncoderFile)>,
) -> Result<StartPose> {
    Ok(match (asked, encoder) {
        (Some(pose), _) => pose,
        (None, Some((path, enc))) => EncoderProvenance::read(&enc.config.provenance)
            .with_context(|| path.display().to_string())?
            .trained_start_pose(),
        (None, None) => StartPose::default(),
    })
}

/// Runs `tasktokens eval`.
pub fn run(args: EvalArgs) -> Result<()> {
    let Some(task) = TaskKind::parse(&args.task) else {
        bail!(
            "unknown task `{}` (direction, steering, reach, strike, long_jump, or goals for pretraining)",
            args.task
        )
    };
    // The command line makes these one of the policies (clap's `policy` group and
    // `required_unless_present`); checked again for callers that build the arguments.
    if args.encoder.is_some() && args.mlp_checkpoint.is_some() {
        bail!("give one of --encoder PATH and --mlp-checkpoint PATH");
    }
    if args.finetune_checkpoint.is_some() && args.encoder.is_none() {
        bail!("--finetune-checkpoint needs the run's --encoder too");
    }
    let prompt = match (args.prompt, &args.encoder, &args.mlp_checkpoint) {
        (Some(_), _, Some(_)) => {
            bail!("--prompt feeds the BFM's target-pose tokens; the from-scratch MLP has no BFM")
        }
        (None, None, None) => bail!(
            "give --encoder PATH, --mlp-checkpoint PATH, or for the frozen BFM alone --prompt task (the prompt) or --prompt none (nothing)"
        ),
        (p, _, _) => p.unwrap_or_default().is_on(),
    };
    let character = args.character.load()?;
    // `train --method from-scratch` without a BFM uses the random one's configuration for the
    // observations.
    let bfm = args
        .bfm
        .load(&character, args.bfm_seed, args.mlp_checkpoint.is_some())?;
    let text = args
        .text_embedding
        .as_deref()
        .map(crate::sim_env::read_text_embedding)
        .transpose()?;
    let encoder = args
        .encoder
        .as_ref()
        .map(|p| {
            TaskEncoderFile::load(p)
                .with_context(|| format!("loading the task encoder {}", p.display()))
        })
        .transpose()?;
    let pose_input = encoder
        .as_ref()
        .map_or(PoseInput::default(), |e| e.config.pose_input);
    let start_pose = start_pose_for(
        args.start_pose,
        args.encoder.as_deref().zip(encoder.as_ref()),
    )?;
    let (spec, action_size) = obs_spec(
        task,
        &bfm.config,
        character.clone(),
        prompt,
        text.clone(),
        pose_input,
    )?;
    let policy: Box<dyn Policy> = if let (Some(p), Some(enc)) = (&args.encoder, &encoder) {
        let provenance = EncoderProvenance::read(&enc.config.provenance)
            .with_context(|| p.display().to_string())?;
        if let Some(trained) = provenance.prompt {
            if trained != prompt {
                println!(
                    "note: {} was trained {} the prompt but is evaluated {} it",
                    p.display(),
                    if trained { "with" } else { "without" },
                    if prompt { "with" } else { "without" }
                );
            }
        }
        let trained_pose = provenance.trained_start_pose();
        if trained_pose != start_pose {
            println!(
                "note: {} was trained from the {trained_pose:?} start pose but is evaluated from {start_pose:?} (--start-pose)",
                p.display(),
            );
        }
        if TaskKind::parse(&enc.config.task) != Some(task) {
            bail!(
                "{} is an encoder for task `{}`, not `{}`",
                p.display(),
                enc.config.task,
                args.task
            );
        }
        let finetune = args.finetune_checkpoint.is_some();
        let policy = TaskTokensPolicy::new(&bfm, enc, &spec, finetune)?;
        if let Some(c) = &args.finetune_checkpoint {
            let meta = checkpoint::load_actor(&policy.trainable(), c)?;
            let record =
                RunRecord::of_checkpoint(&meta).with_context(|| c.display().to_string())?;
            if record.method != Method::FineTune || record.bfm_hash != bfm.content_hash() {
                bail!(
                    "{} is not a fine-tune checkpoint of this BFM ({})",
                    c.display(),
                    meta.extra
                );
            }
            println!(
                "fine-tuned BFM from {} (update {})",
                c.display(),
                meta.updates
            );
        }
        Box::new(policy)
    } else if let Some(p) = &args.mlp_checkpoint {
        let meta = checkpoint::read_meta(p)?;
        let policy = crate::train::load_mlp_actor(
            &spec,
            &meta,
            p,
            action_size,
            bfm.config.action_log_sigma,
        )?;
        println!("MLP policy from {} (update {})", p.display(), meta.updates);
        Box::new(policy)
    } else {
        Box::new(FrozenBfmPolicy::new(&bfm, &spec)?)
    };
    let ability = match (args.top_speed, args.hand_heights.as_slice()) {
        (None, _) => None,
        (Some(v), &[lo, hi]) if v >= 0.0 && lo <= hi => Some(Ability {
            top_speed: v,
            hand_heights: [lo, hi],
        }),
        (Some(_), h) => {
            bail!("--top-speed must be >= 0 and --hand-heights two heights LOW,HIGH, got {h:?}")
        }
    };
    let mut base = SimConfig::default();
    args.solver.apply(&mut base);
    // The motion quality's poses: the bundled clips, which fit the SMPL humanoid only.
    let pose_library = match args.quality_envs {
        0 => None,
        _ => match PoseLibrary::bundled(&character) {
            Ok(l) => Some(std::sync::Arc::new(l)),
            Err(e) => {
                println!("motion quality not measured: {e:#}");
                None
            }
        },
    };
    let opts = |sim: SimConfig| EvalOptions {
        task,
        num_envs: args.num_envs,
        games: args.games,
        episode_steps: args.episode_steps,
        early_termination: args.early_termination,
        seed: args.seed,
        sim,
        character: character.clone(),
        prompt,
        text: text.clone(),
        ability,
        pose_input,
        start_pose,
        prompt_turn_rate: args.prompt_turn_rate.map(f32::to_radians),
        quality_envs: args.quality_envs,
        pose_library: pose_library.clone(),
    };
    println!(
        "task {}: {} environments x {} episodes of {} steps from the {start_pose:?} pose, seed {}, deterministic actions{}{}",
        args.task,
        args.num_envs,
        args.games,
        args.episode_steps,
        args.seed,
        if prompt { ", with the prompt" } else { "" },
        if args.early_termination {
            ", early termination"
        } else {
            ""
        }
    );
    let sweeps = !(args.friction_scale.is_empty() && args.gravity_scale.is_empty());
    if sweeps && args.record.is_some() {
        bail!("--record writes one evaluation's episodes: not with --friction-scale or --gravity-scale");
    }
    let mut rows = Vec::new();
    if !sweeps {
        let r = evaluate(policy.as_ref(), &bfm.config, &opts(base.clone()))?;
        print_result(&r);
        print_quality(&r.quality);
        print_speeds(&r.speeds);
        print_reaches(&r.reaches);
        if let Some(path) = &args.record {
            let rec = r
                .recording
                .as_ref()
                .context("--record needs --quality-envs 1 or more")?;
            rec.save(path)?;
            println!(
                "the first environment's {} episodes: {}",
                args.games,
                path.display()
            );
        }
        rows.push(SweepRow {
            parameter: "none".into(),
            scale: 1.0,
            result: r,
        });
    }
    for (parameter, scales) in [
        ("friction", &args.friction_scale),
        ("gravity", &args.gravity_scale),
    ] {
        if scales.is_empty() {
            continue;
        }
        let mut table = Vec::new();
        for &s in scales {
            let mut sim = base.clone();
            if parameter == "friction" {
                sim.ground_friction = base.ground_friction * s;
            } else {
                sim.gravity = base.gravity.map(|g| g * s);
            }
            let result = evaluate(policy.as_ref(), &bfm.config, &opts(sim))?;
            println!("{parameter} x{s:.2}: success {}", percent(&result.success));
            table.push(SweepRow {
                parameter: parameter.into(),
                scale: s,
                result,
            });
        }
        print_table(parameter, &table);
        rows.extend(table);
    }
    if let Some(p) = &args.json {
        tasktokens_runtime::format::write_atomically(p, &serde_json::to_vec_pretty(&rows)?)?;
        println!("wrote {}", p.display());
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::train::{checkpoint_path, TrainArgs};
    use tasktokens_runtime::BfmFile;

    /// Without `--start-pose`, an encoder is evaluated from the pose it was trained from (an
    /// encoder from before the provenance key: the rest pose); the flag wins.
    #[test]
    fn episodes_start_in_the_encoders_trained_pose_unless_asked_otherwise() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/steering.safetensors");
        let mut enc = TaskEncoderFile::load(&path).unwrap();
        let with =
            |enc: &TaskEncoderFile, asked| start_pose_for(asked, Some((&path, enc))).unwrap();
        for (key, pose) in [
            (None, StartPose::Rest),
            (Some("stand"), StartPose::Stand),
            (Some("rest"), StartPose::Rest),
        ] {
            match key {
                Some(k) => enc.config.provenance.insert("start_pose".into(), k.into()),
                None => enc.config.provenance.remove("start_pose"),
            };
            assert_eq!(with(&enc, None), pose, "{key:?}");
            for asked in [StartPose::Rest, StartPose::Stand] {
                assert_eq!(with(&enc, Some(asked)), asked);
            }
        }
        assert_eq!(start_pose_for(None, None).unwrap(), StartPose::Rest);
        enc.config
            .provenance
            .insert("start_pose".into(), "sitting".into());
        let e = format!(
            "{:#}",
            start_pose_for(None, Some((&path, &enc))).unwrap_err()
        );
        assert!(e.contains("steering.safetensors"), "{e}");
    }

    #[test]
    fn wilson_intervals_match_hand_computed_values() {
        // 81 of 100 at z = 1.96: [0.7222, 0.8749] (the standard worked example).
        let [lo, hi] = wilson(81, 100);
        assert!(
            (lo - 0.7222).abs() < 1e-3 && (hi - 0.8749).abs() < 1e-3,
            "{lo} {hi}"
        );
        // Zero successes still has a positive upper bound; all successes a lower one below 1.
        let [lo, hi] = wilson(0, 512);
        assert_eq!(lo, 0.0);
        assert!(hi > 0.005 && hi < 0.01, "{hi}");
        let [lo, hi] = wilson(512, 512);
        assert!(lo > 0.99 && lo < 0.995 && hi == 1.0, "{lo}");
        assert_eq!(wilson(0, 0), [0.0, 1.0]);
        let r = Rate::new(3, 4);
        assert_eq!((r.rate, r.count), (0.75, 4));
    }
    use clap::Parser;

    #[derive(Parser)]
    struct Cli<T: clap::Args> {
        #[command(flatten)]
        args: T,
    }

    fn parse<T: clap::Args>(args: &[&str]) -> T {
        Cli::<T>::parse_from(std::iter::once("t").chain(args.iter().copied())).args
    }

    /// `train` of a toy Task Tokens encoder through a random BFM on `task` into `out` for
    /// `updates` updates, plus `extra` flags.
    fn toy_train(task: &str, out: &std::path::Path, updates: &str, extra: &[&str]) -> Result<()> {
        let o = out.to_str().unwrap();
        let mut a = vec![
            "--random-bfm",
            "--task",
            task,
            "--num-envs",
            "2",
            "--horizon",
            "2",
            "--minibatch",
            "4",
            "--epochs",
            "1",
            "--encoder-widths",
            "8",
            "--critic-widths",
            "8",
            "--updates",
            updates,
            "--out",
            o,
        ];
        a.extend_from_slice(extra);
        crate::train::run(parse::<TrainArgs>(&a))
    }

    #[test]
    fn train_resume_then_evaluate_the_encoder() {
        let dir = std::env::temp_dir().join(format!("tt-train-eval-{}", std::process::id()));
        let out = dir.to_str().unwrap();
        let train = |updates: &str, resume: bool| {
            let mut a = vec![
                "--random-bfm",
                "--task",
                "steering",
                "--num-envs",
                "2",
                "--horizon",
                "3",
                "--minibatch",
                "6",
                "--epochs",
                "1",
                "--encoder-widths",
                "16",
                "--critic-widths",
                "16",
                "--updates",
                updates,
                "--out",
                out,
            ];
            if resume {
                a.push("--resume");
            }
            crate::train::run(parse::<TrainArgs>(&a)).unwrap();
        };
        train("1", false);
        // A log line of an update that was never checkpointed (killed in between) is dropped.
        let log = dir.join("log.jsonl");
        let mut text = std::fs::read_to_string(&log).unwrap();
        text.push_str(&text.replace("\"update\":1", "\"update\":2"));
        std::fs::write(&log, text).unwrap();
        train("3", true);
        let meta = checkpoint::read_meta(&checkpoint_path(&dir)).unwrap();
        assert_eq!((meta.updates, meta.env_steps), (3, 3 * 3 * 2));
        let updates: Vec<u64> = std::fs::read_to_string(&log)
            .unwrap()
            .lines()
            .map(|l| {
                serde_json::from_str::<crate::ppo::UpdateStats>(l)
                    .unwrap()
                    .update
            })
            .collect();
        assert_eq!(updates, [1, 2, 3]);
        // Resuming a finished run does nothing.
        train("3", true);

        let enc = dir.join("encoder.safetensors");
        let json = dir.join("eval.json");
        run(parse::<EvalArgs>(&[
            "--random-bfm",
            "--task",
            "steering",
            "--encoder",
            enc.to_str().unwrap(),
            "--games",
            "2",
            "--num-envs",
            "2",
            "--episode-steps",
            "8",
            "--friction-scale",
            "0.4,1",
            "--json",
            json.to_str().unwrap(),
        ]))
        .unwrap();
        let rows: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
        assert_eq!(rows.as_array().unwrap().len(), 2);
        let r = &rows[0]["result"];
        assert_eq!(r["episodes"], 4);
        assert_eq!(r["mean_length"], 8.0);
        assert_eq!(r["protocol"], PROTOCOL);
        assert_eq!(r["unit"], "segment");
        // 8-step episodes never get past Steering's 79-step grace period: nothing is scored.
        assert_eq!(r["success"]["count"], 0);
        assert_eq!(r["strict_episode"]["count"], 4);
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn a_learning_curve_scores_as_eval_leaves_training_alone_and_resumes() {
        use crate::eval::curve::read_curve;
        let dir = std::env::temp_dir().join(format!("tt-curve-{}", std::process::id()));
        let curve = ["--eval-envs", "1", "--eval-games", "1", "--eval-seed", "7"];
        let (plain, curved, resumed) = (dir.join("plain"), dir.join("curved"), dir.join("resumed"));
        toy_train("direction", &plain, "3", &[]).unwrap();
        let mut every1 = vec!["--eval-every", "1"];
        every1.extend_from_slice(&curve);
        toy_train("direction", &curved, "3", &every1).unwrap();
        // The evaluation does not change what is trained: the logs agree but for the timings.
        let stats = |d: &std::path::Path| -> Vec<(u64, f64, f64)> {
            std::fs::read_to_string(d.join("log.jsonl"))
                .unwrap()
                .lines()
                .map(|l| serde_json::from_str::<crate::ppo::UpdateStats>(l).unwrap())
                .map(|s| (s.env_steps, s.mean_reward, s.policy_loss))
                .collect()
        };
        assert_eq!(stats(&plain), stats(&curved));
        let points = read_curve(curved.join("curve.jsonl")).unwrap();
        let updates: Vec<u64> = points.iter().map(|p| p.update).collect();
        assert_eq!(updates, [0, 1, 2, 3]);
        assert_eq!(points[0].env_steps, 0);
        assert_eq!(points[3].env_steps, 3 * 2 * 2);
        // Its points are what `eval` measures on the encoder the run saved.
        let json = dir.join("eval.json");
        let enc = curved.join("encoder.safetensors");
        run(parse::<EvalArgs>(&[
            "--random-bfm",
            "--task",
            "direction",
            "--encoder",
            enc.to_str().unwrap(),
            "--num-envs",
            "1",
            "--games",
            "1",
            "--seed",
            "7",
            "--quality-envs",
            "0",
            "--json",
            json.to_str().unwrap(),
        ]))
        .unwrap();
        let rows: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
        let r = &rows[0]["result"];
        let last = &points[3];
        assert_eq!(r["mean_return"].as_f64().unwrap(), last.mean_return);
        assert_eq!(
            r["success"]["count"].as_u64().unwrap(),
            last.success.count as u64
        );
        assert_eq!((last.seed, last.num_envs, last.games), (7, 1, 1));

        // Every 2 updates and at the last; a point written past the checkpoint before a kill
        // is dropped on --resume.
        let mut every2 = vec!["--eval-every", "2"];
        every2.extend_from_slice(&curve);
        toy_train("direction", &resumed, "2", &every2).unwrap();
        let path = resumed.join("curve.jsonl");
        let mut text = std::fs::read_to_string(&path).unwrap();
        let stale = text
            .lines()
            .last()
            .unwrap()
            .replace("\"update\":2", "\"update\":5");
        text.push_str(&stale);
        text.push('\n');
        std::fs::write(&path, text).unwrap();
        every2.push("--resume");
        toy_train("direction", &resumed, "3", &every2).unwrap();
        let updates: Vec<u64> = read_curve(&path)
            .unwrap()
            .iter()
            .map(|p| p.update)
            .collect();
        assert_eq!(updates, [0, 2, 3]);
        // A resume that would score on other episodes is refused, the curve kept.
        let mut other = every2.clone();
        let seed = other.iter().position(|a| *a == "--eval-seed").unwrap() + 1;
        other[seed] = "8";
        let e = toy_train("direction", &resumed, "4", &other).unwrap_err();
        assert!(format!("{e:#}").contains("--eval-seed 7"), "{e:#}");
        assert_eq!(read_curve(&path).unwrap().len(), 3);

        let e = toy_train(
            "direction",
            &dir.join("bad"),
            "1",
            &["--eval-every", "1", "--eval-envs", "0"],
        )
        .unwrap_err();
        assert!(format!("{e:#}").contains("--eval-envs"), "{e:#}");
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn a_prompt_start_shifts_only_the_encoders_last_bias() {
        let dir = std::env::temp_dir().join(format!("tt-token-start-{}", std::process::id()));
        let train = |start: &str, out: &std::path::Path, resume: bool| {
            let (updates, flags) = if resume {
                (
                    "2",
                    vec!["--actor-lr", "0", "--token-start", start, "--resume"],
                )
            } else {
                ("1", vec!["--actor-lr", "0", "--token-start", start])
            };
            toy_train("reach", out, updates, &flags)
        };
        let encoder = |start: &str| {
            let out = dir.join(start);
            train(start, &out, false).unwrap();
            TaskEncoderFile::load(out.join("encoder.safetensors")).unwrap()
        };
        let (random, prompt) = (encoder("random"), encoder("prompt"));
        // A run resumes only with the start it was begun with.
        let e = train("random", &dir.join("prompt"), true).unwrap_err();
        assert!(format!("{e:#}").contains("different run"), "{e:#}");
        train("prompt", &dir.join("prompt"), true).unwrap();
        assert_eq!(prompt.config.provenance["token_start"], "prompt");
        let last = format!("mlp.{}.bias", random.config.widths.len() - 1);
        let mut shift = 0f32;
        for (name, w) in random.weights.iter() {
            let Some(a) = w.values() else { continue }; // a count, not a float tensor
            if name.starts_with("norm.") {
                continue; // the running input statistics follow the states each run visited
            }
            let b = prompt.weights.values(name).unwrap();
            if name == last {
                shift = a
                    .iter()
                    .zip(b)
                    .map(|(x, y)| (x - y) * (x - y))
                    .sum::<f32>()
                    .sqrt();
            } else {
                assert_eq!(a, b, "{name} differs");
            }
        }
        assert!(shift > 0.1, "the last bias moved by {shift}");
        std::fs::remove_dir_all(&dir).ok();
    }

    /// `--token-start imitate` fits the whole encoder towards the prompt's actions (the mean
    /// squared difference falls over the rounds), hands PPO its input statistics, records what
    /// it spent, resumes only as itself, and refuses the runs where there is no prompt to
    /// replace.
    #[test]
    fn an_imitating_start_fits_the_token_to_the_prompt() {
        let dir = std::env::temp_dir().join(format!("tt-imitate-{}", std::process::id()));
        let (imitate, prompt) = (dir.join("imitate"), dir.join("prompt"));
        let flags = [
            "--actor-lr",
            "0",
            "--token-start",
            "imitate",
            "--imitate-rounds",
            "3",
            "--imitate-epochs",
            "8",
            "--imitate-lr",
            "1e-2",
            // The fit's progress below is measured under one normalisation; running statistics
            // of 4 inputs a round would move it between rounds (the hand-off is checked after).
            "--encoder-norm",
            "fixed",
        ];
        toy_train("direction", &imitate, "1", &flags).unwrap();
        toy_train("direction", &prompt, "1", &["--actor-lr", "0"]).unwrap();
        // With running statistics, PPO's go on from the imitation's: the pseudo-sample, the 12
        // imitated inputs (3 rounds x 2 steps x 2 envs) and PPO's 4 (once they started from
        // the identity again, 1 + 4, and the first update moved every normalised input).
        let handed = dir.join("handed");
        toy_train("direction", &handed, "1", &flags[..flags.len() - 2]).unwrap();
        let bytes = std::fs::read(handed.join("checkpoint.safetensors")).unwrap();
        let tensors = safetensors::SafeTensors::deserialize(&bytes).unwrap();
        let count = tensors.tensor("encoder_norm.count").unwrap();
        let count = f64::from_le_bytes(count.data()[..8].try_into().unwrap());
        assert_eq!(count, 1.0 + 12.0 + 4.0);
        let log = std::fs::read_to_string(imitate.join("imitate.jsonl")).unwrap();
        let rounds: Vec<serde_json::Value> = log
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect();
        assert_eq!(rounds.len(), 3, "{log}");
        assert_eq!(
            (rounds[0]["actor"].as_str(), rounds[1]["actor"].as_str()),
            (Some("prompt"), Some("token"))
        );
        // One minibatch per round here, so a round's first-epoch difference is measured on
        // its fresh states before any step on them: held out. (The random toy BFM barely
        // responds to either token, so the differences are small, about 1e-9.)
        let (first, later) = (
            rounds[0]["mse_first"].as_f64().unwrap(),
            rounds[2]["mse_first"].as_f64().unwrap(),
        );
        assert!(
            later < 0.8 * first,
            "mean squared difference on fresh states {first} -> {later}"
        );
        assert_eq!(
            rounds[2]["env_steps"],
            3 * 2 * 2,
            "3 rounds x 2 steps x 2 envs"
        );
        let load =
            |d: &std::path::Path| TaskEncoderFile::load(d.join("encoder.safetensors")).unwrap();
        let (fitted, anchored) = (load(&imitate), load(&prompt));
        let p = &fitted.config.provenance;
        assert_eq!(p["token_start"], "imitate");
        assert_eq!(p["imitate"]["env_steps"], 3 * 2 * 2);
        assert_eq!(p["imitate"]["rounds"], 3);
        // It starts at the prompt start (same seed) and then moves every layer of the MLP.
        for (name, w) in anchored.weights.iter() {
            let (Some(a), true) = (w.values(), name.starts_with("mlp.")) else {
                continue;
            };
            assert_ne!(
                a,
                fitted.weights.values(name).unwrap(),
                "{name} did not move"
            );
        }
        let resumed = |start: &str| {
            toy_train(
                "direction",
                &imitate,
                "2",
                &[
                    "--actor-lr",
                    "0",
                    "--token-start",
                    start,
                    "--encoder-norm",
                    "fixed",
                    "--resume",
                ],
            )
        };
        let e = resumed("prompt").unwrap_err();
        assert!(
            format!("{e:#}").contains("differ: imitate, token_start"),
            "{e:#}"
        );
        // A resume continues from the checkpoint (no second imitation) and keeps the record.
        toy_train(
            "direction",
            &imitate,
            "2",
            &[&flags[..], &["--resume"]].concat(),
        )
        .unwrap();
        assert_eq!(
            std::fs::read_to_string(imitate.join("imitate.jsonl")).unwrap(),
            log
        );
        assert_eq!(
            load(&imitate).config.provenance["imitate"]["env_steps"],
            3 * 2 * 2
        );
        let e =
            toy_train("direction", &dir.join("z"), "1", &["--imitate-rounds", "3"]).unwrap_err();
        assert!(
            format!("{e:#}").contains("give --token-start imitate"),
            "{e:#}"
        );
        let e = toy_train(
            "direction",
            &dir.join("x"),
            "1",
            &[&flags[..], &["--prompt"]].concat(),
        )
        .unwrap_err();
        assert!(
            format!("{e:#}").contains("only with --method task-tokens or fine-tune"),
            "{e:#}"
        );
        // Fine-tuning starts from the imitated token too (the BFM frozen while it imitates).
        let ft = dir.join("ft");
        toy_train(
            "direction",
            &ft,
            "1",
            &[&flags[..], &["--method", "fine-tune"]].concat(),
        )
        .unwrap();
        let meta = checkpoint::read_meta(&checkpoint_path(&ft)).unwrap();
        let record = crate::run_record::RunRecord::of_checkpoint(&meta).unwrap();
        assert_eq!(record.method, Method::FineTune);
        assert_eq!(record.imitate.map(|i| i.env_steps), Some(3 * 2 * 2));
        let e = toy_train(
            "direction",
            &dir.join("w"),
            "1",
            &[&flags[..], &["--method", "from-scratch"]].concat(),
        )
        .unwrap_err();
        assert!(format!("{e:#}").contains("not with --prompt"), "{e:#}");
        let e = toy_train("long_jump", &dir.join("y"), "1", &flags).unwrap_err();
        assert!(
            format!("{e:#}").contains("no joint-conditioning prompt to imitate"),
            "{e:#}"
        );
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn train_and_evaluate_with_the_prompt() {
        let dir = std::env::temp_dir().join(format!("tt-train-prompt-{}", std::process::id()));
        toy_train("direction", &dir, "1", &["--prompt"]).unwrap();
        let meta = checkpoint::read_meta(&checkpoint_path(&dir)).unwrap();
        assert_eq!(meta.extra["prompt"], true);
        assert!(
            crate::run_record::RunRecord::of_checkpoint(&meta)
                .unwrap()
                .prompt
        );
        let enc = dir.join("encoder.safetensors");
        let eval = |extra: &[&str]| {
            let mut a = vec![
                "--random-bfm",
                "--task",
                "direction",
                "--games",
                "1",
                "--num-envs",
                "2",
                "--episode-steps",
                "3",
            ];
            a.extend_from_slice(extra);
            run(parse::<EvalArgs>(&a))
        };
        eval(&["--encoder", enc.to_str().unwrap(), "--prompt"]).unwrap();
        eval(&["--encoder", enc.to_str().unwrap(), "--prompt", "task"]).unwrap();
        // The frozen BFM alone, with the prompt ("J.C. only") and without.
        eval(&["--prompt", "task"]).unwrap();
        eval(&["--prompt", "none"]).unwrap();
        // Without a policy the prompt must be chosen; an MLP takes none; one policy at most.
        let refused = |extra: &[&str]| {
            let mut a = vec!["t", "--random-bfm", "--task", "direction"];
            a.extend_from_slice(extra);
            Cli::<EvalArgs>::try_parse_from(a).is_err()
        };
        assert!(refused(&[]));
        assert!(refused(&["--mlp-checkpoint", "m", "--prompt"]));
        assert!(refused(&["--mlp-checkpoint", "m", "--encoder", "e"]));
        assert!(refused(&["--finetune-checkpoint", "c", "--prompt", "task"]));
        assert!(!refused(&["--mlp-checkpoint", "m"]));
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn evaluation_is_seeded() {
        let bfm = BfmFile::random(BfmConfig::compact_smpl(), 1).unwrap();
        let (spec, _) = obs_spec(
            TaskKind::Direction,
            &bfm.config,
            crate::sim::CharacterModel::default_humanoid(),
            true,
            None,
            PoseInput::default(),
        )
        .unwrap();
        let policy = FrozenBfmPolicy::new(&bfm, &spec).unwrap();
        let o = EvalOptions {
            task: TaskKind::Direction,
            num_envs: 2,
            games: 2,
            episode_steps: 64,
            early_termination: false,
            seed: 2,
            sim: SimConfig::default(),
            character: crate::sim::CharacterModel::default_humanoid(),
            prompt: true,
            text: None,
            // 1.2 m/s holds every target up to 1.5 m/s within Direction's 20%: the stops and the
            // 1.2-1.5 m/s band.
            ability: Some(Ability {
                top_speed: 1.2,
                hand_heights: [0.05, 1.6],
            }),
            pose_input: PoseInput::default(),
            start_pose: StartPose::Rest,
            prompt_turn_rate: None,
            quality_envs: 1,
            pose_library: Some(std::sync::Arc::new(
                PoseLibrary::bundled(&crate::sim::CharacterModel::default_humanoid()).unwrap(),
            )),
        };
        let a = evaluate(&policy, &bfm.config, &o).unwrap();
        let b = evaluate(&policy, &bfm.config, &o).unwrap();
        assert_eq!(a, b);
        assert_eq!(a.episodes, 4);
        // 64 steps: one segment per episode past its 59-step grace (5 measured steps).
        assert_eq!(a.success.count, 4);
        // The ceiling is on the evaluation's own segments, those its speed bands count.
        let band = |low: f32| {
            a.speeds
                .iter()
                .find(|b| b.low == low)
                .map_or(0, |b| b.segments)
        };
        let reachable = band(0.0) + band(1.2);
        assert_eq!(a.ceiling, Some(reachable as f64 / 4.0), "{:?}", a.speeds);
        // Without early termination every episode runs to its limit.
        assert_eq!(a.mean_length, 64.0);
        assert_eq!(a.terminated_rate, 0.0);
        // The first environment's two episodes are recorded, a label each, and measured.
        let rec = a.recording.as_ref().unwrap();
        assert_eq!(rec.num_frames(), 128);
        assert_eq!(rec.labels[0].as_deref(), Some("episode 1"));
        assert_eq!(rec.labels[127].as_deref(), Some("episode 2"));
        let q = a.quality.as_ref().unwrap();
        assert_eq!(q.frames, 128);
        assert!(q.pose_distance.is_finite() && q.pose_distance > 0.0);
        assert!(q.pelvis_height > 0.0 && q.pelvis_height < 1.5);
    }
}
