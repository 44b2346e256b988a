//! Long Jump: run down a corridor and jump past a line.

use rand_chacha::ChaCha8Rng;
use rapier3d::glamx::Vec3;

use super::{heading_of, pos, rot, to_heading, Prompt, Task, TaskStep, CONTROL_DT, PELVIS};
use crate::sim::world::{SceneObject, World};

/// Long Jump's numbers (docs/TASKS.md).
#[derive(Clone, Debug, PartialEq)]
pub struct LongJumpConfig {
    /// x of the jump line (m).
    pub line_x: f32,
    /// x of the goal (m).
    pub goal_x: f32,
    /// Half width of the corridor (m).
    pub corridor_half_width: f32,
    /// Total contact force (the norm over every body's force components) that marks a landing
    /// while a foot is past the line (N); also the fall rule's threshold on the vector sum of
    /// the non-foot bodies' forces.
    pub landing_force: f32,
    /// Weight of v_x.
    pub velocity_weight: f32,
    /// Weight of root z past the line.
    pub height_weight: f32,
    /// Weight of the landing distance L.
    pub landing_weight: f32,
    /// L above which the jump is a success (m).
    pub success_distance: f32,
}

impl Default for LongJumpConfig {
    fn default() -> Self {
        LongJumpConfig {
            line_x: 20.0,
            goal_x: 30.0,
            corridor_half_width: 0.5,
            landing_force: 50.0,
            velocity_weight: 0.01,
            height_weight: 0.1,
            landing_weight: 30.0,
            success_distance: 1.5,
        }
    }
}

/// The Long Jump task.
#[derive(Clone, Debug)]
pub struct LongJump {
    /// Numbers.
    pub cfg: LongJumpConfig,
    y0: f32,
    prev_root: Vec3,
    prev_distance: f32,
    landing: Option<f32>,
    last_landing: Option<f32>,
    failed: bool,
}

impl LongJump {
    /// A Long Jump task with these numbers.
    pub fn new(cfg: LongJumpConfig) -> Self {
        LongJump {
            cfg,
            y0: 0.0,
            prev_root: Vec3::ZERO,
            prev_distance: 0.0,
            landing: None,
            last_landing: None,
            failed: false,
        }
    }

    fn goal(&self) -> Vec3 {
        Vec3::new(self.cfg.goal_x, self.y0, 0.0)
    }

    /// The landing distance L of the first landing, once landed.
    pub fn landing_distance(&self) -> Option<f32> {
        self.landing
    }

    /// The authors' fall rule for this task: the vector sum of the non-foot bodies' contact
    /// forces above the threshold, or a non-foot body below its fall height.
    fn fallen(&self, world: &World) -> bool {
        let m = &world.model;
        let sum: Vec3 = (0..m.num_bodies())
            .filter(|&i| !m.is_foot[i])
            .map(|i| world.contact_forces()[i])
            .sum();
        sum.length() > self.cfg.landing_force || world.a_body_is_low()
    }

    /// Reward of one step from its terms (`landing` = Some(L) at the landing step).
    pub fn reward_terms(
        &self,
        d_prev: f32,
        d: f32,
        v_x: f32,
        root_z: f32,
        past_line: bool,
        landing: Option<f32>,
    ) -> f32 {
        let mut r = (d_prev - d).clamp(0.0, 1.0) + self.cfg.velocity_weight * v_x;
        if past_line {
            r += self.cfg.height_weight * root_z;
        }
        if let Some(l) = landing {
            r += self.cfg.landing_weight * l;
        }
        r
    }
}

