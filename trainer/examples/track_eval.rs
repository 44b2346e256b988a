//! How well a tracking expert (`pretrain expert --task track`) or a distilled BFM
//! (`pretrain distill`) follows each clip: per clip, episodes from the clip's beginning at a
//! random heading, played as recorded (no time warp, no mirror), deterministic actions, each
//! ending when a body drifts more than 0.5 m from its reference, when a clip that does not loop
//! ends, or after `max(clip length, --seconds)`. Prints per clip, as a Markdown table: the share
//! of episodes that tracked to the end, the mean time tracked, the mean body position error,
//! the mean largest drift, the share of 1-s windows whose root speed was within 20% of the
//! reference's, and the share of 140-step blocks that pass Direction's per-step speed rule
//! (`sim::tasks::speed_blocks`; `--seconds 10` gives two per episode) at the reference's mean
//! speed and at the character's own: what a BFM that tracks the clip would pass of Direction
//! at that speed, and how much of it the stride's speed swing costs.
//!
//! `--rule mean` ends an episode instead where the mean distance of the bodies from their
//! references exceeds 0.5 m: ProtoMotions' success test of a tracker, looser than the body
//! test above. The table then has both: the share tracked under ProtoMotions' rule, and the
//! share of those where no body ever drifted more than 0.5 m.
//!
//! ```sh
//! cargo run --release -p tasktokens-trainer --example track_eval -- runs/track/checkpoint.safetensors
//! cargo run --release -p tasktokens-trainer --example track_eval -- runs/bfm/bfm.safetensors --prompt pelvis --clips run
//! ```
//!
//! `--record DIR` keeps the first episode of each clip as a recording, named after the clip
//! (`tasktokens export --recording DIR/run.recording.safetensors --bvh run.bvh --sheet
//! run.png`).
//!
//! `--teacher EXPERT` (a BFM only) compares the BFM with a tracking expert on the same states:
//! per clip, the root mean square of the difference between the two action means, in units
//! of the action noise's sigma, over the steps of the episodes (`--driver bfm`, the default:
//! the BFM acts, as it does alone; `--driver teacher`: the expert acts and the BFM only
//! answers), and each one's change from one step to the next. A student that differs from its teacher on the teacher's own states has not
//! learned it; one that matches there but not on its own states drifts away from them.
//!
//! A BFM acts through the runtime's engine under the prompt `--prompt` (the reference's future
//! poses of one of Track's prompt body sets: `full`, `pelvis`, `pelvis_head`, `l_hand`,
//! `r_hand`, `l_foot`, `r_foot`); the standing clip's prompt is always empty.

use std::cell::RefCell;
use std::path::PathBuf;
use std::sync::Arc;

use anyhow::{bail, Context, Result};
use clap::Parser;
use tasktokens_runtime::config::BfmConfig;
use tasktokens_runtime::BfmFile;
use tasktokens_trainer::checkpoint;
use tasktokens_trainer::export::Recording;
use tasktokens_trainer::motion::{bundled, MotionClip};
use tasktokens_trainer::ppo::{EnginePolicy, MlpPolicy, Policy, VecEnv as _};
use tasktokens_trainer::run_record::RunRecord;
use tasktokens_trainer::sim::tasks::{DriftRule, TaskKind, CONTROL_DT, DEFAULT_TRACK_CLIPS};
use tasktokens_trainer::track_score::{play, WholeClip};
use tasktokens_trainer::train::load_mlp_actor;

/// The prompt names of `--prompt`, in the order of Track's `PROMPT_BODY_SETS`.
const PROMPTS: [&str; 7] = [
    "full",
    "pelvis",
    "pelvis_head",
    "l_hand",
    "r_hand",
    "l_foot",
    "r_foot",
];

