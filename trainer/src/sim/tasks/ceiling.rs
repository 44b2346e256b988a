//! Success ceilings: the most success a BFM of limited ability could reach under the paper's
//! evaluation protocol, however well its task token steered it.
//!
//! Two forms:
//!
//! - [`segments_ceiling`]: on an evaluation's own scored segments (Direction, Steering, Reach),
//!   each judged by the target it asked. This is the ceiling `tasktokens eval --top-speed`
//!   prints beside a success rate: the same segments, so the two compare.
//! - [`success_ceiling`]: on targets drawn by the tasks' own sampling rules (the batch-wide
//!   coins, the persisting random walk, the stops) in an evaluation's shape, without a
//!   simulation. The draws follow the evaluation's distribution but not its random streams (an
//!   evaluation's generators also place the character and draw every coin of both targets), so
//!   for one evaluation this is an estimate: Direction's share of slow targets hangs on a few
//!   coins. It serves for planning (which top speed is worth training for) and for Strike,
//!   whose episodes do not record the box's distance.
//!
//! A segment (or episode) counts as reachable when:
//!
//! - Direction, Steering: its target speed is 0 or within the relative error of the top speed
//!   (`v* (1 - max_error) <= top_speed`); facing is assumed always achievable;
//! - Reach: the target height lies within the hand's height envelope (horizontal offsets of at
//!   most 1.06 m are assumed reachable by a step or two);
//! - Strike: the character can walk to the box at its top speed and still have
//!   [`STRIKE_SECONDS`] left to knock it over.
//!
//! Long Jump has no ceiling here (it depends on a jump, not on a speed).

use rand::Rng;
use rand_chacha::ChaCha8Rng;

use super::direction::DirectionTarget;
use super::segments::{Scoring, Segment, SegmentMeter};
use super::{DirectionConfig, ReachConfig, SteeringConfig, StrikeConfig, TaskKind, CONTROL_DT};
use crate::sim::vec_env::stream_rng;

/// Seconds a character needs at the box to knock it over (assumed by the Strike ceiling).
pub const STRIKE_SECONDS: f32 = 1.0;

/// What a BFM can do, as far as the ceilings ask.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Ability {
    /// Highest root speed it sustains (m/s).
    pub top_speed: f32,
    /// Lowest and highest right-hand height it reaches (m).
    pub hand_heights: [f32; 2],
}

/// The shape of an evaluation: environments in lock step, episodes per environment, steps per
/// episode, seed (the batch coins take stream `num_envs`, environment `i` stream `i`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Shape {
    /// Environments.
    pub num_envs: usize,
    /// Episodes per environment.
    pub games: usize,
    /// Steps per episode.
    pub episode_steps: usize,
    /// Seed.
    pub seed: u64,
}

/// The share of scored segments (or episodes) that `ability` could pass on `task` under the
/// protocol, on targets drawn in `shape` by the tasks' sampling rules (an estimate for any one
/// evaluation; see the module's documentation); `None` for tasks without a ceiling model (Long
/// Jump, Goals).
pub fn success_ceiling(task: TaskKind, ability: &Ability, shape: &Shape) -> Option<f64> {
    match task {
        TaskKind::Direction => {
            let cfg = DirectionConfig::default();
            let meter = SegmentMeter::new(cfg.grace_steps, 2, Scoring::Every);
            Some(speed_ceiling(&cfg, meter, ability, shape))
        }
        TaskKind::Steering => {
            let cfg = SteeringConfig::default();
            let meter = SegmentMeter::new(cfg.grace_steps, 2, Scoring::LastOnly);
            Some(speed_ceiling(&cfg.direction, meter, ability, shape))
        }
        TaskKind::Reach => Some(reach_ceiling(&ReachConfig::default(), ability, shape)),
        TaskKind::Strike => Some(strike_ceiling(&StrikeConfig::default(), ability, shape)),
        _ => None,
    }
}