impl Task for LongJump {
    fn name(&self) -> &'static str {
        "Long Jump"
    }

    fn obs_size(&self) -> usize {
        4
    }

    fn scene(&self) -> Vec<SceneObject> {
        vec![SceneObject::Line { x: self.cfg.line_x }]
    }

    fn reset(&mut self, world: &mut World, _rng: &mut ChaCha8Rng) {
        world.reset([0.0, 0.0], 0.0);
        let root = pos(&world.body_states()[PELVIS]);
        self.y0 = root.y;
        self.prev_root = root;
        self.prev_distance = (self.goal() - root).truncate().length();
        self.landing = None;
        self.last_landing = None;
        self.failed = false;
    }

    fn begin(&mut self, world: &mut World, rng: &mut ChaCha8Rng) {
        self.reset(world, rng);
    }

    fn step(&mut self, world: &World, _rng: &mut ChaCha8Rng) -> TaskStep {
        let states = world.body_states();
        let root = pos(&states[PELVIS]);
        let v_x = (root.x - self.prev_root.x) / CONTROL_DT;
        self.prev_root = root;
        let d = (self.goal() - root).truncate().length();
        let d_prev = std::mem::replace(&mut self.prev_distance, d);
        let m = &world.model;
        let total_force = world
            .contact_forces()
            .iter()
            .map(|f| f.length_squared())
            .sum::<f32>()
            .sqrt();
        let foot_past =
            (0..states.len()).any(|i| m.is_foot[i] && states[i].position[0] > self.cfg.line_x);
        // A landing is any step with a foot past the line and ground contact (as the authors
        // test it, in the same step). The first ends the episode in training; with the early
        // rules off (the paper's evaluation) every later one overwrites the jump length.
        let mut landing = None;
        if foot_past && total_force > self.cfg.landing_force {
            let mean_x = states.iter().map(|s| s.position[0]).sum::<f32>() / states.len() as f32;
            landing = Some(mean_x - self.cfg.line_x);
            self.landing = self.landing.or(landing);
            self.last_landing = landing;
        }
        let reward = self.reward_terms(d_prev, d, v_x, root.z, foot_past, landing);
        // The fall rule skips the episode's first step, as the authors' does.
        if (root.y - self.y0).abs() > self.cfg.corridor_half_width
            || (world.control_steps() > 1 && self.fallen(world))
        {
            self.failed = true;
        }
        TaskStep {
            reward,
            terminate: self.failed || self.landing.is_some(),
        }
    }

    fn observe(&self, world: &World, out: &mut [f32]) {
        let root = &world.body_states()[PELVIS];
        let g = to_heading(heading_of(rot(root)), self.goal() - pos(root));
        out[0..3].copy_from_slice(&g.to_array());
        out[3] = self.cfg.line_x - root.position[0];
    }

    fn success(&self) -> bool {
        self.landing.is_some_and(|l| l > self.cfg.success_distance)
    }

    /// The authors' evaluation (no early end): the jump length of the last landing step.
    fn protocol_success(&self) -> bool {
        self.last_landing
            .is_some_and(|l| l > self.cfg.success_distance)
    }

    fn prompt(&self, _world: &World) -> Option<Prompt> {
        None
    }

    fn uses_standard_fall(&self) -> bool {
        false
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::tasks::test_util::{shift_character, world_for};
    use tasktokens_runtime::config::PoseInput;

    #[test]
    fn reward_terms_hand_computed() {
        let t = LongJump::new(LongJumpConfig::default());
        // 0.1 m closer at 3 m/s before the line: 0.1 + 0.03.
        assert!((t.reward_terms(10.0, 9.9, 3.0, 0.9, false, None) - 0.13).abs() < 1e-5);
        // Past the line, 1 m root height: + 0.1; progress clamped to 1.
        assert!((t.reward_terms(10.0, 8.0, 0.0, 1.0, true, None) - 1.1).abs() < 1e-5);
        // Landing 2 m past the line: + 60.
        assert!((t.reward_terms(5.0, 5.0, 0.0, 0.0, false, Some(2.0)) - 60.0).abs() < 1e-4);
    }

    #[test]
    fn starts_facing_x_and_ends_outside_the_corridor() {
        let mut task = LongJump::new(LongJumpConfig::default());
        let (mut world, mut rng) = world_for(&mut task);
        let mut o = [0.0; 4];
        task.observe(&world, &mut o);
        let root = pos(&world.body_states()[PELVIS]);
        assert!((o[0] - (30.0 - root.x)).abs() < 1e-3 && o[1].abs() < 1e-3);
        assert!((o[3] - (20.0 - root.x)).abs() < 1e-4);
        assert!(task.prompt(&world).is_none());
        assert_eq!(task.obs_size() + PoseInput::default().size(), 10);
        // A forward move of 0.1 m: reward 0.1 + 0.01 * 3.
        shift_character(&mut world, [0.1, 0.0, 0.0], [0.0; 3]);
        let s = task.step(&world, &mut rng);
        assert!((s.reward - 0.13).abs() < 2e-3, "{s:?}");
        assert!(!s.terminate);
        shift_character(&mut world, [0.0, 0.6, 0.0], [0.0; 3]);
        assert!(task.step(&world, &mut rng).terminate);
        assert!(!task.success());
    }
}
