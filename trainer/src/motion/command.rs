//! The `tasktokens motion` commands: import clips, check them, export them to look at.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};

use super::bvh_import;
use super::check::{check, ClipReport};
use super::deepmimic::DeepMimicClip;
use super::quality::{measure, PoseLibrary, Quality};
use super::MotionClip;
use crate::export::{pose_sheet_png, write_bvh, Bvh, Recording};
use crate::sim::CharacterModel;

/// `tasktokens motion ...`.
#[derive(clap::Subcommand, Clone, Debug)]
pub enum MotionCommand {
    /// Retarget motion files (DeepMimic, BVH) to the humanoid and write them as
    /// `NAME.motion.safetensors`.
    Import(ImportArgs),
    /// Print the kinematic checks of motion files (penetration, foot float, skating, ranges).
    Check(CheckArgs),
    /// Write a motion file as BVH and/or a contact sheet of its poses (PNG).
    Export(MotionExportArgs),
    /// Motion quality of recordings (or clips, as the reference): distance of each pose to the
    /// nearest motion-capture pose, pelvis height, foot skating, jerk; per label too.
    Quality(QualityArgs),
    /// Search PD targets that keep the simulated character on a clip from its first frame (a
    /// beam search, `sim::target_search`) and write the clip with them: a tracking policy's
    /// residual is then added to these targets.
    Targets(TargetsArgs),
}

/// Arguments of `tasktokens motion targets`.
#[derive(clap::Args, Clone, Debug)]
pub struct TargetsArgs {
    /// The motion file (`*.motion.safetensors`), or the name of a bundled clip.
    pub clip: PathBuf,
    /// Write the clip with its targets here.
    #[arg(long)]
    pub out: PathBuf,
    /// Search up to this clip time (s; default: the clip's end).
    #[arg(long)]
    pub until: Option<f32>,
    /// States kept per control step.
    #[arg(long, default_value_t = 16)]
    pub beam: usize,
    /// Samples per kept state and step.
    #[arg(long, default_value_t = 32)]
    pub samples: usize,
    /// Standard deviation of a sample's fresh offset (angle / pi).
    #[arg(long, default_value_t = 0.1)]
    pub sigma: f32,
    /// Share of its parent's offset a sample keeps.
    #[arg(long, default_value_t = 0.7)]
    pub keep: f32,
    /// Control steps a sample is scored over.
    #[arg(long, default_value_t = 6)]
    pub window: usize,
    /// Steps ahead of the reference the base targets look.
    #[arg(long, default_value_t = 3)]
    pub lead: usize,
    /// Targets are kept up to the first step whose largest body drift exceeds this (m); the
    /// frames after it drive the reference's pose `lead` steps on.
    #[arg(long, default_value_t = 0.5)]
    pub max_drift: f32,
    /// Weight of a window's largest body drift (m) against its summed reward in a sample's
    /// score.
    #[arg(long, default_value_t = 10.0)]
    pub drift_weight: f32,
    /// Seed of the search.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Also write the searched path, the simulated character's states, as a recording
    /// (`tasktokens export --recording FILE --sheet PNG` draws it).
    #[arg(long)]
    pub record: Option<PathBuf>,
    /// Refine the clip's own targets (an earlier search's) instead of searching from the
    /// reference's pose: offsets are drawn around those targets, first averaged over this
    /// many frames (odd; 1: as they are) to take out their frame-to-frame jitter. Frames past
    /// the span the refinement keeps hold the averaged targets, so a second refinement of the
    /// result averages them again.
    #[arg(long, value_name = "FRAMES")]
    pub refine: Option<usize>,
}

/// Arguments of `tasktokens motion quality`.
#[derive(clap::Args, Clone, Debug)]
pub struct QualityArgs {
    /// Recordings (`tasktokens-recording` safetensors: the demo's, `examples/mujoco --record`'s),
    /// motion files (`*.motion.safetensors`) or names of bundled clips.
    #[arg(required = true)]
    pub inputs: Vec<PathBuf>,
    /// Also write the results as JSON to this file.
    #[arg(long)]
    pub json: Option<PathBuf>,
}

/// The formats `motion import` reads.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum MotionFormat {
    /// DeepMimic's humanoid3d JSON clips (bullet3's `pybullet_data/data/motions`).
    Deepmimic,
    /// BVH with CMU-style joint names (or SMPL's, as `tasktokens export` writes).
    Bvh,
}

/// Arguments of `tasktokens motion import`.
#[derive(clap::Args, Clone, Debug)]
pub struct ImportArgs {
    /// The motion files.
    #[arg(required = true)]
    pub inputs: Vec<PathBuf>,
    /// Their format (default: by extension, `.bvh` for BVH, else DeepMimic).
    #[arg(long, value_enum)]
    pub format: Option<MotionFormat>,
    /// The folder to write the clips to (created if missing).
    #[arg(long)]
    pub out: PathBuf,
    /// Frames per second of the written clips.
    #[arg(long, default_value_t = 30.0)]
    pub rate: f32,
    /// Provenance recorded in each clip (`{file}` is replaced by the input's file name).
    #[arg(long, default_value = "{file}")]
    pub source: String,
    /// A prefix removed from file names to make clip names.
    #[arg(long, default_value = "humanoid3d_")]
    pub strip_prefix: String,
}

