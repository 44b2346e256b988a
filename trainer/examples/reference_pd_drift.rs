//! How far a clip's reference drifts under the PD alone: episodes start in the reference's exact
//! pose and velocities at a time of one start cell of the clip (Track's quarter-second cells,
//! `Track::start_layout`), and every step drives the PD to the reference's joint angles some
//! steps ahead (`--leads`) with the PD gains scaled (`--gains`), no policy at all. Prints, per
//! gain and lead, each episode's start time, its largest body drift (cm), the body and when.
//!
//! A clip whose drift stays small here can be tracked by a residual near zero; one that drifts
//! half a metre within a few steps asks the policy for targets that anticipate the motion.
//!
//! ```sh
//! cargo run --release -p tasktokens-trainer --example reference_pd_drift -- kick 2 0.85
//! cargo run --release -p tasktokens-trainer --example reference_pd_drift -- walk 2 0.85 --gains 1 --leads 1,3
//! cargo run --release -p tasktokens-trainer --example reference_pd_drift -- punch 2 0.85 --gains 1 --leads 3 --friction 0.1
//! ```
//!
//! `--friction` and `--no-self-collisions` tell a foot that catches on the ground or on the
//! other leg from a motion the PD cannot keep up with. On a clip with searched targets
//! (`tasktokens motion targets`) the PD drives to them whatever the lead; `--on-path` starts
//! on the path they were found on.
//!
//! Arguments: a bundled clip's name or a `*.motion.safetensors` file, the start cell (cell `k`
//! starts at `k / 4` s), and the clip time (s) where each episode stops.

use std::sync::Arc;

use clap::Parser;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use tasktokens_trainer::sim::tasks::{Task, Track, TrackConfig};
use tasktokens_trainer::sim::{CharacterModel, SimConfig, World};

#[derive(Parser)]
struct Args {
    /// A bundled clip's name or a motion file.
    clip: String,
    /// The start cell.
    cell: usize,
    /// Clip time where each episode stops (s).
    until: f32,
    /// Scales of every PD gain.
    #[arg(long, value_delimiter = ',', default_value = "1,2,4")]
    gains: Vec<f32>,
    /// Control steps ahead of the reference pose the PD drives to.
    #[arg(long, value_delimiter = ',', default_value = "1,3,5")]
    leads: Vec<usize>,
    /// Episodes per setting.
    #[arg(long, default_value_t = 8)]
    episodes: u64,
    /// Ground friction coefficient (default: the simulator's).
    #[arg(long)]
    friction: Option<f32>,
    /// Let the character's bodies pass through each other.
    #[arg(long)]
    no_self_collisions: bool,
    /// Start on the clip's searched path (`motion targets`) instead of in the reference's state.
    #[arg(long)]
    on_path: bool,
}

fn config(clip: &str) -> anyhow::Result<TrackConfig> {
    if clip.ends_with(".safetensors") {
        let mut c = TrackConfig::from_files(&[clip.into()])?;
        // The file's clip alone (no mirror image), played as recorded.
        c.clips.truncate(1);
        c.clip_weights.truncate(1);
        c.time_warp = [1.0, 1.0];
        c.switch_rate = 0.0;
        Ok(c)
    } else {
        TrackConfig::with_clips(&[clip])
    }
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    let model: Arc<CharacterModel> = CharacterModel::default_humanoid();
    for &gain in &args.gains {
        for &lead in &args.leads {
            let mut cfg = config(&args.clip)?;
            cfg.reference_lead = lead;
            cfg.max_drift = f32::INFINITY;
            cfg.path_starts = if args.on_path { 1.0 } else { 0.0 };
            let mut task = Track::new(cfg);
            let cells = task.start_layout().map_or(0, |l| l.num_cells());
            anyhow::ensure!(
                args.cell < cells,
                "cell {}: the clip has {cells} start cells",
                args.cell
            );
            let mut chances = vec![0.0; cells];
            chances[args.cell] = 1.0;
            task.set_start_weights(&chances.into());
            let mut rows = Vec::new();
            for episode in 0..args.episodes {
                let sim = SimConfig {
                    gain_scale: gain,
                    self_collisions: !args.no_self_collisions,
                    ground_friction: args
                        .friction
                        .unwrap_or(SimConfig::default().ground_friction),
                    ..SimConfig::default()
                };
                let mut world = World::new(model.clone(), sim, &task.scene());
                let mut rng = ChaCha8Rng::seed_from_u64(episode);
                world.reset([0.0, 0.0], 0.0);
                task.reset(&mut world, &mut rng);
                let start = task.time();
                let mut worst = (0f32, 0usize, start);
                while task.time() < args.until {
                    let action = task.reference_action().expect("Track has one").to_vec();
                    world.step_control(&action);
                    // With no drift limit, only a clip that does not loop ending stops it.
                    let clip_over = task.step(&world, &mut rng).terminate;
                    let (body, drift) = task.furthest_body(&world);
                    if drift > worst.0 {
                        worst = (drift, body, task.time());
                    }
                    if clip_over {
                        break;
                    }
                }
                rows.push(format!(
                    "{start:.2}: {:.0} ({} at {:.2})",
                    100.0 * worst.0,
                    model.mjcf.bodies[worst.1].name,
                    worst.2
                ));
            }
            println!("gains x{gain}, lead {lead}: {}", rows.join(", "));
        }
    }
    Ok(())
}
