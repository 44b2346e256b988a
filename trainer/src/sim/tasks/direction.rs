//! Direction: walk in a target direction at a target speed.

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rapier3d::glamx::{Vec2, Vec3};

use super::segments::{Scoring, Segment, SegmentMeter};
use super::{
    dir2, heading_of, pos, rot, to_heading, yaw_quat, BatchDraws, Prompt, PromptTarget, Task,
    TaskStep, CONTROL_DT, PELVIS,
};
use crate::sim::character::BodyRole;
use crate::sim::world::World;

/// Direction's numbers (docs/TASKS.md).
#[derive(Clone, Debug, PartialEq)]
pub struct DirectionConfig {
    /// Steps between target changes.
    pub change_every: usize,
    /// Probability that a change is a fresh draw. The coin is shared by every environment that
    /// changes its target in the same step ([`BatchDraws`]), as the authors' one
    /// `np.random.binomial` per call is.
    pub fresh_probability: f32,
    /// Speed range (m/s).
    pub speed_range: [f32; 2],
    /// Largest angle change of a non-fresh change (rad).
    pub angle_change: f32,
    /// Largest speed change of a non-fresh change (m/s).
    pub speed_change: f32,
    /// Probability that the speed is 0.
    pub zero_speed_probability: f32,
    /// Steps at the start of each segment in which errors are not counted (the authors measure
    /// from the 60th step under a target on: 59).
    pub grace_steps: usize,
    /// Largest relative speed error |e| that still counts as success.
    pub max_error: f32,
    /// Weight of e^2 in the reward.
    pub error_weight: f32,
    /// Weight of s^2 in the reward.
    pub perpendicular_weight: f32,
    /// Reward is 0 when the velocity along the target direction is below this (m/s).
    pub min_parallel_velocity: f32,
    /// Pelvis height of prompt poses (m).
    pub prompt_pelvis_height: f32,
    /// Near prompt step offset.
    pub prompt_near_steps: usize,
    /// Far prompt time offset (s).
    pub prompt_far_seconds: f32,
    /// How far the prompt's pelvis may face beyond the pelvis's current heading, per second of
    /// the prompt pose's time ahead (rad/s), or `None` for the authors' prompt, which faces the
    /// target direction at once. With a rate `r`, the pose `t` seconds ahead faces the current
    /// heading turned towards the target by at most `r t`, and moves along that heading; each
    /// step's prompt starts from where the character faces then, so the character turns as
    /// fast as it follows. A student that learnt its turns from walking turns falls when asked
    /// to face about on the spot (`examples/prompt_speed --turn-rate`).
    pub prompt_turn_rate: Option<f32>,
}

impl Default for DirectionConfig {
    fn default() -> Self {
        DirectionConfig {
            change_every: 199,
            fresh_probability: 0.2,
            speed_range: [1.2, 6.0],
            angle_change: 1.57,
            speed_change: 0.3,
            zero_speed_probability: 0.05,
            grace_steps: 59,
            max_error: 0.2,
            error_weight: 10.0,
            perpendicular_weight: 0.1,
            min_parallel_velocity: -0.5,
            prompt_pelvis_height: 0.88,
            prompt_near_steps: 10,
            prompt_far_seconds: 1.0,
            prompt_turn_rate: None,
        }
    }
}

/// Shared direction/speed target state (Direction, and Steering's walking part).
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct DirectionTarget {
    pub angle: f32,
    pub speed: f32,
    pub prev_root: Vec2,
    /// Steps into the current goal segment (Goals' grace counter; Direction and Steering keep
    /// theirs in a [`SegmentMeter`]).
    pub segment_step: usize,
    pub step: usize,
}

/// The reward terms of one step.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct DirectionTerms {
    pub reward: f32,
    pub error: f32,
    /// Root speed along the target direction (m/s).
    pub along: f32,
}

impl Default for DirectionTarget {
    /// The authors' target before the first draw: angle 0 (+x), 1 m/s.
    fn default() -> Self {
        DirectionTarget {
            angle: 0.0,
            speed: 1.0,
            prev_root: Vec2::ZERO,
            segment_step: 0,
            step: 0,
        }
    }
}

impl DirectionTarget {
    /// Starts an episode: the target persists from the previous episode and takes one more
    /// draw (a random walk, or a fresh draw when `coin` says so), as the authors' reset does;
    /// the root's current position is the reference for the first velocity estimate.
    pub fn begin_episode(
        &mut self,
        world: &World,
        cfg: &DirectionConfig,
        rng: &mut ChaCha8Rng,
        coin: f32,
    ) {
        self.prev_root = pos(&world.body_states()[PELVIS]).truncate();
        self.step = 0;
        self.sample(cfg, rng, coin);
    }