/// Arguments of `tasktokens motion check`.
#[derive(clap::Args, Clone, Debug)]
pub struct CheckArgs {
    /// The motion files (`*.motion.safetensors`).
    #[arg(required = true)]
    pub clips: Vec<PathBuf>,
}

/// Arguments of `tasktokens motion export`.
#[derive(clap::Args, Clone, Debug)]
pub struct MotionExportArgs {
    /// The motion file (`*.motion.safetensors`), or the name of a bundled clip.
    pub clip: PathBuf,
    /// Write the clip as BVH here (Y up, centimetres).
    #[arg(long)]
    pub bvh: Option<PathBuf>,
    /// Write a contact sheet of its poses here (PNG, side views).
    #[arg(long)]
    pub png: Option<PathBuf>,
    /// Poses on the contact sheet.
    #[arg(long, default_value_t = 12)]
    pub poses: usize,
}

/// Runs `tasktokens motion ...`.
pub fn run(command: MotionCommand) -> Result<()> {
    let model = CharacterModel::default_humanoid();
    match command {
        MotionCommand::Import(args) => {
            std::fs::create_dir_all(&args.out)
                .with_context(|| format!("creating {}", args.out.display()))?;
            println!("{}", ClipReport::HEADER);
            for input in &args.inputs {
                let clip = import(&model, input, &args)?;
                let path = args.out.join(format!("{}.motion.safetensors", clip.name));
                clip.save(&path)?;
                println!("{}", check(&model, &clip));
            }
        }
        MotionCommand::Check(args) => {
            println!("{}", ClipReport::HEADER);
            for path in &args.clips {
                let clip = MotionClip::load(path)?;
                clip.validate(Some(&model))
                    .with_context(|| format!("checking {}", path.display()))?;
                println!("{}", check(&model, &clip));
            }
        }
        MotionCommand::Export(args) => {
            if args.bvh.is_none() && args.png.is_none() {
                bail!("nothing to write: give --bvh and/or --png");
            }
            let clip = clip_named(&model, &args.clip)?;
            let rec = recording(&model, &clip)?;
            if let Some(p) = &args.bvh {
                write_bvh(&rec, p)?;
            }
            if let Some(p) = &args.png {
                pose_sheet_png(&rec, args.poses, p)?;
            }
        }
        MotionCommand::Targets(args) => targets(&model, &args)?,
        MotionCommand::Quality(args) => {
            let library = PoseLibrary::bundled(&model)?;
            println!(
                "nearest poses among {} frames of {} clips and their mirror images",
                library.len(),
                library.clips.len()
            );
            let mut all = Vec::new();
            for input in &args.inputs {
                let name = input.to_string_lossy();
                let is_recording = input.exists()
                    && !name.ends_with(".motion.safetensors")
                    && Recording::load(input).is_ok();
                let rec = if is_recording {
                    Recording::load(input)?
                } else {
                    recording(&model, &clip_named(&model, input)?)?
                };
                let rows = measure(&model, &library, &rec)
                    .with_context(|| format!("measuring {}", input.display()))?;
                println!("{name}\n{}", Quality::HEADER);
                for r in &rows {
                    println!("{}", r.row());
                }
                all.push(serde_json::json!({"input": name, "quality": rows}));
            }
            if let Some(p) = &args.json {
                tasktokens_runtime::format::write_atomically(
                    p,
                    serde_json::to_string_pretty(&all)?.as_bytes(),
                )?;
                println!("wrote {}", p.display());
            }
        }
    }
    Ok(())
}

/// A motion file, or a bundled clip by name, checked against the character.
fn clip_named(model: &CharacterModel, path: &Path) -> Result<MotionClip> {
    let name = path.to_string_lossy();
    let clip = if !path.exists() && super::bundled_names().any(|n| n == name) {
        super::bundled(&name)?
    } else {
        MotionClip::load(path)?
    };
    clip.validate(Some(model))?;
    Ok(clip)
}

/// Reads and retargets one input file.
fn import(model: &CharacterModel, input: &Path, args: &ImportArgs) -> Result<MotionClip> {
    let file = input
        .file_name()
        .map(|n| n.to_string_lossy().to_string())
        .unwrap_or_default();
    let stem = input
        .file_stem()
        .map(|n| n.to_string_lossy().to_string())
        .unwrap_or_default();
    let name = stem.strip_prefix(&args.strip_prefix).unwrap_or(&stem);
    let source = args.source.replace("{file}", &file);
    let is_bvh = input
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("bvh"));
    let format = args.format.unwrap_or(if is_bvh {
        MotionFormat::Bvh
    } else {
        MotionFormat::Deepmimic
    });
    match format {
        MotionFormat::Deepmimic => {
            DeepMimicClip::load(input)?.retarget(model, name, &source, args.rate)
        }
        MotionFormat::Bvh => {
            bvh_import::retarget(model, &Bvh::from_file(input)?, name, &source, args.rate)
        }
    }
    .with_context(|| format!("retargeting {}", input.display()))
}