#[derive(Parser)]
struct Args {
    /// A tracking expert's checkpoint or a BFM file.
    model: PathBuf,
    /// Episodes per clip.
    #[arg(long, default_value_t = 256)]
    episodes: usize,
    /// Comma-separated bundled clip names or `*.motion.safetensors` files; default: the motion
    /// files the expert (or the `--teacher`) trained on, else the default Track task's clips.
    #[arg(long, value_delimiter = ',')]
    clips: Vec<String>,
    /// The BFM's prompt (ignored for an expert).
    #[arg(long, default_value = "full")]
    prompt: String,
    /// Length of a looping clip's episode (s).
    #[arg(long, default_value_t = 5.0)]
    seconds: f32,
    /// Play every clip this many times as fast as recorded (training draws 0.75-1.3).
    #[arg(long, default_value_t = 1.0)]
    warp: f32,
    /// What ends an episode as lost: `any` (a body more than 0.5 m from its reference) or
    /// `mean` (the bodies' mean distance more than 0.5 m; ProtoMotions' rule).
    #[arg(long, default_value = "any", value_parser = ["any", "mean"])]
    rule: String,
    /// Record the first episode of each clip into this folder (`CLIP.recording.safetensors`,
    /// for `tasktokens export --bvh / --sheet`).
    #[arg(long)]
    record: Option<PathBuf>,
    /// A tracking expert to compare a BFM with, action by action (see the module docs).
    #[arg(long)]
    teacher: Option<PathBuf>,
    /// Who acts under `--teacher`: `bfm` or `teacher`.
    #[arg(long, default_value = "bfm", value_parser = ["bfm", "teacher"])]
    driver: String,
}

/// The squared differences between a BFM's and its teacher's action means, summed over the
/// steps of episodes not yet ended.
#[derive(Default)]
struct ActionGap {
    squares: f64,
    values: usize,
    /// Squared changes from one step to the next of the BFM's and the teacher's action
    /// means, and their count.
    own_changes: f64,
    taught_changes: f64,
    changes: usize,
    /// The previous step's means of the current batch, and per environment whether its
    /// episode has ended.
    previous: Option<(Vec<f32>, Vec<f32>)>,
    ended: Vec<bool>,
}

/// The squared distance between two rows.
fn squared_distance(a: &[f32], b: &[f32]) -> f64 {
    a.iter().zip(b).map(|(x, y)| ((x - y) as f64).powi(2)).sum()
}

impl ActionGap {
    /// Adds one step's means of every environment whose episode has not ended (`action`
    /// values per row).
    fn add(&mut self, own: &[f32], taught: &[f32], action: usize) {
        for i in (0..self.ended.len()).filter(|&i| !self.ended[i]) {
            let r = i * action..(i + 1) * action;
            self.squares += squared_distance(&own[r.clone()], &taught[r.clone()]);
            self.values += action;
            if let Some((own_before, taught_before)) = &self.previous {
                self.own_changes += squared_distance(&own[r.clone()], &own_before[r.clone()]);
                self.taught_changes += squared_distance(&taught[r.clone()], &taught_before[r]);
                self.changes += action;
            }
        }
        self.previous = Some((own.to_vec(), taught.to_vec()));
    }

    /// The clip's line of the comparison (`sigma`: the action noise's), where it has steps.
    fn line(&self, clip: &str, sigma: f64) -> Option<String> {
        let rms = |sum: f64, count: usize| (sum / count.max(1) as f64).sqrt() / sigma;
        (self.values > 0).then(|| {
            format!(
                "- {clip}: {:.3} sigma apart; step-to-step change {:.3} sigma (BFM), {:.3} (teacher)",
                rms(self.squares, self.values),
                rms(self.own_changes, self.changes),
                rms(self.taught_changes, self.changes)
            )
        })
    }
}

/// What acts: the expert MLP on its fields, or a BFM through the engine.
enum Actor {
    Expert(Box<MlpPolicy>),
    Bfm(Box<EnginePolicy>),
}