    /// The next target: a fresh draw (angle ~ U[-pi, pi), speed ~ U[speed_range]) when `coin`
    /// (uniform in [0, 1), shared by the batch) is below the fresh probability, else a random
    /// walk from the current one; then, per environment, a stop with the stop probability.
    pub fn sample(&mut self, cfg: &DirectionConfig, rng: &mut ChaCha8Rng, coin: f32) {
        let pi = std::f32::consts::PI;
        if coin < cfg.fresh_probability {
            self.angle = rng.random_range(-pi..pi);
            self.speed = rng.random_range(cfg.speed_range[0]..cfg.speed_range[1]);
        } else {
            self.angle =
                super::wrap(self.angle + rng.random_range(-cfg.angle_change..cfg.angle_change));
            self.speed = (self.speed + rng.random_range(-cfg.speed_change..cfg.speed_change))
                .clamp(cfg.speed_range[0], cfg.speed_range[1]);
        }
        if rng.random::<f32>() < cfg.zero_speed_probability {
            self.speed = 0.0;
        }
    }

    /// Reward and error for a root xy velocity.
    pub fn terms(&self, cfg: &DirectionConfig, velocity: Vec2) -> DirectionTerms {
        let d = dir2(self.angle);
        let v_par = velocity.dot(d);
        let error = speed_error(self.speed, v_par);
        let perp = velocity - v_par * d;
        let s = perp.x + perp.y;
        let reward = if v_par < cfg.min_parallel_velocity {
            0.0
        } else {
            (-(cfg.error_weight * error * error + cfg.perpendicular_weight * s * s)).exp()
        };
        DirectionTerms {
            reward,
            error,
            along: v_par,
        }
    }

    /// Root xy velocity by finite differences, and advance the previous position.
    pub fn velocity(&mut self, world: &World) -> Vec2 {
        let p = pos(&world.body_states()[PELVIS]).truncate();
        let v = (p - self.prev_root) / CONTROL_DT;
        self.prev_root = p;
        v
    }

    /// Steering's observation layout (also Goals'): [`Self::observe`], then the world heading
    /// `facing` in the character's heading frame (2).
    pub fn observe_facing(&self, world: &World, facing: f32, out: &mut [f32]) {
        self.observe(world, &mut out[..3]);
        let h = heading_of(rot(&world.body_states()[PELVIS]));
        let f = to_heading(h, dir2(facing).extend(0.0));
        out[3] = f.x;
        out[4] = f.y;
    }

    pub fn observe(&self, world: &World, out: &mut [f32]) {
        let h = heading_of(rot(&world.body_states()[PELVIS]));
        let d = to_heading(h, dir2(self.angle).extend(0.0));
        out[0] = d.x;
        out[1] = d.y;
        out[2] = self.speed;
    }
}

/// Direction's speed error of `speed` against `target` (m/s): relative, or absolute where the
/// target is a stop (at most 1e-4 m/s), as the authors' `compute_heading_reward` takes it.
pub fn speed_error(target: f32, speed: f32) -> f32 {
    if target <= 1e-4 {
        target - speed
    } else {
        (target - speed) / target
    }
}

/// Coin `k` of the batch's shared draws, or one of the task's own where it runs alone.
pub(crate) fn coin(draws: Option<BatchDraws>, k: usize, rng: &mut ChaCha8Rng) -> f32 {
    match draws {
        Some(d) => d.coins[k],
        None => rng.random(),
    }
}

/// Random yaw and reset of the character at the origin.
pub(crate) fn reset_character(world: &mut World, rng: &mut ChaCha8Rng) -> f32 {
    let yaw = rng.random_range(-std::f32::consts::PI..std::f32::consts::PI);
    world.reset([0.0, 0.0], yaw);
    yaw
}

/// The Direction task.
#[derive(Clone, Debug)]
pub struct Direction {
    /// Numbers.
    pub cfg: DirectionConfig,
    pub(crate) target: DirectionTarget,
    meter: SegmentMeter,
    /// The batch's shared draws, when a `VecEnv` runs the task (else it draws its own).
    draws: Option<BatchDraws>,
}

impl Direction {
    /// A Direction task with these numbers.
    pub fn new(cfg: DirectionConfig) -> Self {
        Direction {
            meter: SegmentMeter::new(cfg.grace_steps, 2, Scoring::Every),
            cfg,
            target: DirectionTarget::default(),
            draws: None,
        }
    }

    /// Sets the target direction (world angle, rad) and speed (m/s) of the current segment.
    pub fn set_target(&mut self, angle: f32, speed: f32) {
        self.target.angle = angle;
        self.target.speed = speed;
    }
}