/// The clip's frames as a recording of body states.
pub fn recording(model: &CharacterModel, clip: &MotionClip) -> Result<Recording> {
    let mut rec = Recording::new(model, clip.frame_time as f64);
    for f in 0..clip.num_frames() {
        rec.push_states(&clip.body_states(model, f), Some(&clip.name), &[])?;
    }
    Ok(rec)
}

/// `tasktokens motion targets`: the search, its drift beside the plain reference's, the file.
fn targets(model: &std::sync::Arc<CharacterModel>, args: &TargetsArgs) -> Result<()> {
    use crate::sim::target_search::{search_targets, with_targets, TargetSearchConfig};
    use crate::sim::tasks::CONTROL_DT;
    use crate::sim::SimConfig;
    let clip = clip_named(model, &args.clip)?;
    let until = args.until.unwrap_or(clip.duration());
    let cfg = TargetSearchConfig {
        beam: args.beam,
        samples: args.samples,
        sigma: args.sigma,
        keep: args.keep,
        window: args.window,
        lead: args.lead,
        drift_weight: args.drift_weight,
        seed: args.seed,
        refine: args.refine.is_some(),
    };
    let clip = match args.refine {
        // A fresh search: the frames it does not keep drive the reference's pose ahead.
        None => MotionClip {
            pd_targets: None,
            pd_path: None,
            ..clip
        },
        Some(f) if f.is_multiple_of(2) => bail!(
            "--refine {f}: average the targets over an odd number of frames (a window centred on each)"
        ),
        Some(_) if clip.pd_targets.is_none() => bail!(
            "--refine: {} has no targets to refine (search them first)",
            args.clip.display()
        ),
        Some(frames) => clip.with_smoothed_targets(frames),
    };
    anyhow::ensure!(
        cfg.beam > 0 && cfg.samples > 0 && cfg.window > 0,
        "--beam, --samples and --window must be at least 1"
    );
    let finite_positive = |x: f32| x.is_finite() && x >= 0.0;
    anyhow::ensure!(
        finite_positive(cfg.sigma)
            && finite_positive(cfg.keep)
            && finite_positive(cfg.drift_weight),
        "--sigma {}, --keep {} and --drift-weight {} must be finite and not negative",
        cfg.sigma,
        cfg.keep,
        cfg.drift_weight
    );
    anyhow::ensure!(
        until.is_finite() && until > 0.0 && args.max_drift > 0.0,
        "--until {until} and --max-drift {} must be positive",
        args.max_drift
    );
    let sim = SimConfig::default();
    let clip = std::sync::Arc::new(clip);
    let started = std::time::Instant::now();
    let found = search_targets(model, &sim, clip.clone(), until, &cfg);
    let seconds = started.elapsed().as_secs_f32();
    // The plain reference (or the targets refined): one sample per step that keeps a zero
    // offset.
    let plain = TargetSearchConfig {
        beam: 1,
        samples: 1,
        window: 1,
        ..cfg.clone()
    };
    let reference = search_targets(model, &sim, clip.clone(), until, &plain);
    println!(
        "{}: searched {} control steps in {seconds:.1} s; largest body drift (cm) by clip time, searched targets / {}:",
        clip.name,
        found.actions.len(),
        match args.refine {
            Some(frames) => format!("the clip's targets averaged over {frames} frames"),
            None => format!("the reference's pose {} steps on", args.lead),
        }
    );
    let quarter = (0.25 / CONTROL_DT).round() as usize;
    for end in (quarter..=found.drift.len()).step_by(quarter) {
        println!(
            "  to {:.2} s: {:.1} / {:.1}",
            end as f32 * CONTROL_DT,
            100.0 * found.worst_drift(end),
            100.0 * reference.worst_drift(end)
        );
    }
    if let Some(path) = &args.record {
        let mut rec = Recording::new(model, CONTROL_DT as f64);
        let label = format!("{} (searched targets)", clip.name);
        for states in &found.path {
            rec.push_states(states, Some(&label), &[])?;
        }
        rec.save(path)?;
    }
    let out = with_targets(model, &clip, &found, args.lead, args.max_drift);
    out.save(&args.out)?;
    let kept = found.steps_within(args.max_drift);
    println!(
        "wrote {} (targets for the first {:.2} s, within {:.2} m)",
        args.out.display(),
        kept as f32 * CONTROL_DT,
        args.max_drift
    );
    Ok(())
}
