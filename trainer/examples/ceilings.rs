//! How much success can a BFM of a given top speed reach under the paper's evaluation protocol?
//! Prints, per top speed, the ceiling of Direction, Steering and Strike (targets drawn by the
//! tasks' own sampling code, persisting across episodes, 1024 environments x 5 episodes of 299
//! steps as the authors evaluate), and Reach's ceiling for a few hand-height envelopes.
//!
//! ```sh
//! cargo run --release -p tasktokens-trainer --example ceilings [-- SPEED,SPEED,... [ENVS GAMES SEED]]
//! ```
//!
//! The top speeds default to a range from standing to 4.8 m/s; the evaluation's shape to the
//! authors' (1024 environments x 5 episodes, seed 0). These are estimates for planning: the
//! targets are drawn as the tasks draw them but not from an evaluation's random streams, and the
//! batch-wide coins make one evaluation's share of slow targets vary widely. For the ceiling of
//! one evaluation, on its own segments, pass `--top-speed` to `tasktokens eval`.

use tasktokens_trainer::sim::tasks::ceiling::{success_ceiling, Ability, Shape};
use tasktokens_trainer::sim::tasks::TaskKind;

fn main() {
    let arg = |i: usize, default: u64| -> u64 {
        std::env::args().nth(i).map_or(default, |v| {
            v.parse()
                .unwrap_or_else(|_| panic!("argument {i} `{v}`: a whole number"))
        })
    };
    let shape = Shape {
        num_envs: arg(2, 1024) as usize,
        games: arg(3, 5) as usize,
        episode_steps: 299,
        seed: arg(4, 0),
    };
    println!(
        "{} environments x {} episodes, seed {}",
        shape.num_envs, shape.games, shape.seed
    );
    println!("| top speed m/s | Direction | Steering | Strike |");
    println!("|---|---|---|---|");
    let speeds: Vec<f32> = match std::env::args().nth(1) {
        Some(list) => list
            .split(',')
            .map(|v| {
                v.trim()
                    .parse()
                    .unwrap_or_else(|_| panic!("top speed `{v}`: a number of m/s"))
            })
            .collect(),
        None => vec![0.0, 0.5, 1.0, 1.05, 1.2, 1.5, 2.0, 3.0, 4.0, 4.8],
    };
    for v in speeds {
        let a = Ability {
            top_speed: v,
            hand_heights: [0.05, 1.6],
        };
        let c = |t| 100.0 * success_ceiling(t, &a, &shape).expect("a modelled task");
        println!(
            "| {v:.2} | {:.1}% | {:.1}% | {:.1}% |",
            c(TaskKind::Direction),
            c(TaskKind::Steering),
            c(TaskKind::Strike)
        );
    }
    println!();
    println!("| hand heights m | Reach |");
    println!("|---|---|");
    for h in [[0.05f32, 1.6], [0.3, 1.6], [0.6, 1.6], [0.8, 1.5]] {
        let a = Ability {
            top_speed: 1.0,
            hand_heights: h,
        };
        let c = 100.0 * success_ceiling(TaskKind::Reach, &a, &shape).expect("modelled");
        println!("| {:.2}-{:.2} | {c:.1}% |", h[0], h[1]);
    }
}