impl Task for Direction {
    fn name(&self) -> &'static str {
        "Direction"
    }

    fn obs_size(&self) -> usize {
        3
    }

    fn set_batch_draws(&mut self, draws: &BatchDraws) {
        self.draws = Some(*draws);
    }

    fn begin(&mut self, world: &mut World, rng: &mut ChaCha8Rng) {
        let coin = coin(self.draws, 0, rng);
        self.target.begin_episode(world, &self.cfg, rng, coin);
        self.meter.begin_episode();
    }

    fn step(&mut self, world: &World, rng: &mut ChaCha8Rng) -> TaskStep {
        let v = self.target.velocity(world);
        let t = self.target.terms(&self.cfg, v);
        self.meter.record_speed(
            t.error.abs() <= self.cfg.max_error,
            self.target.speed,
            t.along,
        );
        self.target.step += 1;
        if self.target.step.is_multiple_of(self.cfg.change_every) {
            self.meter.next_target();
            let coin = coin(self.draws, 0, rng);
            self.target.sample(&self.cfg, rng, coin);
        }
        TaskStep {
            reward: t.reward,
            terminate: false,
        }
    }

    fn observe(&self, world: &World, out: &mut [f32]) {
        self.target.observe(world, out);
    }

    fn success(&self) -> bool {
        self.meter.episode_ok()
    }

    fn end_episode(&mut self) -> Vec<Segment> {
        self.meter.end_episode()
    }

    fn prompt(&self, world: &World) -> Option<Prompt> {
        let pelvis = &world.body_states()[PELVIS];
        let root = pos(pelvis);
        let heading = heading_of(rot(pelvis));
        let near = self.cfg.prompt_near_steps as f32 * CONTROL_DT;
        let targets = [near, self.cfg.prompt_far_seconds]
            .into_iter()
            .map(|t| {
                let angle = match self.cfg.prompt_turn_rate {
                    None => self.target.angle,
                    Some(rate) => {
                        let d = self.target.angle - heading;
                        heading + d.sin().atan2(d.cos()).clamp(-rate * t, rate * t)
                    }
                };
                let v = dir2(angle) * self.target.speed;
                let xy = root.truncate() + v * t;
                PromptTarget {
                    time_offset: t,
                    body: BodyRole::Root,
                    position: Some(Vec3::new(xy.x, xy.y, self.cfg.prompt_pelvis_height).to_array()),
                    rotation: Some(yaw_quat(angle)),
                    root_heading: Some(angle),
                    root_velocity: Some(v.to_array()),
                }
            })
            .collect();
        Some(Prompt {
            targets,
            text: None,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tasktokens_runtime::config::PoseInput;

    use crate::sim::tasks::test_util::{shift_character, world_for};

    #[test]
    fn reward_on_constructed_velocities() {
        let cfg = DirectionConfig::default();
        let t = DirectionTarget {
            angle: 0.0,
            speed: 2.0,
            ..Default::default()
        };
        // Exactly on target: reward 1, error 0.
        let r = t.terms(&cfg, Vec2::new(2.0, 0.0));
        assert!((r.reward - 1.0).abs() < 1e-6 && r.error.abs() < 1e-6);
        // Half speed: e = 0.5, s = 0: exp(-2.5).
        let r = t.terms(&cfg, Vec2::new(1.0, 0.0));
        assert!((r.reward - (-2.5f32).exp()).abs() < 1e-6, "{r:?}");
        // On speed with 1 m/s sideways: s = 1: exp(-0.1).
        let r = t.terms(&cfg, Vec2::new(2.0, 1.0));
        assert!((r.reward - (-0.1f32).exp()).abs() < 1e-6);
        // Backwards faster than 0.5 m/s: 0.
        assert_eq!(t.terms(&cfg, Vec2::new(-0.6, 0.0)).reward, 0.0);
        // Zero target speed: e = v* - v_par = -0.3.
        let z = DirectionTarget { speed: 0.0, ..t };
        let r = z.terms(&cfg, Vec2::new(0.3, 0.0));
        assert!((r.error + 0.3).abs() < 1e-6);
        assert!((r.reward - (-0.9f32).exp()).abs() < 1e-6);
    }

    #[test]
    fn step_uses_finite_differences_and_tracks_success() {
        let mut task = Direction::new(DirectionConfig::default());
        let (mut world, mut rng) = world_for(&mut task);
        task.set_target(std::f32::consts::FRAC_PI_2, 1.5);
        // Move the character 1.5 m/s * dt along +y: reward 1.
        shift_character(&mut world, [0.0, 1.5 * CONTROL_DT, 0.0], [0.0; 3]);
        let s = task.step(&world, &mut rng);
        assert!((s.reward - 1.0).abs() < 1e-3, "{s:?}");
        // Standing still within the grace period (59 steps, the first just taken) does not fail;
        // after it, it does.
        for _ in 0..58 {
            task.step(&world, &mut rng);
        }
        assert!(task.success());
        task.step(&world, &mut rng);
        assert!(!task.success());
    }

    /// The authors' prompt faces the target direction at once; with a turn rate, each pose
    /// faces the pelvis's heading turned towards it by at most rate x its time ahead, and moves
    /// along that heading; a target within the rate's reach is faced as by the authors'.
    #[test]
    fn a_turn_rate_limits_how_far_the_prompt_faces_round() {
        let rate = 0.5;
        for (turn, limited) in [(2.5f32, true), (0.1, false)] {
            for turn_rate in [None, Some(rate)] {
                let mut task = Direction::new(DirectionConfig {
                    prompt_turn_rate: turn_rate,
                    ..DirectionConfig::default()
                });
                let (world, _) = world_for(&mut task);
                let h = heading_of(rot(&world.body_states()[PELVIS]));
                task.set_target(h + turn, 2.0);
                let prompt = task.prompt(&world).unwrap();
                for t in &prompt.targets {
                    let want = match turn_rate {
                        Some(r) if limited => h + r * t.time_offset,
                        _ => h + turn,
                    };
                    let got = t.root_heading.unwrap();
                    let d = (got - want).sin().atan2((got - want).cos());
                    assert!(d.abs() < 1e-4, "{turn_rate:?} {turn}: {got} vs {want}");
                    let v = t.root_velocity.unwrap();
                    assert!((v[1].atan2(v[0]) - got).sin().abs() < 1e-4);
                    assert!((Vec2::new(v[0], v[1]).length() - 2.0).abs() < 1e-4);
                }
            }
        }
    }

    /// A character that stands still through a 299-step episode whose first target asks for
    /// a walk and whose second asks it to stand: the first segment fails, the second passes.
    /// Scored per segment that is half the segments; the old per-episode rule failed it all.
    #[test]
    fn each_target_segment_is_scored_on_its_own() {
        let mut task = Direction::new(DirectionConfig::default());
        let (world, mut rng) = world_for(&mut task);
        task.set_target(0.0, 2.0);
        for step in 1..=299 {
            task.step(&world, &mut rng);
            if step == 199 {
                task.set_target(0.0, 0.0);
            }
        }
        assert!(!task.success(), "the strict rule fails the episode");
        let segments = task.end_episode();
        assert_eq!(
            segments
                .iter()
                .map(|s| (s.passed, s.measured_steps, s.scored))
                .collect::<Vec<_>>(),
            [(false, 140, true), (true, 41, true)]
        );
    }

    /// Targets persist across episodes: unless the batch's coin asks for a fresh draw, a new
    /// episode's target is a random-walk step from the last one (or a stop), never a fresh
    /// U[1.2, 6] speed; with the coin below 0.2 it is a fresh draw.
    #[test]
    fn targets_persist_across_episodes_unless_the_batch_coin_draws_afresh() {
        let cfg = DirectionConfig::default();
        let mut task = Direction::new(cfg.clone());
        let (mut world, mut rng) = world_for(&mut task);
        task.set_batch_draws(&BatchDraws { coins: [0.9, 0.9] });
        let (mut fresh_far, mut walks) = (0, 0);
        for _ in 0..400 {
            let (angle, speed) = (task.target.angle, task.target.speed);
            task.reset(&mut world, &mut rng);
            let t = &task.target;
            if t.speed == 0.0 {
                continue;
            }
            walks += 1;
            let expected = (speed + 0.3).clamp(1.2, 6.0);
            assert!(t.speed <= expected + 1e-5, "{speed} -> {}", t.speed);
            assert!((t.speed - speed).abs() <= 0.3 + 1e-5 || speed < 1.2 && t.speed == 1.2);
            assert!(super::super::wrap(t.angle - angle).abs() <= cfg.angle_change + 1e-5);
        }
        assert!(walks > 300);
        task.set_batch_draws(&BatchDraws { coins: [0.1, 0.9] });
        for _ in 0..200 {
            let speed = task.target.speed;
            task.reset(&mut world, &mut rng);
            fresh_far += ((task.target.speed - speed).abs() > 0.3 + 1e-5) as usize;
        }
        assert!(fresh_far > 100, "{fresh_far}");
    }

    #[test]
    fn observation_is_in_heading_frame() {
        let mut task = Direction::new(DirectionConfig::default());
        let (world, _) = world_for(&mut task);
        let yaw = heading_of(rot(&world.body_states()[PELVIS]));
        task.set_target(yaw + 0.5, 3.0);
        let mut o = [0.0; 3];
        task.observe(&world, &mut o);
        assert!((o[0] - 0.5f32.cos()).abs() < 1e-4 && (o[1] - 0.5f32.sin()).abs() < 1e-4);
        assert_eq!(o[2], 3.0);
        assert_eq!(task.obs_size() + PoseInput::default().size(), 9);
        let p = task.prompt(&world).unwrap();
        assert_eq!(p.targets.len(), 2);
        assert_eq!(p.targets[1].time_offset, 1.0);
    }
}
