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
pub mod protocol_plot;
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
pub use protocol_plot::{
    curve_band, protocol_curve_png, sweep_band, sweep_png, BandPoint, Bands, CurveMetric,
    NamedRuns, PROTOCOL_CURVE_SIZE, SWEEP_SIZE,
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

/// Arguments of `tasktokens plot`: one kind of picture, of one or more runs.
#[derive(clap::Args, Clone, Debug)]
#[command(group(clap::ArgGroup::new("kind").required(true).args(["logs", "curves", "sweeps"])))]
pub struct PlotArgs {
    /// A training log as NAME=PATH (e.g. `seed0=runs/seed0/log.jsonl`); a bare PATH is named
    /// after its folder. Repeat to compare runs on one plot: the rollouts' mean reward and
    /// success.
    #[arg(long = "log")]
    pub logs: Vec<NamedLog>,
    /// A method's learning curves under the paper's protocol as NAME=PATH[,PATH...], one
    /// `curve.jsonl` of `train --eval-every` per run (seed): drawn as their mean with one
    /// standard deviation (one run: its 95% interval) against environment steps, and printed.
    /// Repeat per method.
    #[arg(long = "curve", conflicts_with_all = ["logs", "sweeps"])]
    pub curves: Vec<NamedRuns>,
    /// A method's friction and gravity sweeps (the paper's Figure 4) as NAME=PATH[,PATH...],
    /// one `eval --friction-scale ... --gravity-scale ... --json` file per run: drawn as
    /// success against each scale, and printed. Repeat per method.
    #[arg(long = "sweep", conflicts_with_all = ["logs", "curves"])]
    pub sweeps: Vec<NamedRuns>,
    /// The PNG to write.
    #[arg(long)]
    pub out: PathBuf,
}

/// Runs `tasktokens plot`.
pub fn run_plot(args: PlotArgs) -> Result<()> {
    if !args.curves.is_empty() {
        for (name, band) in protocol_curve_png(&args.curves, &args.out)? {
            print_band(&name, "env steps", &band);
        }
    } else if !args.sweeps.is_empty() {
        let panels = sweep_png(&args.sweeps, &args.out)?;
        // Per method, its friction then its gravity sweep.
        for k in 0..args.sweeps.len() {
            for (parameter, bands) in &panels {
                print_band(&bands[k].0, parameter, &bands[k].1);
            }
        }
    } else {
        learning_curve_png(&args.logs, &args.out)?;
    }
    println!("wrote {}", args.out.display());
    Ok(())
}

/// Prints a method's points: `x: success (band)`.
fn print_band(name: &str, x: &str, band: &[BandPoint]) {
    let Some(first) = band.first() else {
        return;
    };
    let runs = match first.runs {
        1 => "1 run; {x}: success %, 95% interval".replace("{x}", x),
        n => format!("{n} runs; {x}: mean success %, +- 1 sd"),
    };
    println!("{name} ({runs}):");
    for p in band {
        println!(
            "  {:>10}: {:5.1} [{:.1}, {:.1}]",
            if x == "env steps" {
                format!("{}", p.x as u64)
            } else {
                format!("x{:.2}", p.x)
            },
            100.0 * p.mean,
            100.0 * p.low,
            100.0 * p.high
        );
    }
}