/// The share of `segments` the protocol scores that `ability` could pass, each judged by the
/// target it recorded: Direction's and Steering's speed, Reach's height. `None` for tasks scored
/// per episode, or when no scored segment recorded its target.
pub fn segments_ceiling(task: TaskKind, ability: &Ability, segments: &[Segment]) -> Option<f64> {
    let max_error = match task {
        TaskKind::Direction => DirectionConfig::default().max_error,
        TaskKind::Steering => SteeringConfig::default().direction.max_error,
        TaskKind::Reach => 0.0,
        _ => return None,
    };
    let verdicts: Vec<bool> = segments
        .iter()
        .filter(|s| s.scored)
        .filter_map(|s| match (task, s.speed, s.reach) {
            (TaskKind::Reach, _, Some(r)) => Some(height_reachable(ability, r.target_height)),
            (TaskKind::Direction | TaskKind::Steering, Some(v), _) => {
                Some(speed_reachable(max_error, ability, v.target))
            }
            _ => None,
        })
        .collect();
    share_reachable(&verdicts)
}

/// Steering's ceiling for a BFM that walks only forwards (the bundled clips have no sidestep or
/// backward walk): of the scored segments, the stops and those whose target speed it can hold
/// and whose facing target lies within the facing tolerance (45 degrees) of the walking target.
/// `None` when no scored segment recorded its facing.
pub fn forward_walk_ceiling(ability: &Ability, segments: &[Segment]) -> Option<f64> {
    let cfg = SteeringConfig::default();
    let verdicts: Vec<bool> = segments
        .iter()
        .filter(|s| s.scored)
        .filter_map(|s| s.speed)
        .filter_map(|v| {
            let offset = v.facing_offset?;
            let stop = v.target <= 1e-4;
            Some(
                stop || (speed_reachable(cfg.direction.max_error, ability, v.target)
                    && offset <= cfg.max_facing_error),
            )
        })
        .collect();
    share_reachable(&verdicts)
}

/// The share of `reachable` that is true; `None` for none at all.
fn share_reachable(reachable: &[bool]) -> Option<f64> {
    (!reachable.is_empty())
        .then(|| reachable.iter().filter(|&&r| r).count() as f64 / reachable.len() as f64)
}

/// Whether a BFM of top speed `a.top_speed` can hold target speed `v` within `max_error`.
fn speed_reachable(max_error: f32, a: &Ability, v: f32) -> bool {
    v <= 1e-4 || v * (1.0 - max_error) <= a.top_speed
}

/// Whether the hand can be at height `h`.
fn height_reachable(a: &Ability, h: f32) -> bool {
    a.hand_heights[0] <= h && h <= a.hand_heights[1]
}

/// The environments' generators and the batch-wide one, as a `VecEnv` of this shape seeds them.
fn env_rngs(shape: &Shape) -> (Vec<ChaCha8Rng>, ChaCha8Rng) {
    let rng = |stream| stream_rng(shape.seed, stream);
    ((0..shape.num_envs).map(rng).collect(), rng(shape.num_envs))
}

fn speed_ceiling(cfg: &DirectionConfig, meter: SegmentMeter, a: &Ability, shape: &Shape) -> f64 {
    let reachable = |v: f32| speed_reachable(cfg.max_error, a, v);
    let (mut rngs, mut batch) = env_rngs(shape);
    let mut targets = vec![DirectionTarget::default(); shape.num_envs];
    let mut meters = vec![meter; shape.num_envs];
    let (mut scored, mut passed) = (0usize, 0usize);
    for _ in 0..shape.games {
        let coin: f32 = batch.random();
        for ((t, m), rng) in targets.iter_mut().zip(&mut meters).zip(&mut rngs) {
            t.sample(cfg, rng, coin);
            m.begin_episode();
        }
        for step in 1..=shape.episode_steps {
            let coin: f32 = batch.random();
            for ((t, m), rng) in targets.iter_mut().zip(&mut meters).zip(&mut rngs) {
                m.record(reachable(t.speed));
                if step.is_multiple_of(cfg.change_every) {
                    m.next_target();
                    t.sample(cfg, rng, coin);
                }
            }
        }
        for m in &mut meters {
            for s in m.end_episode().into_iter().filter(|s| s.scored) {
                scored += 1;
                passed += s.passed as usize;
            }
        }
    }
    passed as f64 / scored.max(1) as f64
}

