//! The `tasktokens` trainer command-line program (the commands: [`tasktokens_trainer::cli`]).

use clap::Parser;

fn main() -> anyhow::Result<()> {
    tasktokens_trainer::allocator::keep_freed_memory();
    tasktokens_trainer::cli::run(tasktokens_trainer::cli::Cli::parse())
}
