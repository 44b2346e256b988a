//! The PD's step response in our simulator: the character hangs with its root pinned 0.5 m up
//! (no ground contact), its targets jump from the rest pose to `bench::second_pose` (bent legs,
//! arms forward, twisted trunk), and every control step prints each joint's remaining error
//! angle (the rotation angle between the joint and its target). `tools/mujoco_compare/pd_step.py`
//! prints the same for MuJoCo, so the two PDs can be compared on one pose.
//!
//! `cargo run --release -p tasktokens-trainer --example pd_step_response [-- --steps 30]`

use tasktokens_trainer::sim::{bench, CharacterModel, SimConfig, World};

fn main() {
    let steps: usize = std::env::args()
        .skip_while(|a| a != "--steps")
        .nth(1)
        .map(|v| v.parse().expect("--steps takes a number"))
        .unwrap_or(30);
    let model = CharacterModel::default_humanoid();
    let cfg = SimConfig {
        pin_root: true,
        ..SimConfig::default()
    };
    let mut world = World::new(model.clone(), cfg, &[]);
    world.lift(0.5);
    let pose = bench::second_pose(&model);
    world.character.set_target_angles(&model, &pose);
    let names: Vec<&str> = model.mjcf.bodies[1..]
        .iter()
        .map(|b| b.name.as_str())
        .collect();
    println!("step,{}", names.join(","));
    println!(
        "0,{}",
        world
            .tracking_errors()
            .iter()
            .map(|e| format!("{e:.4}"))
            .collect::<Vec<_>>()
            .join(",")
    );
    for s in 1..=steps {
        world.step_control_with_targets();
        let e = world.tracking_errors();
        println!(
            "{s},{}",
            e.iter()
                .map(|e| format!("{e:.4}"))
                .collect::<Vec<_>>()
                .join(",")
        );
    }
}
