//! Steering: walk in one direction while facing another.

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rapier3d::glamx::{Quat, Vec2, Vec3};

use super::direction::{coin, DirectionConfig, DirectionTarget};
use super::segments::{Scoring, Segment, SegmentMeter};
use super::{
    dir2, heading_of, pos, rot, wrap, yaw_quat, BatchDraws, Prompt, PromptTarget, Task, TaskStep,
    CONTROL_DT, PELVIS,
};
use crate::sim::character::BodyRole;
use crate::sim::world::World;

/// Steering's numbers (docs/TASKS.md).
#[derive(Clone, Debug, PartialEq)]
pub struct SteeringConfig {
    /// The walking part (schedule, speeds, reward shape); its grace period is replaced below.
    pub direction: DirectionConfig,
    /// Grace steps at the start of each segment (the authors measure from the 80th step under
    /// a target on: 79).
    pub grace_steps: usize,
    /// Probability that a facing change is a fresh draw (U[-pi, pi)), else a random walk; its
    /// own coin, shared by the batch like the walking target's.
    pub facing_fresh_probability: f32,
    /// Largest facing change of a random-walk step (rad).
    pub facing_change: f32,
    /// Weight of the direction reward.
    pub direction_weight: f32,
    /// Weight of the facing reward.
    pub facing_weight: f32,
    /// Largest facing error that still counts as success (rad).
    pub max_facing_error: f32,
    /// Head height of prompt poses (m).
    pub prompt_head_height: f32,
    /// First and last near prompt step offsets.
    pub prompt_near_steps: [usize; 2],
}

impl Default for SteeringConfig {
    fn default() -> Self {
        SteeringConfig {
            direction: DirectionConfig::default(),
            grace_steps: 79,
            facing_fresh_probability: 0.2,
            facing_change: 1.57,
            direction_weight: 0.7,
            facing_weight: 0.3,
            max_facing_error: std::f32::consts::FRAC_PI_4,
            prompt_head_height: 1.5,
            prompt_near_steps: [4, 10],
        }
    }
}

/// The Steering task.
#[derive(Clone, Debug)]
pub struct Steering {
    /// Numbers.
    pub cfg: SteeringConfig,
    target: DirectionTarget,
    facing: f32,
    meter: SegmentMeter,
    /// The batch's shared draws, when a `VecEnv` runs the task (else it draws its own).
    draws: Option<BatchDraws>,
}

impl Steering {
    /// A Steering task with these numbers.
    pub fn new(cfg: SteeringConfig) -> Self {
        Steering {
            meter: SegmentMeter::new(cfg.grace_steps, 2, Scoring::LastOnly),
            cfg,
            target: DirectionTarget::default(),
            facing: 0.0,
            draws: None,
        }
    }

    /// Sets the walking direction and speed and the facing direction (world angles, rad).
    pub fn set_target(&mut self, angle: f32, speed: f32, facing: f32) {
        self.target.angle = angle;
        self.target.speed = speed;
        self.facing = facing;
    }

    /// Reward, walking error and facing error (rad) for a root velocity and heading.
    pub fn terms(&self, velocity: Vec2, heading: f32) -> (f32, f32, f32) {
        let d = self.target.terms(&self.cfg.direction, velocity);
        let f = dir2(self.facing).dot(dir2(heading));
        let reward = self.cfg.direction_weight * d.reward + self.cfg.facing_weight * f.max(0.0);
        (reward, d.error, f.clamp(-1.0, 1.0).acos())
    }

    /// The next facing: a fresh draw when the batch's facing coin says so, else a random walk
    /// (the facing persists across segments and episodes, independent of the walking direction).
    fn sample_facing(&mut self, rng: &mut ChaCha8Rng) {
        let pi = std::f32::consts::PI;
        self.facing = if coin(self.draws, 1, rng) < self.cfg.facing_fresh_probability {
            rng.random_range(-pi..pi)
        } else {
            let c = self.cfg.facing_change;
            wrap(self.facing + rng.random_range(-c..c))
        };
    }
}