fn reach_ceiling(cfg: &ReachConfig, a: &Ability, shape: &Shape) -> f64 {
    let (mut rngs, _) = env_rngs(shape);
    let [lo, hi] = cfg.height_range;
    let (mut scored, mut passed) = (0usize, 0usize);
    for rng in &mut rngs {
        for _ in 0..shape.games {
            let mut step = 0;
            while step < shape.episode_steps {
                let r = cfg.horizontal_range;
                let _ = (rng.random_range(-r..r), rng.random_range(-r..r));
                let h: f32 = rng.random_range(lo..hi);
                let len = rng.random_range(cfg.change_steps[0]..=cfg.change_steps[1]);
                if shape.episode_steps - step > cfg.grace_steps {
                    scored += 1;
                    passed += height_reachable(a, h) as usize;
                }
                step += len;
            }
        }
    }
    passed as f64 / scored.max(1) as f64
}

fn strike_ceiling(cfg: &StrikeConfig, a: &Ability, shape: &Shape) -> f64 {
    let (mut rngs, _) = env_rngs(shape);
    let walk = a.top_speed * (shape.episode_steps as f32 * CONTROL_DT - STRIKE_SECONDS).max(0.0);
    let (mut episodes, mut passed) = (0usize, 0usize);
    for rng in &mut rngs {
        for _ in 0..shape.games {
            let d_max = if rng.random::<f32>() < cfg.near_probability {
                cfg.max_distance[0]
            } else {
                cfg.max_distance[1]
            };
            let d: f32 = rng.random_range(cfg.min_distance..d_max);
            episodes += 1;
            // The box is hit from arm's length (its near face is 0.2 m from its centre).
            passed += (d - cfg.min_distance <= walk) as usize;
        }
    }
    passed as f64 / episodes.max(1) as f64
}

#[cfg(test)]
mod tests {
    use super::*;

    fn shape() -> Shape {
        Shape {
            num_envs: 256,
            games: 4,
            episode_steps: 299,
            seed: 7,
        }
    }

    fn ability(top_speed: f32) -> Ability {
        Ability {
            top_speed,
            hand_heights: [0.05, 1.6],
        }
    }

    #[test]
    fn speed_ceilings_grow_with_the_top_speed_and_reach_one_at_the_top() {
        for task in [TaskKind::Direction, TaskKind::Steering] {
            let c = |v: f32| success_ceiling(task, &ability(v), &shape()).unwrap();
            let (standing, walking, running) = (c(0.0), c(1.05), c(4.8));
            // Standing passes only the stop segments (5% of the draws).
            assert!(standing < 0.12, "{task:?} {standing}");
            assert!(
                standing < walking && walking < running,
                "{task:?} {walking}"
            );
            assert_eq!(running, 1.0);
        }
        // The persisting random walk keeps targets slow: a 1.5 m/s walker could pass far more
        // Direction segments than a fresh U[1.2, 6] draw would allow (0.8 * v* <= 1.5: 14%).
        // One evaluation hangs on a few batch-wide coins, so average over seeds.
        let walker = (0..8)
            .map(|seed| {
                let s = Shape { seed, ..shape() };
                success_ceiling(TaskKind::Direction, &ability(1.5), &s).unwrap()
            })
            .sum::<f64>()
            / 8.0;
        assert!(walker > 0.3, "{walker}");
    }

