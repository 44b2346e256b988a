//! Vectorised environments: N worlds stepped in parallel with rayon.

use std::sync::Arc;
use std::time::Instant;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use super::character::{CharacterModel, SimConfig};
use super::world::World;

/// Control steps per second of `n` bare worlds stepped in parallel on the global rayon pool.
pub fn throughput(
    model: &Arc<CharacterModel>,
    cfg: &SimConfig,
    n: usize,
    random: bool,
    control_steps: usize,
) -> f64 {
    let mut worlds: Vec<(World, ChaCha8Rng, Vec<f32>)> = (0..n)
        .map(|i| {
            (
                World::new(model.clone(), cfg.clone(), &[]),
                ChaCha8Rng::seed_from_u64(i as u64),
                vec![0.0f32; model.num_dofs()],
            )
        })
        .collect();
    let per_world = control_steps.div_ceil(n);
    let start = Instant::now();
    for _ in 0..per_world {
        worlds.par_iter_mut().for_each(|(w, rng, action)| {
            if random {
                for a in action.iter_mut() {
                    *a = rng.random_range(-0.5..0.5);
                }
            }
            w.step_control(action);
            if w.has_fallen() {
                w.reset([0.0, 0.0], 0.0);
            }
        });
    }
    (per_world * n) as f64 / start.elapsed().as_secs_f64()
}
