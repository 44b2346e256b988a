//! The `tasktokens` command line: one module per command, each with its `Args` and `run`.
//!
//! | command | arguments and entry point |
//! |---|---|
//! | `train` | [`crate::train::TrainArgs`], [`crate::train::run`] |
//! | `eval` | [`crate::eval::EvalArgs`], [`crate::eval::run`] |
//! | `pretrain expert`, `pretrain distill` | [`crate::pretrain::ExpertArgs`], [`crate::pretrain::DistillArgs`], [`crate::pretrain::run`] |
//! | `export` | [`crate::export::ExportArgs`], [`crate::export::run_export`] |
//! | `plot` | [`crate::export::PlotArgs`], [`crate::export::run_plot`] |
//! | `motion` | [`crate::motion::command::MotionCommand`], [`crate::motion::command::run`] |
//! | `convert` | [`crate::convert_cmd::ConvertArgs`], [`crate::convert_cmd::run`] |
//! | `bench-sim` | [`bench_sim::BenchSimArgs`], [`bench_sim::run`] |
//!
//! The argument groups several commands share are declared once in [`args`].

pub mod args;
pub mod bench_sim;

use anyhow::Result;
use clap::{Parser, Subcommand};

/// The `tasktokens` program's arguments.
#[derive(Parser)]
#[command(
    name = "tasktokens",
    about = "Task Tokens trainer: simulator, training, export"
)]
pub struct Cli {
    /// The command.
    #[command(subcommand)]
    pub command: Command,
}

/// The commands.
#[derive(Subcommand)]
pub enum Command {
    /// PPO training of a task encoder through the frozen BFM (or a baseline).
    Train(Box<crate::train::TrainArgs>),
    /// Success rate, mean return and episode length of a trained encoder (or a baseline), with
    /// optional friction and gravity sweeps (the paper's Figure 4).
    Eval(Box<crate::eval::EvalArgs>),
    /// Pretrain our own BFM: an MLP expert on the Goals task, then DAgger distillation into the
    /// masked-token transformer.
    #[command(subcommand)]
    Pretrain(crate::pretrain::PretrainCommand),
    /// Write a recorded rollout as BVH (Y up, centimetres), a PNG of its path and/or a contact
    /// sheet of its poses.
    Export(crate::export::ExportArgs),
    /// Plot learning curves (mean reward, success) of training logs into one PNG.
    Plot(crate::export::PlotArgs),
    /// Motion clips: import (DeepMimic) and retarget to the humanoid, check, export to look at.
    #[command(subcommand)]
    Motion(crate::motion::command::MotionCommand),
    /// Convert a ProtoMotions MaskedMimic v1 actor checkpoint (.pt or safetensors dump).
    Convert(crate::convert_cmd::ConvertArgs),
    /// Simulator throughput (control steps/s per core at N = 1, 16, 64) and PD-tracking figures.
    BenchSim(bench_sim::BenchSimArgs),
}

/// Runs the command.
pub fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Train(args) => crate::train::run(*args),
        Command::Eval(args) => crate::eval::run(*args),
        Command::Pretrain(cmd) => crate::pretrain::run(cmd),
        Command::Export(args) => crate::export::run_export(args),
        Command::Plot(args) => crate::export::run_plot(args),
        Command::Motion(cmd) => crate::motion::command::run(cmd),
        Command::Convert(args) => crate::convert_cmd::run(args),
        Command::BenchSim(args) => bench_sim::run(args),
    }
}

#[cfg(test)]
mod tests {
    /// clap's own checks of the whole command line (conflicting names, groups, defaults).
    #[test]
    fn the_command_line_is_consistent() {
        use clap::CommandFactory;
        super::Cli::command().debug_assert();
    }
}