    /// A recorded segment asking for `speed` (Direction, Steering) or a hand at `height` (Reach).
    fn segment(scored: bool, speed: Option<f32>, height: Option<f32>) -> Segment {
        Segment {
            passed: false,
            measured_steps: 10,
            last: true,
            scored,
            speed: speed.map(|target| super::super::segments::SegmentSpeed {
                target,
                mean: 0.0,
                std: 0.0,
                facing_offset: None,
            }),
            reach: height.map(|target_height| super::super::segments::SegmentReach {
                target_height,
                mean_distance: 1.0,
                steps_within: 0,
                mean_hand_height: 0.5,
            }),
        }
    }

    #[test]
    fn segments_ceilings_judge_each_scored_segment_by_its_target() {
        let walker = Ability {
            top_speed: 1.6,
            hand_heights: [0.6, 1.2],
        };
        // 1.6 m/s holds up to 2.0 m/s within 20%: the stop, 1.3 and 2.0 of the four scored.
        let speeds = [
            segment(true, Some(0.0), None),
            segment(true, Some(1.3), None),
            segment(true, Some(2.0), None),
            segment(true, Some(2.1), None),
            segment(false, Some(5.0), None),
        ];
        let c = |task| segments_ceiling(task, &walker, &speeds);
        assert_eq!(c(TaskKind::Direction), Some(0.75));
        assert_eq!(c(TaskKind::Steering), Some(0.75));
        let heights = [
            segment(true, None, Some(0.3)),
            segment(true, None, Some(0.9)),
            segment(false, None, Some(1.0)),
        ];
        assert_eq!(
            segments_ceiling(TaskKind::Reach, &walker, &heights),
            Some(0.5)
        );
        // Per-episode tasks, and segments that did not record their target, have none.
        assert_eq!(segments_ceiling(TaskKind::Strike, &walker, &speeds), None);
        assert_eq!(segments_ceiling(TaskKind::Reach, &walker, &speeds), None);
        assert_eq!(segments_ceiling(TaskKind::Direction, &walker, &[]), None);
    }

    #[test]
    fn a_forward_walker_passes_stops_and_segments_facing_its_way() {
        let walker = ability(1.6);
        let facing = |scored, target: f32, degrees: f32| {
            let mut s = segment(scored, Some(target), None);
            s.speed.as_mut().unwrap().facing_offset = Some(degrees.to_radians());
            s
        };
        let segments = [
            facing(true, 0.0, 170.0), // a stop: turn on the spot
            facing(true, 1.3, 30.0),  // ahead, within 45 degrees
            facing(true, 1.3, 90.0),  // sideways
            facing(true, 2.5, 10.0),  // ahead, too fast
            facing(false, 1.3, 0.0),  // not scored
        ];
        assert_eq!(forward_walk_ceiling(&walker, &segments), Some(0.5));
        // Speeds alone (no facing recorded, Direction) give none.
        let plain = [segment(true, Some(1.3), None)];
        assert_eq!(forward_walk_ceiling(&walker, &plain), None);
    }

    #[test]
    fn reach_and_strike_ceilings_follow_the_envelope_and_the_speed() {
        let reach = |lo, hi| {
            let a = Ability {
                top_speed: 1.0,
                hand_heights: [lo, hi],
            };
            success_ceiling(TaskKind::Reach, &a, &shape()).unwrap()
        };
        assert_eq!(reach(0.0, 2.0), 1.0);
        // Heights are U[0.05, 1.6): a hand that reaches 0.6..1.6 m passes about 65%.
        let half = reach(0.6, 1.6);
        assert!((half - 1.0 / 1.55).abs() < 0.05, "{half}");
        let strike = |v| success_ceiling(TaskKind::Strike, &ability(v), &shape()).unwrap();
        assert!(strike(0.0) < 0.05);
        assert!(strike(0.5) < strike(1.0));
        assert_eq!(strike(2.0), 1.0);
        assert!(success_ceiling(TaskKind::LongJump, &ability(5.0), &shape()).is_none());
    }
}
