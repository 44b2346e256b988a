//! The `tasktokens` trainer command-line program.

use clap::{Parser, Subcommand};
use tasktokens_trainer::sim::bench::{bench, BenchOptions};
use tasktokens_trainer::sim::PdMode;

#[derive(Parser)]
#[command(
    name = "tasktokens",
    about = "Task Tokens trainer: simulator, training, export"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// PPO training of a task encoder through the frozen BFM (or a baseline).
    Train(Box<tasktokens_trainer::train::TrainArgs>),
    /// Success rate, mean return and episode length of a trained encoder (or a baseline), with
    /// optional friction and gravity sweeps (the paper's Figure 4).
    Eval(Box<tasktokens_trainer::eval::EvalArgs>),
    /// Pretrain our own BFM: an MLP expert on the Goals task, then DAgger distillation into the
    /// masked-token transformer.
    #[command(subcommand)]
    Pretrain(tasktokens_trainer::pretrain::PretrainCommand),
    /// Write a recorded rollout as BVH (Y up, centimetres) and/or a PNG of its path.
    Export(tasktokens_trainer::export::ExportArgs),
    /// Plot learning curves (mean reward, success) of training logs into one PNG.
    Plot(tasktokens_trainer::export::PlotArgs),
    /// Motion clips: import (DeepMimic) and retarget to the humanoid, check, export to look at.
    #[command(subcommand)]
    Motion(tasktokens_trainer::motion::command::MotionCommand),
    /// Convert a ProtoMotions MaskedMimic v1 actor checkpoint (.pt or safetensors dump).
    Convert(tasktokens_trainer::convert_cmd::ConvertArgs),
    /// Simulator throughput (control steps/s per core at N = 1, 16, 64) and PD-tracking figures.
    BenchSim {
        /// The simulated character.
        #[command(flatten)]
        character: tasktokens_trainer::sim_env::CharacterArgs,
        /// Control steps per throughput measurement.
        #[arg(long, default_value_t = 3000)]
        steps: usize,
        /// The solver's iterations.
        #[command(flatten)]
        solver: tasktokens_trainer::sim_env::SolverArgs,
        /// Disable rapier's joint warm-starting.
        #[arg(long)]
        no_warmstart: bool,
        /// Use rapier's stock position motors instead of our implicit PD.
        #[arg(long)]
        stock_motors: bool,
        /// Disable our feed-forward warm start of the PD motors.
        #[arg(long)]
        no_feedforward: bool,
        /// Do not add joint armature to body inertia.
        #[arg(long)]
        no_armature: bool,
        /// Skip the PD-quality figures.
        #[arg(long)]
        skip_pd: bool,
        /// Skip the multi-threaded measurements.
        #[arg(long)]
        no_parallel: bool,
        /// Batch sizes (comma separated).
        #[arg(long, value_delimiter = ',', default_value = "1,16,64")]
        sizes: Vec<usize>,
    },
}

fn main() -> anyhow::Result<()> {
    tasktokens_trainer::allocator::keep_freed_memory();
    let cli = Cli::parse();
    match cli.command {
        Command::Train(args) => tasktokens_trainer::train::run(*args)?,
        Command::Eval(args) => tasktokens_trainer::eval::run(*args)?,
        Command::Pretrain(cmd) => tasktokens_trainer::pretrain::run(cmd)?,
        Command::Export(args) => tasktokens_trainer::export::run_export(args)?,
        Command::Plot(args) => tasktokens_trainer::export::run_plot(args)?,
        Command::Convert(args) => tasktokens_trainer::convert_cmd::run(args)?,
        Command::Motion(cmd) => tasktokens_trainer::motion::command::run(cmd)?,
        Command::BenchSim {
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
        } => {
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
        }
    }
    Ok(())
}