fn main() -> Result<()> {
    let args = Args::parse();
    let expert = checkpoint::read_meta(&args.model).ok();
    let bfm = match &expert {
        Some(meta) => {
            let record = RunRecord::of_checkpoint(meta)?;
            if TaskKind::parse(&record.task) != Some(TaskKind::Track) {
                bail!(
                    "{} is not a tracking expert ({})",
                    args.model.display(),
                    meta.extra
                );
            }
            None
        }
        None => Some(BfmFile::load(&args.model).with_context(|| {
            format!("{}: neither a checkpoint nor a BFM", args.model.display())
        })?),
    };
    let prompt_set = PROMPTS
        .iter()
        .position(|p| *p == args.prompt)
        .with_context(|| format!("--prompt `{}`: one of {}", args.prompt, PROMPTS.join(", ")))?;
    let teacher = match (&args.teacher, &bfm) {
        (None, _) => None,
        (Some(_), None) => bail!(
            "--teacher compares a BFM with an expert; {} is itself an expert",
            args.model.display()
        ),
        (Some(path), Some(_)) => {
            let meta = checkpoint::read_meta(path)
                .with_context(|| format!("--teacher {}", path.display()))?;
            let record = RunRecord::of_checkpoint(&meta)
                .with_context(|| format!("--teacher {}", path.display()))?;
            if TaskKind::parse(&record.task) != Some(TaskKind::Track) {
                bail!("--teacher {} is not a tracking expert", path.display());
            }
            Some((path.clone(), meta))
        }
    };
    let teacher_drives = args.driver == "teacher";
    if teacher_drives && teacher.is_none() {
        bail!("--driver teacher needs --teacher");
    }
    // An expert's reference action looks as far ahead as in its training.
    let reference_lead = match expert.as_ref().or(teacher.as_ref().map(|t| &t.1)) {
        Some(meta) => RunRecord::of_checkpoint(meta)?.reference_lead.unwrap_or(1),
        None => 1,
    };
    let clips = if !args.clips.is_empty() {
        args.clips.clone()
    } else {
        // The expert's clips, or the teacher's: the clip files it learnt.
        let recorded = (expert.as_ref().or(teacher.as_ref().map(|t| &t.1)))
            .map(RunRecord::of_checkpoint)
            .transpose()?;
        match recorded.and_then(|r| r.motions) {
            Some(files) => files.iter().map(|f| f.display().to_string()).collect(),
            _ => DEFAULT_TRACK_CLIPS
                .iter()
                .map(|(n, _)| n.to_string())
                .collect(),
        }
    };
    let config = bfm
        .as_ref()
        .map_or_else(BfmConfig::compact_smpl, |b| b.config.clone());
    match &expert {
        Some(m) => println!(
            "{} (expert, update {}), {} episodes per clip from the clip's start, random headings",
            args.model.display(),
            m.updates,
            args.episodes
        ),
        None => println!(
            "{} (BFM, prompt `{}`{}), {} episodes per clip from the clip's start, random headings",
            args.model.display(),
            args.prompt,
            match (&teacher, teacher_drives) {
                (Some((path, _)), true) => format!("; acted by the teacher {}", path.display()),
                (Some((path, _)), false) => format!("; compared with {}", path.display()),
                (None, _) => String::new(),
            },
            args.episodes
        ),
    }
    let drift_rule = match args.rule.as_str() {
        "mean" => DriftRule::MeanOfBodies,
        _ => DriftRule::AnyBody,
    };
    if drift_rule == DriftRule::MeanOfBodies {
        println!("episodes end where the bodies' mean distance from the reference exceeds 0.5 m (ProtoMotions' rule)");
        println!("| clip | episode length (s) | tracked to the end, mean rule | of those, no body ever > 0.5 m | mean time tracked (s) | mean body error (cm) | mean largest drift (cm) | mean largest mean drift (cm) | speed windows within 20% | 140-step blocks passing Direction's rule, at the reference's speed / its own |");
        println!("|---|---|---|---|---|---|---|---|---|");
    } else {
        println!("| clip | episode length (s) | tracked to the end | mean time tracked (s) | mean body error (cm) | mean largest drift (cm) | speed windows within 20% | 140-step blocks passing Direction's rule, at the reference's speed / its own |");
        println!("|---|---|---|---|---|---|---|");
    }
    let (mut lost_lines, mut gap_lines) = (Vec::new(), Vec::new());
    let character = tasktokens_trainer::sim::CharacterModel::default_humanoid();
    let bodies = &character.mjcf.bodies;
    for name in &clips {
        let clip = Arc::new(if name.ends_with(".safetensors") {
            MotionClip::load(name)?
        } else {
            bundled(name)?
        });
        let whole = WholeClip::new(
            clip.clone(),
            args.warp,
            args.seconds,
            reference_lead,
            prompt_set,
            drift_rule,
        );
        let seconds = whole.seconds;
        // The first batch's environment 0, until its episode ends.
        let recording: RefCell<Option<Recording>> = RefCell::new(None);
        let gap = RefCell::new(ActionGap::default());
        let sums = play(
            args.episodes,
            |b, n| {
                let mut env = whole.batch_env(b, n, &character, &config, bfm.is_some())?;
                if b == 0 && args.record.is_some() {
                    let mut r = Recording::for_world(env.sim().world(0));
                    r.push(env.sim().world(0), Some(name), &[]);
                    *recording.borrow_mut() = Some(r);
                }
                Ok(env)
            },
            |env| {
                let spec = env.obs_spec();
                let mut actor = match (&expert, &bfm) {
                    (Some(meta), _) => Actor::Expert(Box::new(load_mlp_actor(
                        &spec,
                        meta,
                        &args.model,
                        env.action_size(),
                        config.action_log_sigma,
                    )?)),
                    (None, Some(file)) => {
                        Actor::Bfm(Box::new(EnginePolicy::new(file, &spec, env.num_envs())?))
                    }
                    (None, None) => unreachable!("one of the two loaded"),
                };
                let teacher = (teacher.as_ref())
                    .map(|(path, meta)| {
                        load_mlp_actor(
                            &spec,
                            meta,
                            path,
                            env.action_size(),
                            config.action_log_sigma,
                        )
                        .with_context(|| format!("--teacher {}", path.display()))
                    })
                    .transpose()?;
                gap.borrow_mut().ended = vec![false; env.num_envs()];
                gap.borrow_mut().previous = None;
                let (gap, action) = (&gap, env.action_size());
                Ok(move |obs: &[Vec<f32>]| -> Result<Vec<f32>> {
                    let own = match &mut actor {
                        Actor::Expert(p) => {
                            p.mean(&spec.tensors(obs)?)?.flatten_all()?.to_vec1()?
                        }
                        Actor::Bfm(p) => p.mean(obs)?,
                    };
                    let Some(t) = &teacher else {
                        return Ok(own);
                    };
                    let taught: Vec<f32> = t.mean(&spec.tensors(obs)?)?.flatten_all()?.to_vec1()?;
                    gap.borrow_mut().add(&own, &taught, action);
                    Ok(if teacher_drives { taught } else { own })
                })
            },
            |b, env, ended| {
                for (i, e) in env.sim().episode_ends().iter().enumerate() {
                    gap.borrow_mut().ended[i] = ended[i] || e.is_some();
                }
                if let Some(r) = recording
                    .borrow_mut()
                    .as_mut()
                    .filter(|_| b == 0 && !ended[0])
                {
                    if env.sim().episode_ends()[0].is_none() {
                        r.push(env.sim().world(0), Some(name), &[]);
                    }
                }
            },
        )?;
        if let (Some(r), Some(dir)) = (recording.into_inner(), &args.record) {
            std::fs::create_dir_all(dir)?;
            let path = dir.join(format!("{}.recording.safetensors", clip.name));
            r.save(&path)?;
            eprintln!(
                "recorded {} frames of {} in {}",
                r.num_frames(),
                clip.name,
                path.display()
            );
        }
        let d = sums.done as f64;
        let tracked = format!(
            "{:.1}% ({}/{})",
            100.0 * sums.tracked as f64 / d,
            sums.tracked,
            sums.done
        );
        let strict = if drift_rule == DriftRule::MeanOfBodies {
            format!(" {} |", sums.tracked_strictly)
        } else {
            String::new()
        };
        let mean_drift = if drift_rule == DriftRule::MeanOfBodies {
            format!(" {:.1} |", 100.0 * sums.mean_drift / d)
        } else {
            String::new()
        };
        println!(
            "| {name} | {seconds:.2} | {tracked} |{strict} {:.2} | {:.2} | {:.1} |{mean_drift} {} | {} |",
            sums.steps as f64 * CONTROL_DT as f64 / d,
            100.0 * sums.error / d,
            100.0 * sums.drift / d,
            if sums.windows > 0.0 {
                format!(
                    "{:.1}% of {}",
                    100.0 * sums.matched / sums.windows,
                    sums.windows
                )
            } else {
                "-".into()
            },
            match sums.blocks {
                [0.0, _, _] => "-".to_string(),
                [n, r, o] => format!("{:.1}% / {:.1}% of {n}", 100.0 * r / n, 100.0 * o / n),
            }
        );
        if let Some(line) = gap
            .into_inner()
            .line(name, config.action_log_sigma.exp() as f64)
        {
            gap_lines.push(line);
        }
        if !sums.lost_by.is_empty() {
            let mut by: Vec<_> = sums.lost_by.iter().collect();
            by.sort_by_key(|(_, (n, _))| std::cmp::Reverse(*n));
            let parts: Vec<String> = by
                .iter()
                .map(|(b, (n, t))| format!("{} {n} (at {:.2} s)", bodies[**b].name, t / *n as f64))
                .collect();
            lost_lines.push(format!("- {name}: {}", parts.join(", ")));
        }
    }
    if !gap_lines.is_empty() {
        println!(
            "\nroot mean square of the BFM's action mean minus the teacher's, the {} acting:",
            if teacher_drives { "teacher" } else { "BFM" }
        );
        for l in gap_lines {
            println!("{l}");
        }
    }
    if !lost_lines.is_empty() {
        println!("\nlost by (the body furthest from its reference when an episode was lost: episodes, mean time):");
        for l in lost_lines {
            println!("{l}");
        }
    }
    Ok(())
}
