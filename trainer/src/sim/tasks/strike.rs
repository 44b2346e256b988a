//! Strike: walk to a standing box and knock it over.

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rapier3d::glamx::{Vec2, Vec3};

use super::{
    dir2, heading_of, pos, rot, tan_norm, to_heading, yaw_quat, Prompt, PromptTarget, Task,
    TaskStep, CONTROL_DT, PELVIS,
};
use crate::sim::character::BodyRole;
use crate::sim::world::{SceneObject, World};

/// Strike's numbers (docs/TASKS.md).
#[derive(Clone, Debug, PartialEq)]
pub struct StrikeConfig {
    /// Box size (m).
    pub box_size: [f32; 3],
    /// Box density (kg/m^3).
    pub box_density: f32,
    /// Smallest spawn distance (m).
    pub min_distance: f32,
    /// Largest spawn distance: near with probability `near_probability`, else far (m).
    pub max_distance: [f32; 2],
    /// Probability of the near largest distance.
    pub near_probability: f32,
    /// Weight of the toppling term.
    pub topple_weight: f32,
    /// Weight of the approach term.
    pub approach_weight: f32,
    /// Approach speed (m/s) in the approach term and the prompt.
    pub approach_speed: f32,
    /// up_z below which the box counts as toppled.
    pub toppled_up_z: f32,
    /// Bodies allowed to be in contact while the box is touched (besides the feet).
    pub allowed_bodies: Vec<usize>,
    /// Contact force (N, largest component) above which another body's contact is forbidden
    /// (the authors' `contact_force_threshold`: 1).
    pub forbidden_force: f32,
    /// The prompt is given only this far away or more (m).
    pub prompt_min_distance: f32,
    /// Text prompt near the box.
    pub text_prompt: &'static str,
}

impl Default for StrikeConfig {
    fn default() -> Self {
        StrikeConfig {
            box_size: [0.4, 0.4, 1.8],
            box_density: 30.0,
            min_distance: 0.5,
            max_distance: [1.5, 10.0],
            near_probability: 0.5,
            topple_weight: 0.6,
            approach_weight: 0.4,
            approach_speed: 1.0,
            toppled_up_z: 0.2,
            // R_Elbow, R_Wrist, R_Hand.
            allowed_bodies: vec![21, 22, 23],
            forbidden_force: 1.0,
            prompt_min_distance: 2.0,
            text_prompt: "a person performs a kick",
        }
    }
}

/// The Strike task.
#[derive(Clone, Debug)]
pub struct Strike {
    /// Numbers.
    pub cfg: StrikeConfig,
    prev_root: Vec2,
    toppled: bool,
    toppled_now: bool,
    failed: bool,
}

impl Strike {
    /// A Strike task with these numbers.
    pub fn new(cfg: StrikeConfig) -> Self {
        Strike {
            cfg,
            prev_root: Vec2::ZERO,
            toppled: false,
            toppled_now: false,
            failed: false,
        }
    }

    /// Reward for the box's up-axis z and the character's speed towards the box.
    pub fn reward_terms(&self, up_z: f32, v_toward: f32) -> f32 {
        if up_z < self.cfg.toppled_up_z {
            return 1.0;
        }
        let approach = if v_toward <= 0.0 {
            0.0
        } else {
            (-4.0 * (self.cfg.approach_speed - v_toward).max(0.0).powi(2)).exp()
        };
        self.cfg.topple_weight * (1.0 - up_z).max(0.0) + self.cfg.approach_weight * approach
    }

    fn box_pos(world: &World) -> Vec3 {
        pos(&world.object_state(0).body)
    }

    fn up_z(world: &World) -> f32 {
        (rot(&world.object_state(0).body) * Vec3::Z).z
    }
}

