//! Vectorised environments: determinism across thread counts, auto-reset, friction and gravity.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tasktokens_trainer::sim::character::{CharacterModel, SimConfig};
use tasktokens_trainer::sim::tasks::TaskKind;
use tasktokens_trainer::sim::vec_env::{VecEnv, VecEnvConfig};
use tasktokens_trainer::sim::world::World;

/// Runs `f` on a rayon pool of `threads` threads.
fn on_threads<T: Send>(threads: usize, f: impl FnOnce() -> T + Send) -> T {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap()
        .install(f)
}

fn run(threads: usize, task: TaskKind, steps: usize) -> (Vec<u32>, Vec<u32>, usize) {
    on_threads(threads, || {
        let mut env = VecEnv::new(VecEnvConfig {
            num_envs: 6,
            task,
            seed: 42,
            max_episode_steps: 40,
            early_termination: true,
            pose_input: Default::default(),
            sim: SimConfig::default(),
            ..VecEnvConfig::default()
        });
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let mut actions = vec![0.0f32; env.num_envs() * env.action_size()];
        let mut obs_bits = Vec::new();
        let mut reward_bits = Vec::new();
        let mut dones = 0;
        for _ in 0..steps {
            for a in &mut actions {
                *a = rng.random_range(-0.3..0.3);
            }
            env.step(&actions);
            obs_bits.extend(env.encoder_inputs().iter().map(|x| x.to_bits()));
            obs_bits.extend(
                env.body_states()
                    .iter()
                    .flat_map(|s| s.position)
                    .map(f32::to_bits),
            );
            reward_bits.extend(env.rewards().iter().map(|x| x.to_bits()));
            dones += env.dones().iter().filter(|d| **d).count();
        }
        (obs_bits, reward_bits, dones)
    })
}

#[test]
fn same_seed_same_trajectories_whatever_the_thread_count() {
    for task in [TaskKind::Strike, TaskKind::Steering] {
        let a = run(1, task, 50);
        let b = run(2, task, 50);
        let c = run(3, task, 50);
        assert!(
            a == b && b == c,
            "{task:?} trajectories differ across thread counts"
        );
        // Episodes of 40 steps auto-reset within 50 steps.
        assert!(a.2 >= 6, "{task:?}: {} episode ends", a.2);
    }
}

/// Adaptive starts on Track: characters that hold zero PD targets fall out of their clips, the
/// start chances move off the task's own towards where they fail, and they are the same for
/// one thread as for two (the counts change in the environments' order between steps).
#[test]
fn adaptive_starts_follow_failures_whatever_the_thread_count() {
    use tasktokens_trainer::sim::adaptive_starts::AdaptiveStartsConfig;
    let run = |threads: usize| {
        on_threads(threads, || {
            let mut env = VecEnv::new(VecEnvConfig {
                num_envs: 6,
                task: TaskKind::Track,
                seed: 3,
                max_episode_steps: 60,
                adaptive_starts: Some(AdaptiveStartsConfig {
                    memory_steps: 2000.0,
                    ..Default::default()
                }),
                ..VecEnvConfig::default()
            });
            let first = env.adaptive_starts().unwrap().weights().to_vec();
            let actions = vec![0.0f32; env.num_envs() * env.action_size()];
            let mut failures = 0;
            for _ in 0..60 {
                env.step(&actions);
                failures += env
                    .episode_ends()
                    .iter()
                    .flatten()
                    .filter(|e| e.terminated && !e.success)
                    .count();
            }
            let last = env.adaptive_starts().unwrap().weights().to_vec();
            (first, last, failures)
        })
    };
    let (first, last, failures) = run(1);
    assert_eq!((first.clone(), last.clone(), failures), run(2));
    assert!(failures >= 3, "{failures} failures");
    assert!((last.iter().sum::<f32>() - 1.0).abs() < 1e-4);
    let moved: f32 = first.iter().zip(&last).map(|(a, b)| (a - b).abs()).sum();
    assert!(moved > 0.1, "the chances moved by {moved}");
}

#[test]
fn every_task_runs_with_its_sizes() {
    for (task, size) in [
        (TaskKind::Direction, 9),
        (TaskKind::Steering, 11),
        (TaskKind::Reach, 9),
        (TaskKind::Strike, 21),
        (TaskKind::LongJump, 10),
    ] {
        let mut env = VecEnv::new(VecEnvConfig {
            num_envs: 2,
            task,
            ..Default::default()
        });
        assert_eq!(env.encoder_input_size(), size, "{task:?}");
        let actions = vec![0.0; 2 * 69];
        for _ in 0..5 {
            env.step(&actions);
        }
        assert!(env.encoder_inputs().iter().all(|x| x.is_finite()));
        assert!(env.rewards().iter().all(|r| r.is_finite()));
        assert_eq!(env.body_states().len(), 48);
        let _ = env.prompt(0);
    }
}

fn slide_distance(friction: f32, gravity: f32) -> (f32, f32) {
    let model = CharacterModel::default_humanoid();
    let mut w = World::new(model, SimConfig::default(), &[]);
    w.set_ground_friction(friction);
    w.set_gravity([0.0, 0.0, gravity]);
    w.reset([0.0, 0.0], 0.0);
    // Push the whole character forward at 2 m/s and let it go for 1 s.
    let handles = w.character.bodies.clone();
    for h in handles {
        w.rigid_bodies_mut()[h].set_linvel(rapier3d::glamx::Vec3::new(2.0, 0.0, 0.0), true);
    }
    let zero = vec![0.0; 69];
    let mut min_z = f32::MAX;
    for _ in 0..30 {
        w.step_control(&zero);
        min_z = min_z.min(w.body_states()[0].position[2]);
    }
    (w.body_states()[3].position[0], min_z)
}

#[test]
fn friction_and_gravity_change_the_motion() {
    let (x_grip, _) = slide_distance(1.0, -9.81);
    let (x_ice, _) = slide_distance(0.05, -9.81);
    assert!(
        x_ice > x_grip + 0.2,
        "feet slide further on ice: {x_ice} vs {x_grip}"
    );
    let (_, z_normal) = slide_distance(1.0, -9.81);
    let (_, z_heavy) = slide_distance(1.0, -15.0);
    assert_ne!(z_normal, z_heavy);
}

#[test]
fn fall_detection_follows_humanoid_md() {
    let model = CharacterModel::default_humanoid();
    let mut w = World::new(model, SimConfig::default(), &[]);
    // Limp character (zero gains) collapses: it must register a fall within 3 s.
    w.cfg.gain_scale = 0.0;
    let zero = vec![0.0; 69];
    assert!(!w.has_fallen());
    let mut fell = false;
    for _ in 0..90 {
        w.step_control(&zero);
        if w.has_fallen() {
            fell = true;
            break;
        }
    }
    assert!(fell, "a limp character must fall");
}
