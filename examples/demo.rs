//! The first command: one simulated humanoid driven by the bundled models through the runtime,
//! switching tasks on a schedule (Direction, Steering, Reach, then Strike), then kicking as a
//! motion-capture clip's prompt shows it, with no task encoder. Prints the step latency of the
//! runtime and each segment's outcome, and writes the motion as BVH, a PNG picture of the path
//! and the raw recording (`tasktokens export` turns recordings into BVH/PNG).
//!
//! Run: `cargo run --release --example demo [-- --models models --out demo_out --seconds 10]`
//! (`--mjcf FILE`: another MJCF of the BFM's skeleton instead of the shipped humanoid)
//!
//! The models in `models/` were made by the project's own commands (docs/RESULTS.md, "Our own
//! BFM"); how well the character does is whatever those models can do, printed as measured.

use std::io::Write;

use anyhow::{bail, Context, Result};
use tasktokens_trainer::demo::{run_demo, DemoOptions};

fn options() -> Result<DemoOptions> {
    let mut o = DemoOptions {
        models: "models".into(),
        out: "demo_out".into(),
        seconds: 10.0,
        seed: 0,
        mjcf: None,
    };
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        let mut value = || args.next().with_context(|| format!("`{a}` needs a value"));
        match a.as_str() {
            "--models" => o.models = value()?.into(),
            "--out" => o.out = value()?.into(),
            "--seconds" => o.seconds = value()?.parse().context("--seconds")?,
            "--seed" => o.seed = value()?.parse().context("--seed")?,
            "--mjcf" => o.mjcf = Some(value()?.into()),
            "-h" | "--help" => {
                println!(
                    "demo [--models DIR] [--out DIR] [--seconds PER_TASK] [--seed N] [--mjcf FILE]"
                );
                std::process::exit(0);
            }
            other => bail!("unknown argument `{other}` (try --help)"),
        }
    }
    Ok(o)
}

fn main() -> Result<()> {
    let o = options()?;
    // A closed stdout (`demo | head`) ends the printing, not the demo.
    let mut stdout = std::io::stdout();
    run_demo(&o, |line| {
        let _ = writeln!(stdout, "{line}");
    })
    .context("(run from the repository root, or pass --models DIR)")?;
    Ok(())
}