impl Task for Steering {
    fn name(&self) -> &'static str {
        "Steering"
    }

    fn obs_size(&self) -> usize {
        5
    }

    fn set_batch_draws(&mut self, draws: &BatchDraws) {
        self.draws = Some(*draws);
    }

    fn begin(&mut self, world: &mut World, rng: &mut ChaCha8Rng) {
        let coin = coin(self.draws, 0, rng);
        self.target
            .begin_episode(world, &self.cfg.direction, rng, coin);
        self.sample_facing(rng);
        self.meter.begin_episode();
    }

    fn step(&mut self, world: &World, rng: &mut ChaCha8Rng) -> TaskStep {
        let v = self.target.velocity(world);
        let heading = heading_of(rot(&world.body_states()[PELVIS]));
        let (reward, error, facing_error) = self.terms(v, heading);
        let offset = dir2(self.facing).dot(dir2(self.target.angle));
        self.meter.set_facing_offset(offset.clamp(-1.0, 1.0).acos());
        self.meter.record_speed(
            error.abs() <= self.cfg.direction.max_error
                && facing_error <= self.cfg.max_facing_error,
            self.target.speed,
            v.dot(dir2(self.target.angle)),
        );
        self.target.step += 1;
        if self
            .target
            .step
            .is_multiple_of(self.cfg.direction.change_every)
        {
            self.meter.next_target();
            let coin = coin(self.draws, 0, rng);
            self.target.sample(&self.cfg.direction, rng, coin);
            self.sample_facing(rng);
        }
        TaskStep {
            reward,
            terminate: false,
        }
    }

    fn observe(&self, world: &World, out: &mut [f32]) {
        self.target.observe_facing(world, self.facing, out);
    }

    fn success(&self) -> bool {
        self.meter.episode_ok()
    }

    fn end_episode(&mut self) -> Vec<Segment> {
        self.meter.end_episode()
    }

    fn prompt(&self, world: &World) -> Option<Prompt> {
        let root = pos(&world.body_states()[PELVIS]);
        let v = dir2(self.target.angle) * self.target.speed;
        let q = yaw_quat(self.facing);
        let mut targets = Vec::new();
        for s in self.cfg.prompt_near_steps[0]..=self.cfg.prompt_near_steps[1] {
            let t = s as f32 * CONTROL_DT;
            let xy = root.truncate() + v * t;
            targets.push(PromptTarget {
                time_offset: t,
                body: BodyRole::Root,
                position: Some(
                    Vec3::new(xy.x, xy.y, self.cfg.direction.prompt_pelvis_height).to_array(),
                ),
                rotation: Some(q),
                root_heading: Some(self.facing),
                root_velocity: Some(v.to_array()),
            });
        }
        let t = self.cfg.direction.prompt_far_seconds;
        let xy = root.truncate() + v * t;
        targets.push(PromptTarget {
            time_offset: t,
            body: BodyRole::Head,
            position: Some(Vec3::new(xy.x, xy.y, self.cfg.prompt_head_height).to_array()),
            rotation: Some((Quat::from_rotation_z(self.facing)).to_array()),
            root_heading: None,
            root_velocity: None,
        });
        Some(Prompt {
            targets,
            text: None,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::tasks::test_util::world_for;
    use tasktokens_runtime::config::PoseInput;

    #[test]
    fn reward_mixes_direction_and_facing() {
        let mut s = Steering::new(SteeringConfig::default());
        s.set_target(0.0, 2.0, std::f32::consts::FRAC_PI_2);
        // On speed, facing the target: 0.7 + 0.3.
        let (r, e, f) = s.terms(Vec2::new(2.0, 0.0), std::f32::consts::FRAC_PI_2);
        assert!((r - 1.0).abs() < 1e-6 && e.abs() < 1e-6 && f.abs() < 1e-3);
        // On speed, facing the walking direction (90 deg off): 0.7 + 0.
        let (r, _, f) = s.terms(Vec2::new(2.0, 0.0), 0.0);
        assert!((r - 0.7).abs() < 1e-6 && (f - std::f32::consts::FRAC_PI_2).abs() < 1e-3);
        // Standing still, facing 60 deg off: 0.7 exp(-10) + 0.3 cos 60.
        let (r, _, _) = s.terms(
            Vec2::ZERO,
            std::f32::consts::FRAC_PI_2 - std::f32::consts::FRAC_PI_3,
        );
        assert!((r - (0.7 * (-10f32).exp() + 0.15)).abs() < 1e-5, "{r}");
    }

    #[test]
    fn a_segment_records_how_far_its_facing_lies_from_its_walking_target() {
        let mut s = Steering::new(SteeringConfig::default());
        let (world, mut rng) = world_for(&mut s);
        // Walk along +x, face 2 rad (115 degrees) to the left: a sideways-backward walk.
        s.set_target(0.0, 1.3, 2.0);
        for _ in 0..100 {
            s.step(&world, &mut rng);
        }
        let segments = s.end_episode();
        let speed = segments
            .last()
            .and_then(|g| g.speed)
            .expect("a measured segment");
        assert!(
            (speed.facing_offset.unwrap() - 2.0).abs() < 1e-5,
            "{speed:?}"
        );
        assert_eq!(speed.target, 1.3);
    }

    #[test]
    fn observation_size_and_prompt() {
        let mut s = Steering::new(SteeringConfig::default());
        let (world, _) = world_for(&mut s);
        let mut o = [0.0; 5];
        s.observe(&world, &mut o);
        assert!((o[3].hypot(o[4]) - 1.0).abs() < 1e-5);
        assert_eq!(s.obs_size() + PoseInput::default().size(), 11);
        let p = s.prompt(&world).unwrap();
        assert_eq!(p.targets.len(), 8);
        assert_eq!(p.targets.last().unwrap().body, BodyRole::Head);
    }
}
