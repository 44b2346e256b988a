//! Records the bundled BFM walking in our simulator, for an open-loop replay in another one: the
//! Direction encoder, the target straight ahead at a fixed speed, from the rest pose at the
//! origin; per control step the pelvis position and the 69 action means, as CSV.
//! `tools/mujoco_compare/replay.py` plays the same actions in MuJoCo from the same start, so the
//! two simulators' responses to one action sequence can be compared without the feedback loop.
//!
//! `--idle` records zero actions (the rest pose's PD targets) instead: how far the standing
//! character sags under its weight.
//!
//! `cargo run --release -p tasktokens-trainer --example bfm_open_loop -- [--steps 90] [--speed 1.5] [--idle] > walk.csv`

use anyhow::Result;
use tasktokens_runtime::controller::{CharacterInput, Controller};
use tasktokens_runtime::observation::math::{heading_angle, try_normalize_xyzw};
use tasktokens_runtime::{BfmFile, TaskEncoderFile};
use tasktokens_trainer::sim::{CharacterModel, SimConfig, World};

fn arg(name: &str, default: f32) -> f32 {
    std::env::args()
        .skip_while(|a| a != name)
        .nth(1)
        .map(|v| v.parse().expect("a number"))
        .unwrap_or(default)
}

fn main() -> Result<()> {
    let steps = arg("--steps", 90.0) as usize;
    let speed = arg("--speed", 1.5);
    let idle = std::env::args().any(|a| a == "--idle");
    let bfm = BfmFile::load("models/bfm.safetensors")?;
    let mut ctl = Controller::new(bfm)?;
    let task = ctl.add_task(&TaskEncoderFile::load("models/direction.safetensors")?)?;
    let mut world = World::new(
        CharacterModel::default_humanoid(),
        SimConfig::default(),
        &[],
    );
    world.reset([0.0, 0.0], 0.0);
    let id = ctl.add_character(world.body_states(), 0)?;
    ctl.set_task(id, Some(task))?;
    let a = ctl.bfm().config.action_size;
    let mut means = vec![0f32; a];
    println!(
        "step,pelvis_x,pelvis_y,pelvis_z,{}",
        (0..a)
            .map(|k| format!("a{k}"))
            .collect::<Vec<_>>()
            .join(",")
    );
    for s in 0..steps {
        // The pelvis heading; the target direction is +x.
        let pelvis = try_normalize_xyzw(world.body_states()[0].rotation).unwrap_or_default();
        let h = heading_angle(pelvis);
        let obs = [(-h).cos(), (-h).sin(), speed];
        let input = CharacterInput {
            id,
            bodies: world.body_states(),
            ground_height: world.ground_height(),
            task_obs: &obs,
        };
        ctl.step(&[input], &mut means, None)?;
        if idle {
            means.fill(0.0);
        }
        let p = world.body_states()[0].position;
        println!(
            "{s},{:.4},{:.4},{:.4},{}",
            p[0],
            p[1],
            p[2],
            means
                .iter()
                .map(|v| format!("{v:.6}"))
                .collect::<Vec<_>>()
                .join(",")
        );
        world.step_control(&means);
    }
    Ok(())
}
