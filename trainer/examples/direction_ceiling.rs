//! How much Direction success can a BFM of a given top speed reach? Direction asks for 1.2-6
//! m/s within 20% (or standing), so a character that walks at about 1 m/s can pass only the
//! episodes whose targets are all slow. Prints, per top speed, the largest share of 300-step
//! evaluation episodes (and of 1000-step training episodes) it could pass, over 200,000 target
//! sequences drawn as the task draws them.
//!
//! ```sh
//! cargo run --release -p tasktokens-trainer --example direction_ceiling
//! ```

use tasktokens_trainer::sim::tasks::{direction_success_ceiling, DirectionConfig};

fn main() {
    let cfg = DirectionConfig::default();
    println!("top speed m/s | ceiling, 300-step episodes | ceiling, 1000-step episodes");
    for v in [0.0f32, 0.5, 1.0, 1.05, 1.2, 1.5, 2.0, 3.0, 4.0, 4.8] {
        let c = |steps| 100.0 * direction_success_ceiling(&cfg, v, steps, 200_000, 0);
        println!("{v:13.2} | {:25.1}% | {:26.1}%", c(300), c(1000));
    }
}
