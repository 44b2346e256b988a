//! `tasktokens bench-sim`: simulator throughput (control steps/s per core at several batch
//! sizes) and PD-tracking figures ([`crate::sim::bench`]).

use anyhow::Result;

use crate::cli::args::{CharacterArgs, SolverArgs};
use crate::sim::bench::{bench, BenchOptions};
use crate::sim::PdMode;

/// Arguments of `tasktokens bench-sim`.
#[derive(clap::Args, Clone, Debug)]
pub struct BenchSimArgs {
    /// The simulated character.
    #[command(flatten)]
    pub character: CharacterArgs,
    /// Control steps per throughput measurement.
    #[arg(long, default_value_t = 3000)]
    pub steps: usize,
    /// The solver's iterations.
    #[command(flatten)]
    pub solver: SolverArgs,
    /// Disable rapier's joint warm-starting.
    #[arg(long)]
    pub no_warmstart: bool,
    /// Use rapier's stock position motors instead of our implicit PD.
    #[arg(long)]
    pub stock_motors: bool,
    /// Disable our feed-forward warm start of the PD motors.
    #[arg(long)]
    pub no_feedforward: bool,
    /// Do not add joint armature to body inertia.
    #[arg(long)]
    pub no_armature: bool,
    /// Skip the PD-quality figures.
    #[arg(long)]
    pub skip_pd: bool,
    /// Skip the multi-threaded measurements.
    #[arg(long)]
    pub no_parallel: bool,
    /// Batch sizes (comma separated).
    #[arg(long, value_delimiter = ',', default_value = "1,16,64")]
    pub sizes: Vec<usize>,
}

/// Runs `tasktokens bench-sim`.
pub fn run(args: BenchSimArgs) -> Result<()> {
    let BenchSimArgs {
        character,
        steps,
        solver,
        no_warmstart,
        stock_motors,
        no_feedforward,
        no_armature,
        skip_pd,
        no_parallel,
        sizes,
    } = args;
    let mut opts = BenchOptions {
        control_steps: steps,
        sizes,
        parallel: !no_parallel,
        skip_pd,
        ..BenchOptions::default()
    };
    if character.mjcf.is_some() || !character.body_roles.is_empty() {
        opts.model = character.load()?;
        let c = &opts.model;
        let m = &c.mjcf;
        let limited = m
            .bodies
            .iter()
            .flat_map(|b| &b.hinges)
            .filter(|h| h.effort_limit.is_some())
            .count();
        let joints = |dofs: usize| c.joints.iter().filter(|j| j.dofs == dofs).count();
        println!(
            "character: {} ({} bodies, {} hinges in {} spherical, {} revolute and {} welded joints, {:.1} kg, spawned with the pelvis at {:.3} m; {} hinges capped by an effort limit; roles {:?})",
            character
                .mjcf
                .as_ref()
                .map_or("the shipped humanoid".into(), |p| p.display().to_string()),
            m.bodies.len(),
            c.num_dofs(),
            joints(3),
            joints(1),
            joints(0),
            m.total_mass(),
            c.rest_poses[0].translation.z,
            limited,
            c.skeleton().conditioning_bodies
        );
    }
    solver.apply(&mut opts.cfg);
    opts.cfg.warmstart_joints = !no_warmstart;
    opts.cfg.armature_as_inertia = !no_armature;
    opts.cfg.feedforward = !no_feedforward;
    if stock_motors {
        opts.cfg.pd_mode = PdMode::StockPositionMotor;
    }
    bench(&opts);
    Ok(())
}
