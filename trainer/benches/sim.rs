//! Criterion benchmarks of the rapier3d simulator (issue 5): one control step (4 physics steps of
//! 1/120 s) of N = 1 and 16 humanoid worlds, idle (zero actions) and random actions in +-0.5.
//!
//! - `sim/worlds`: bare worlds stepped one after another on the calling thread (one core), as
//!   `sim::bench::throughput_single_core`; fallen worlds are reset.
//! - `sim/vec_env`: `sim::vec_env::VecEnv` (Direction task, auto-reset, rewards), stepped on the
//!   global rayon pool (`RAYON_NUM_THREADS` sets its size).
//!
//! Throughput is reported in elements/s = control steps/s (one element = one world's control
//! step). `cargo bench -p tasktokens-trainer --bench sim` (add `-- sim/worlds` etc. to filter).

use std::sync::Arc;
use std::time::Duration;

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tasktokens_trainer::sim::vec_env::{VecEnv, VecEnvConfig};
use tasktokens_trainer::sim::{CharacterModel, SimConfig, World};

const SIZES: [usize; 2] = [1, 16];
const AMPLITUDE: f32 = 0.5;

fn label(random: bool) -> &'static str {
    if random {
        "random"
    } else {
        "idle"
    }
}

fn fill_actions(rng: &mut ChaCha8Rng, actions: &mut [f32], random: bool) {
    if random {
        for a in actions.iter_mut() {
            *a = rng.random_range(-AMPLITUDE..AMPLITUDE);
        }
    }
}

fn worlds(c: &mut Criterion) {
    let model: Arc<CharacterModel> = CharacterModel::default_humanoid();
    let cfg = SimConfig::default();
    let mut group = c.benchmark_group("sim/worlds");
    group
        .sample_size(10)
        .warm_up_time(Duration::from_millis(500))
        .measurement_time(Duration::from_secs(3));
    for n in SIZES {
        group.throughput(Throughput::Elements(n as u64));
        for random in [false, true] {
            let mut ws: Vec<World> = (0..n)
                .map(|_| World::new(model.clone(), cfg.clone(), &[]))
                .collect();
            let mut rng = ChaCha8Rng::seed_from_u64(7);
            let mut action = vec![0.0f32; model.num_dofs()];
            group.bench_function(BenchmarkId::new(label(random), n), |b| {
                b.iter(|| {
                    for w in &mut ws {
                        fill_actions(&mut rng, &mut action, random);
                        w.step_control(&action);
                        if w.has_fallen() {
                            w.reset([0.0, 0.0], 0.0);
                        }
                    }
                })
            });
        }
    }
    group.finish();
}

fn vec_env(c: &mut Criterion) {
    let mut group = c.benchmark_group("sim/vec_env");
    group
        .sample_size(10)
        .warm_up_time(Duration::from_millis(500))
        .measurement_time(Duration::from_secs(3));
    for n in SIZES {
        group.throughput(Throughput::Elements(n as u64));
        for random in [false, true] {
            let mut env = VecEnv::new(VecEnvConfig {
                num_envs: n,
                ..VecEnvConfig::default()
            });
            let mut rng = ChaCha8Rng::seed_from_u64(7);
            let mut actions = vec![0.0f32; n * env.action_size()];
            group.bench_function(BenchmarkId::new(label(random), n), |b| {
                b.iter(|| {
                    fill_actions(&mut rng, &mut actions, random);
                    env.step(&actions);
                })
            });
        }
    }
    group.finish();
}

criterion_group!(benches, worlds, vec_env);
criterion_main!(benches);
