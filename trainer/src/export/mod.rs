//! Motion export and pictures: [`Recording`]s of simulated rollouts (safetensors), BVH files
//! (writer, parser, forward kinematics) and PNG plots (the pelvis path of a recording, learning
//! curves of training logs), with the `export` and `plot` commands.
//!
//! ```no_run
//! use tasktokens_trainer::export::{trajectory_png, write_bvh, Recording};
//! use tasktokens_trainer::sim::{CharacterModel, SimConfig, World};
//!
//! let mut world = World::new(CharacterModel::default_humanoid(), SimConfig::default(), &[]);
//! let mut rec = Recording::for_world(&world);
//! rec.push(&world, Some("stand"), &[]);
//! for _ in 0..30 {
//!     world.step_control(&vec![0.0; 69]);
//!     rec.push(&world, Some("stand"), &[[1.0, 0.0, 0.0]]);
//! }
//! rec.save("stand.safetensors")?;
//! write_bvh(&rec, "stand.bvh")?;
//! trajectory_png(&rec, "stand.png")?;
//! # anyhow::Ok(())
//! ```

pub mod bvh;
pub mod plot;
pub mod recording;

#[cfg(test)]
mod tests;

use std::path::PathBuf;

use anyhow::{bail, Result};

pub use bvh::{
    bvh_to_world, to_bvh_string, world_to_bvh, write_bvh, Bvh, BvhChannel, BvhError, BvhJoint,
    JointPose, BVH_UNITS_PER_METRE,
};
pub use plot::{
    learning_curve_png, learning_curve_png_bytes, pose_sheet_png, pose_sheet_png_bytes,
    read_training_log, trajectory_png, trajectory_png_bytes, LogPoint, NamedLog,
};
pub use recording::{Recording, Skeleton, RECORDING_FORMAT, RECORDING_VERSION};

/// Arguments of `tasktokens export`: a recording to BVH and/or a PNG of its path.
#[derive(clap::Args, Clone, Debug)]
pub struct ExportArgs {
    /// The recording (`Recording` safetensors file).
    #[arg(long)]
    pub recording: PathBuf,
    /// Write the motion as BVH here (Y up, centimetres).
    #[arg(long)]
    pub bvh: Option<PathBuf>,
    /// Write a top-down picture of the pelvis path here (PNG).
    #[arg(long)]
    pub png: Option<PathBuf>,
    /// Write a contact sheet of its poses here (PNG, side and front views).
    #[arg(long)]
    pub sheet: Option<PathBuf>,
    /// Poses on the contact sheet.
    #[arg(long, default_value_t = 12)]
    pub poses: usize,
}

/// Runs `tasktokens export`.
pub fn run_export(args: ExportArgs) -> Result<()> {
    if args.bvh.is_none() && args.png.is_none() && args.sheet.is_none() {
        bail!("nothing to do: give --bvh, --png and/or --sheet");
    }
    let rec = Recording::load(&args.recording)?;
    println!(
        "{}: {} frames of {} bodies, {:.2} s",
        args.recording.display(),
        rec.num_frames(),
        rec.skeleton.num_bodies(),
        rec.num_frames() as f64 * rec.frame_time
    );
    if let Some(path) = &args.bvh {
        write_bvh(&rec, path)?;
        println!("wrote {}", path.display());
    }
    if let Some(path) = &args.png {
        trajectory_png(&rec, path)?;
        println!("wrote {}", path.display());
    }
    if let Some(path) = &args.sheet {
        pose_sheet_png(&rec, args.poses, path)?;
        println!("wrote {}", path.display());
    }
    Ok(())
}

/// Arguments of `tasktokens plot`: learning curves of one or more training logs.
#[derive(clap::Args, Clone, Debug)]
pub struct PlotArgs {
    /// A training log as NAME=PATH (e.g. `seed0=runs/seed0/log.jsonl`); a bare PATH is named
    /// after its folder. Repeat to compare runs on one plot.
    #[arg(long = "log", required = true)]
    pub logs: Vec<NamedLog>,
    /// The PNG to write.
    #[arg(long)]
    pub out: PathBuf,
}

/// Runs `tasktokens plot`.
pub fn run_plot(args: PlotArgs) -> Result<()> {
    learning_curve_png(&args.logs, &args.out)?;
    println!("wrote {}", args.out.display());
    Ok(())
}