impl Task for Strike {
    fn name(&self) -> &'static str {
        "Strike"
    }

    fn obs_size(&self) -> usize {
        15
    }

    fn scene(&self) -> Vec<SceneObject> {
        let s = self.cfg.box_size;
        vec![SceneObject::Box {
            half_extents: [s[0] / 2.0, s[1] / 2.0, s[2] / 2.0],
            density: self.cfg.box_density,
        }]
    }

    fn begin(&mut self, world: &mut World, rng: &mut ChaCha8Rng) {
        let root = pos(&world.body_states()[PELVIS]).truncate();
        let d_max = if rng.random::<f32>() < self.cfg.near_probability {
            self.cfg.max_distance[0]
        } else {
            self.cfg.max_distance[1]
        };
        let dist = rng.random_range(self.cfg.min_distance..d_max);
        let angle = rng.random_range(-std::f32::consts::PI..std::f32::consts::PI);
        let yaw = rng.random_range(-std::f32::consts::PI..std::f32::consts::PI);
        let c = root + dir2(angle) * dist;
        world.place_object(0, [c.x, c.y, self.cfg.box_size[2] / 2.0], yaw);
        self.prev_root = root;
        self.toppled = false;
        self.toppled_now = false;
        self.failed = false;
    }

    fn step(&mut self, world: &World, _rng: &mut ChaCha8Rng) -> TaskStep {
        let root = pos(&world.body_states()[PELVIS]).truncate();
        let v = (root - self.prev_root) / CONTROL_DT;
        self.prev_root = root;
        let to_box = Self::box_pos(world).truncate() - root;
        let v_toward = if to_box.length() > 1e-6 {
            v.dot(to_box.normalize())
        } else {
            0.0
        };
        let up_z = Self::up_z(world);
        let reward = self.reward_terms(up_z, v_toward);
        self.toppled_now = up_z < self.cfg.toppled_up_z;
        self.toppled |= self.toppled_now;
        // Touching the box while a body other than the feet or the allowed ones is in contact
        // (with anything), toppled or not.
        let touched = world.object_state(0).touching_bodies != 0;
        let m = &world.model;
        let forbidden = world.contact_forces().iter().enumerate().any(|(i, f)| {
            !m.is_foot[i]
                && !self.cfg.allowed_bodies.contains(&i)
                && f.abs().max_element() > self.cfg.forbidden_force
        });
        if touched && forbidden {
            self.failed = true;
        }
        TaskStep {
            reward,
            terminate: self.failed,
        }
    }

    fn observe(&self, world: &World, out: &mut [f32]) {
        let root = &world.body_states()[PELVIS];
        let h = heading_of(rot(root));
        let b = &world.object_state(0).body;
        let mut rel = to_heading(h, pos(b) - pos(root));
        rel.z = b.position[2];
        out[0..3].copy_from_slice(&rel.to_array());
        let q = rapier3d::glamx::Quat::from_rotation_z(-h) * rot(b);
        out[3..9].copy_from_slice(&tan_norm(q));
        out[9..12].copy_from_slice(&to_heading(h, Vec3::from_array(b.linear_velocity)).to_array());
        out[12..15]
            .copy_from_slice(&to_heading(h, Vec3::from_array(b.angular_velocity)).to_array());
    }

    fn success(&self) -> bool {
        self.toppled
    }

    /// The authors' evaluation: the box is toppled at the episode's last step.
    fn protocol_success(&self) -> bool {
        self.toppled_now
    }

    fn prompt(&self, world: &World) -> Option<Prompt> {
        let root = pos(&world.body_states()[PELVIS]);
        let to_box = Self::box_pos(world).truncate() - root.truncate();
        let dist = to_box.length();
        if dist < self.cfg.prompt_min_distance {
            return Some(Prompt {
                targets: Vec::new(),
                text: Some(self.cfg.text_prompt),
            });
        }
        let yaw = to_box.y.atan2(to_box.x);
        let v = to_box / dist * self.cfg.approach_speed;
        let q = yaw_quat(yaw);
        let head_z = pos(&world.body_states()[world.model.body_of(BodyRole::Head)]).z;
        let mut targets = Vec::new();
        for s in [9usize, 10] {
            let t = s as f32 * CONTROL_DT;
            let xy = root.truncate() + v * t;
            for (body, z) in [(BodyRole::Root, root.z), (BodyRole::Head, head_z)] {
                targets.push(PromptTarget {
                    time_offset: t,
                    body,
                    position: Some([xy.x, xy.y, z]),
                    rotation: Some(q),
                    root_heading: Some(yaw),
                    root_velocity: Some(v.to_array()),
                });
            }
        }
        for body in [BodyRole::Root, BodyRole::Head] {
            targets.push(PromptTarget {
                time_offset: 1.0,
                body,
                position: None,
                rotation: Some(q),
                root_heading: None,
                root_velocity: None,
            });
        }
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
    fn reward_on_constructed_states() {
        let s = Strike::new(StrikeConfig::default());
        // Upright box, walking at 1 m/s towards it: 0 + 0.4.
        assert!((s.reward_terms(1.0, 1.0) - 0.4).abs() < 1e-6);
        // Upright, 0.5 m/s: 0.4 exp(-1).
        assert!((s.reward_terms(1.0, 0.5) - 0.4 * (-1f32).exp()).abs() < 1e-6);
        // Walking away: approach term 0; box half tilted (up_z 0.5): 0.3.
        assert!((s.reward_terms(0.5, -1.0) - 0.3).abs() < 1e-6);
        // Toppled: 1.
        assert_eq!(s.reward_terms(0.1, 0.0), 1.0);
    }

    #[test]
    fn box_is_placed_and_observed() {
        let mut task = Strike::new(StrikeConfig::default());
        let (world, mut rng) = world_for(&mut task);
        let b = world.object_state(0).body;
        let root = pos(&world.body_states()[PELVIS]);
        let d = (pos(&b) - root).truncate().length();
        assert!((0.5..10.0).contains(&d), "{d}");
        assert!((b.position[2] - 0.9).abs() < 1e-5);
        let mut o = [0.0; 15];
        task.observe(&world, &mut o);
        assert!((Vec2::new(o[0], o[1]).length() - d).abs() < 1e-4);
        assert!((o[2] - 0.9).abs() < 1e-5);
        // The box's z axis is up: the normal part of the 6-D is (0, 0, 1).
        assert!((o[8] - 1.0).abs() < 1e-5);
        let s = task.step(&world, &mut rng);
        assert!(!s.terminate && !task.success());
        assert_eq!(task.obs_size() + PoseInput::default().size(), 21);
    }
}
