//! Reach: touch a point with the right hand.

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rapier3d::glamx::Vec3;

use super::segments::{Scoring, Segment, SegmentMeter};
use super::{
    heading_of, pos, rot, to_heading, Prompt, PromptTarget, Task, TaskStep, CONTROL_DT, PELVIS,
};
use crate::sim::character::BodyRole;
use crate::sim::world::World;

/// Reach's numbers (docs/TASKS.md).
#[derive(Clone, Debug, PartialEq)]
pub struct ReachConfig {
    /// Horizontal offset range of a target from the root, per axis (m).
    pub horizontal_range: f32,
    /// Target height range (m).
    pub height_range: [f32; 2],
    /// Steps between target changes (inclusive range).
    pub change_steps: [usize; 2],
    /// Reward: exp(-scale |p_hand - p*|^2).
    pub reward_scale: f32,
    /// Success radius (m).
    pub success_radius: f32,
    /// Steps after a target change before the success radius applies (the authors' reach
    /// deadline: measured from the 61st step on).
    pub grace_steps: usize,
    /// Far prompt: time offset dt * max(steps to the reach deadline - margin, min), the
    /// deadline being the end of the grace period.
    pub prompt_margin_steps: usize,
    /// Far prompt: smallest step offset.
    pub prompt_min_steps: usize,
}

impl Default for ReachConfig {
    fn default() -> Self {
        ReachConfig {
            horizontal_range: 0.75,
            height_range: [0.05, 1.6],
            change_steps: [90, 119],
            reward_scale: 4.0,
            success_radius: 0.2,
            grace_steps: 60,
            prompt_margin_steps: 10,
            prompt_min_steps: 3,
        }
    }
}

/// The Reach task.
#[derive(Clone, Debug)]
pub struct Reach {
    /// Numbers.
    pub cfg: ReachConfig,
    target: Vec3,
    segment_length: usize,
    meter: SegmentMeter,
}

impl Reach {
    /// A Reach task with these numbers.
    pub fn new(cfg: ReachConfig) -> Self {
        Reach {
            meter: SegmentMeter::new(cfg.grace_steps, 1, Scoring::Every),
            cfg,
            target: Vec3::ZERO,
            segment_length: 100,
        }
    }

    /// Sets the current target (world position).
    pub fn set_target(&mut self, target: [f32; 3]) {
        self.target = Vec3::from_array(target);
    }

    /// The current target.
    pub fn target(&self) -> [f32; 3] {
        self.target.to_array()
    }

    /// Reward for a hand position.
    pub fn reward_at(&self, hand: Vec3) -> f32 {
        (-self.cfg.reward_scale * (hand - self.target).length_squared()).exp()
    }

    fn sample(&mut self, world: &World, rng: &mut ChaCha8Rng) {
        let root = pos(&world.body_states()[PELVIS]);
        let r = self.cfg.horizontal_range;
        self.target = Vec3::new(
            root.x + rng.random_range(-r..r),
            root.y + rng.random_range(-r..r),
            rng.random_range(self.cfg.height_range[0]..self.cfg.height_range[1]),
        );
        self.segment_length = rng.random_range(self.cfg.change_steps[0]..=self.cfg.change_steps[1]);
    }
}

impl Task for Reach {
    fn name(&self) -> &'static str {
        "Reach"
    }

    fn obs_size(&self) -> usize {
        3
    }

    fn begin(&mut self, world: &mut World, rng: &mut ChaCha8Rng) {
        self.sample(world, rng);
        self.meter.begin_episode();
    }

    fn step(&mut self, world: &World, rng: &mut ChaCha8Rng) -> TaskStep {
        let hand = pos(&world.body_states()[world.model.body_of(BodyRole::RightHand)]);
        let reward = self.reward_at(hand);
        let distance = (hand - self.target).length();
        self.meter.record_reach(
            distance <= self.cfg.success_radius,
            self.target.z,
            distance,
            hand.z,
        );
        if self.meter.segment_step() >= self.segment_length {
            self.meter.next_target();
            self.sample(world, rng);
        }
        TaskStep {
            reward,
            terminate: false,
        }
    }

    fn observe(&self, world: &World, out: &mut [f32]) {
        let root = &world.body_states()[PELVIS];
        let d = to_heading(heading_of(rot(root)), self.target - pos(root));
        out[..3].copy_from_slice(&d.to_array());
    }

    fn success(&self) -> bool {
        self.meter.episode_ok()
    }

    fn end_episode(&mut self) -> Vec<Segment> {
        self.meter.end_episode()
    }

    fn prompt(&self, _world: &World) -> Option<Prompt> {
        let left = self
            .cfg
            .grace_steps
            .saturating_sub(self.meter.segment_step());
        let steps = left
            .saturating_sub(self.cfg.prompt_margin_steps)
            .max(self.cfg.prompt_min_steps);
        Some(Prompt {
            targets: vec![PromptTarget {
                time_offset: steps as f32 * CONTROL_DT,
                body: BodyRole::RightHand,
                position: Some(self.target.to_array()),
                rotation: None,
                root_heading: None,
                root_velocity: None,
            }],
            text: None,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::tasks::test_util::world_for;

    #[test]
    fn reward_and_success_on_constructed_targets() {
        let mut task = Reach::new(ReachConfig::default());
        let (world, mut rng) = world_for(&mut task);
        let hand = pos(&world.body_states()[world.model.body_of(BodyRole::RightHand)]);
        task.set_target(hand.to_array());
        assert!((task.reward_at(hand) - 1.0).abs() < 1e-6);
        // 0.5 m away: exp(-4 * 0.25) = exp(-1).
        let r = task.reward_at(hand + Vec3::new(0.0, 0.0, 0.5));
        assert!((r - (-1f32).exp()).abs() < 1e-6);
        // The target sits on the hand: success survives the grace period.
        task.segment_length = 1000;
        for _ in 0..100 {
            let s = task.step(&world, &mut rng);
            assert!((s.reward - 1.0).abs() < 1e-5);
        }
        assert!(task.success());
        // A target 0.3 m off fails once the grace period is over.
        task.set_target((hand + Vec3::new(0.3, 0.0, 0.0)).to_array());
        task.step(&world, &mut rng);
        assert!(!task.success());
    }

    #[test]
    fn observation_and_sampling() {
        let mut task = Reach::new(ReachConfig::default());
        let (world, mut rng) = world_for(&mut task);
        let root = pos(&world.body_states()[PELVIS]);
        for _ in 0..50 {
            task.sample(&world, &mut rng);
            let t = Vec3::from_array(task.target());
            assert!((t.x - root.x).abs() <= 0.75 && (t.y - root.y).abs() <= 0.75);
            assert!((0.05..1.6).contains(&t.z));
            assert!((90..=119).contains(&task.segment_length));
        }
        let mut o = [0.0; 3];
        task.observe(&world, &mut o);
        let d = Vec3::from_array(task.target()) - root;
        assert!((Vec3::from_array(o).length() - d.length()).abs() < 1e-4);
        assert!((o[2] - d.z).abs() < 1e-5);
        let p = task.prompt(&world).unwrap();
        assert_eq!(p.targets[0].body, BodyRole::RightHand);
    }
}
