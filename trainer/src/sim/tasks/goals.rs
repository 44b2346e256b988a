//! Goals: the pretraining task of our own BFM (MaskedMimic's goal following at CPU scale).
//!
//! Every few seconds a new goal is drawn: either *stand* (zero velocity, keep the current
//! heading) or *walk* at a velocity (direction and speed) while facing a heading, which is the
//! walking direction half of the time. The expert sees the goal as a task observation; the
//! distilled BFM sees it only as a joint-conditioning prompt of future Pelvis and Head poses in
//! the layout the downstream tasks' prompts use (Direction, Steering). Standing goals give no
//! prompt at all, so that the distilled model learns "empty prompt = stand still".
//!
//! With a reference gait ([`GoalsConfig::gait`], `goals_gait`) the task also keeps a gait phase
//! that advances at the goal speed's cadence (the gait's speed follows the goal's with a short
//! time constant, and a gait at rest returns to phase 0): the expert observes it (sin, cos), gets the
//! cycle's joint angles as a reference action to add to its own ([`Task::reference_action`]),
//! and is rewarded for keeping its leg pitch angles near the cycle's.

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rapier3d::glamx::{Vec2, Vec3};

use super::direction::DirectionTarget;
use super::{
    dir2, heading_of, pos, rot, wrap, yaw_quat, Prompt, PromptTarget, Task, TaskStep, CONTROL_DT,
    PELVIS,
};
use crate::sim::character::BodyRole;
use crate::sim::gait::{GaitConfig, ACTION_SIZE, LEG_PITCH_DOFS};
use crate::sim::world::World;

/// The Goals task's numbers (ours: docs/TASKS.md has no pretraining task).
#[derive(Clone, Debug, PartialEq)]
pub struct GoalsConfig {
    /// Shortest and longest goal segment (control steps).
    pub segment_steps: [usize; 2],
    /// Probability that a goal is "stand still".
    pub stand_probability: f32,
    /// Speed range of walking goals (m/s).
    pub speed_range: [f32; 2],
    /// Probability that a walking goal faces its walking direction (else a uniform heading).
    pub face_walk_probability: f32,
    /// Reward weight of velocity tracking.
    pub velocity_weight: f32,
    /// Scale of the velocity error: `exp(-scale |v - v*|^2)`.
    pub velocity_scale: f32,
    /// Reward weight of facing: `max(0, cos(heading error))`.
    pub facing_weight: f32,
    /// Reward weight of pelvis height: `exp(-scale (h - h*)^2)`.
    pub height_weight: f32,
    /// Scale of the pelvis height error.
    pub height_scale: f32,
    /// Target pelvis height (m), also the prompt's pelvis height.
    pub pelvis_height: f32,
    /// Head height of the prompt's far pose (m).
    pub head_height: f32,
    /// Steps at the start of each segment in which errors are not counted for success.
    pub grace_steps: usize,
    /// Largest velocity error (m/s) that still counts as success.
    pub max_velocity_error: f32,
    /// Largest facing error (rad) that still counts as success.
    pub max_facing_error: f32,
    /// Control-step offsets of the near Pelvis prompt poses (first and last, inclusive).
    pub prompt_near_steps: [usize; 2],
    /// Time offset of the far Pelvis + Head prompt pose (s).
    pub prompt_far_seconds: f32,
    /// The reference gait, if any (observation +2, a reference action, a tracking reward).
    pub gait: Option<GaitConfig>,
    /// Reward weight of tracking the gait's leg pitch angles: `exp(-scale mean(dq^2))`.
    pub gait_weight: f32,
    /// Scale of the gait tracking error (rad^-2).
    pub gait_scale: f32,
    /// Reward weight of progress along a walking goal: `clamp(v . dir / speed, 0, 1)`. The
    /// velocity term's kernel is nearly flat far from the goal velocity (a character standing
    /// still under a 1.3-1.5 m/s goal gets a slope of a tenth to a fifth of its weight per m/s),
    /// this one is not.
    pub progress_weight: f32,
}

impl GoalsConfig {
    /// The Goals numbers with the default reference gait.
    pub fn with_gait() -> Self {
        GoalsConfig {
            gait: Some(GaitConfig::default()),
            progress_weight: 0.3,
            ..GoalsConfig::default()
        }
    }
}

impl Default for GoalsConfig {
    fn default() -> Self {
        GoalsConfig {
            segment_steps: [90, 240],
            stand_probability: 0.3,
            speed_range: [0.5, 2.0],
            face_walk_probability: 0.5,
            velocity_weight: 0.6,
            velocity_scale: 2.0,
            facing_weight: 0.25,
            height_weight: 0.15,
            height_scale: 40.0,
            pelvis_height: 0.88,
            head_height: 1.5,
            grace_steps: 60,
            max_velocity_error: 0.3,
            max_facing_error: std::f32::consts::FRAC_PI_4,
            prompt_near_steps: [4, 10],
            prompt_far_seconds: 1.0,
            gait: None,
            gait_weight: 0.2,
            gait_scale: 5.0,
            progress_weight: 0.0,
        }
    }
}

/// The Goals task.
#[derive(Clone, Debug)]
pub struct Goals {
    /// Numbers.
    pub cfg: GoalsConfig,
    target: DirectionTarget,
    facing: f32,
    standing: bool,
    segment_end: usize,
    success: bool,
    /// Gait phase of the left leg (rad), advanced only with a gait.
    phase: f32,
    /// Gait speed (m/s): the goal speed, followed with the gait's onset time constant.
    gait_speed: f32,
    /// The gait's reference action at `phase` (empty without a gait).
    reference: Vec<f32>,
}

impl Goals {
    /// A Goals task with these numbers.
    pub fn new(cfg: GoalsConfig) -> Self {
        let reference = if cfg.gait.is_some() {
            vec![0.0; ACTION_SIZE]
        } else {
            Vec::new()
        };
        Goals {
            cfg,
            phase: 0.0,
            gait_speed: 0.0,
            reference,
            target: DirectionTarget::default(),
            facing: 0.0,
            standing: true,
            segment_end: 0,
            success: true,
        }
    }

    /// Sets the goal: walk at `speed` (m/s; 0 stands) towards world angle `angle`, facing
    /// world heading `facing` (rad).
    pub fn set_goal(&mut self, angle: f32, speed: f32, facing: f32) {
        self.target.angle = angle;
        self.target.speed = speed;
        self.facing = facing;
        self.standing = speed == 0.0;
    }

    /// The gait phase (rad; 0 without a gait).
    pub fn phase(&self) -> f32 {
        self.phase
    }

    /// Recomputes the reference action for the current phase and gait speed.
    fn update_reference(&mut self) {
        if let Some(g) = &self.cfg.gait {
            g.reference_action(self.phase, self.gait_speed, &mut self.reference);
        }
    }

    /// Gait tracking reward of the current leg pitch angles (`joint_angles`: all of them, rad).
    pub fn gait_reward(&self, joint_angles: &[f32]) -> f32 {
        let mse = LEG_PITCH_DOFS
            .iter()
            .map(|&k| {
                let d = joint_angles[k] - self.reference[k] * std::f32::consts::PI;
                d * d
            })
            .sum::<f32>()
            / LEG_PITCH_DOFS.len() as f32;
        self.cfg.gait_weight * (-self.cfg.gait_scale * mse).exp()
    }

    /// Whether the current goal is "stand still".
    pub fn is_standing(&self) -> bool {
        self.standing
    }

    /// Target root xy velocity of the current goal (m/s).
    pub fn target_velocity(&self) -> Vec2 {
        dir2(self.target.angle) * self.target.speed
    }

    /// Reward, velocity error (m/s) and facing error (rad) for a root velocity, heading and
    /// pelvis height.
    pub fn terms(&self, velocity: Vec2, heading: f32, pelvis_height: f32) -> (f32, f32, f32) {
        let c = &self.cfg;
        let dv = (velocity - self.target_velocity()).length();
        let facing = dir2(self.facing).dot(dir2(heading));
        let dh = pelvis_height - c.pelvis_height;
        let progress = if self.target.speed > 0.0 {
            (velocity.dot(dir2(self.target.angle)) / self.target.speed).clamp(0.0, 1.0)
        } else {
            0.0
        };
        let reward = c.velocity_weight * (-c.velocity_scale * dv * dv).exp()
            + c.progress_weight * progress
            + c.facing_weight * facing.max(0.0)
            + c.height_weight * (-c.height_scale * dh * dh).exp();
        (reward, dv, facing.clamp(-1.0, 1.0).acos())
    }

    fn sample(&mut self, world: &World, rng: &mut ChaCha8Rng) {
        let c = self.cfg.clone();
        let pi = std::f32::consts::PI;
        let heading = heading_of(rot(&world.body_states()[PELVIS]));
        if rng.random::<f32>() < c.stand_probability {
            self.set_goal(heading, 0.0, heading);
        } else {
            let angle = rng.random_range(-pi..pi);
            let speed = rng.random_range(c.speed_range[0]..c.speed_range[1]);
            let facing = if rng.random::<f32>() < c.face_walk_probability {
                angle
            } else {
                rng.random_range(-pi..pi)
            };
            self.set_goal(angle, speed, wrap(facing));
        }
        let [lo, hi] = c.segment_steps;
        self.segment_end = self.target.step + rng.random_range(lo..=hi.max(lo));
        self.target.segment_step = 0;
    }
}

impl Task for Goals {
    fn name(&self) -> &'static str {
        "Goals"
    }

    fn obs_size(&self) -> usize {
        if self.cfg.gait.is_some() {
            7
        } else {
            5
        }
    }

    fn begin(&mut self, world: &mut World, rng: &mut ChaCha8Rng) {
        self.target = DirectionTarget {
            prev_root: pos(&world.body_states()[PELVIS]).truncate(),
            ..Default::default()
        };
        self.sample(world, rng);
        self.success = true;
        // The character starts standing: the gait at rest.
        self.phase = 0.0;
        self.gait_speed = 0.0;
        self.update_reference();
    }

    fn step(&mut self, world: &World, rng: &mut ChaCha8Rng) -> TaskStep {
        let v = self.target.velocity(world);
        let pelvis = &world.body_states()[PELVIS];
        let heading = heading_of(rot(pelvis));
        let (mut reward, dv, facing_error) = self.terms(v, heading, pelvis.position[2]);
        if self.cfg.gait.is_some() {
            reward += self.gait_reward(&world.joint_angles());
        }
        if self.target.segment_step >= self.cfg.grace_steps
            && (dv > self.cfg.max_velocity_error || facing_error > self.cfg.max_facing_error)
        {
            self.success = false;
        }
        self.target.step += 1;
        self.target.segment_step += 1;
        if self.target.step >= self.segment_end {
            self.sample(world, rng);
        }
        if let Some(g) = &self.cfg.gait {
            (self.phase, self.gait_speed) =
                g.step(self.phase, self.gait_speed, self.target.speed, CONTROL_DT);
            self.update_reference();
        }
        TaskStep {
            reward,
            terminate: false,
        }
    }

    /// Walking direction in the heading frame (2), speed, facing in the heading frame (2): the
    /// layout of Steering's observation; with a gait, then sin and cos of its phase.
    fn observe(&self, world: &World, out: &mut [f32]) {
        self.target
            .observe_facing(world, self.facing, &mut out[..5]);
        if self.cfg.gait.is_some() {
            out[5] = self.phase.sin();
            out[6] = self.phase.cos();
        }
    }

    /// The goal velocity (zero for standing goals).
    fn assist_velocity(&self) -> Option<[f32; 2]> {
        Some(self.target_velocity().to_array())
    }

    fn reference_action(&self) -> Option<&[f32]> {
        self.cfg.gait.as_ref().map(|_| self.reference.as_slice())
    }

    fn success(&self) -> bool {
        self.success
    }

    /// Walking goals: Pelvis poses at the near steps and a Pelvis + Head pose at the far time,
    /// all with the root heading and velocity. Standing goals: no prompt.
    fn prompt(&self, world: &World) -> Option<Prompt> {
        if self.standing {
            return None;
        }
        let c = &self.cfg;
        let root = pos(&world.body_states()[PELVIS]).truncate();
        let v = self.target_velocity();
        let q = yaw_quat(self.facing);
        let pose = |t: f32, body: BodyRole, height: f32| {
            let xy = root + v * t;
            PromptTarget {
                time_offset: t,
                body,
                position: Some(Vec3::new(xy.x, xy.y, height).to_array()),
                rotation: Some(q),
                root_heading: Some(self.facing),
                root_velocity: Some(v.to_array()),
            }
        };
        let mut targets: Vec<PromptTarget> = (c.prompt_near_steps[0]..=c.prompt_near_steps[1])
            .map(|s| pose(s as f32 * CONTROL_DT, BodyRole::Root, c.pelvis_height))
            .collect();
        targets.push(pose(c.prompt_far_seconds, BodyRole::Root, c.pelvis_height));
        targets.push(pose(c.prompt_far_seconds, BodyRole::Head, c.head_height));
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

    #[test]
    fn reward_terms_by_hand() {
        let mut g = Goals::new(GoalsConfig::default());
        g.set_goal(0.0, 1.0, std::f32::consts::FRAC_PI_2);
        // On velocity, facing the goal, at the target height: 0.6 + 0.25 + 0.15.
        let (r, dv, f) = g.terms(Vec2::new(1.0, 0.0), std::f32::consts::FRAC_PI_2, 0.88);
        assert!(
            (r - 1.0).abs() < 1e-5 && dv < 1e-6 && f < 1e-3,
            "{r} {dv} {f}"
        );
        // Standing still, facing 90 deg off, 0.1 m low: 0.6 e^-2 + 0 + 0.15 e^-0.4.
        let (r, dv, _) = g.terms(Vec2::ZERO, 0.0, 0.78);
        let want = 0.6 * (-2f32).exp() + 0.15 * (-0.4f32).exp();
        assert!(
            (r - want).abs() < 1e-5 && (dv - 1.0).abs() < 1e-6,
            "{r} {want}"
        );
        // With the gait variant's progress term: half the goal speed along the goal direction
        // earns half its weight, moving backwards nothing, standing goals nothing.
        let mut p = Goals::new(GoalsConfig::with_gait());
        p.set_goal(0.0, 1.0, 0.0);
        let base = |g: &Goals, v: Vec2| {
            let c = GoalsConfig {
                progress_weight: 0.0,
                ..g.cfg.clone()
            };
            let mut plain = g.clone();
            plain.cfg = c;
            plain.terms(v, 0.0, 0.88).0
        };
        for (v, share) in [(0.5, 0.5), (-0.5, 0.0), (3.0, 1.0)] {
            let v = Vec2::new(v, 0.0);
            let extra = p.terms(v, 0.0, 0.88).0 - base(&p, v);
            assert!((extra - 0.3 * share).abs() < 1e-5, "{v} {extra}");
        }
        p.set_goal(0.0, 0.0, 0.0);
        let v = Vec2::new(0.5, 0.0);
        assert!((p.terms(v, 0.0, 0.88).0 - base(&p, v)).abs() < 1e-6);
    }

    #[test]
    fn standing_goals_have_no_prompt_and_walking_goals_a_steering_like_one() {
        let mut g = Goals::new(GoalsConfig::default());
        let (mut world, mut rng) = world_for(&mut g);
        let h = heading_of(rot(&world.body_states()[PELVIS]));
        g.set_goal(h, 0.0, h);
        assert!(g.is_standing() && g.prompt(&world).is_none());
        g.set_goal(0.5, 1.5, 0.5);
        let p = g.prompt(&world).expect("walking goals have a prompt");
        // 7 near Pelvis poses, a far Pelvis and a far Head pose.
        assert_eq!(p.targets.len(), 9);
        let far = &p.targets[8];
        assert_eq!((far.body, far.time_offset), (BodyRole::Head, 1.0));
        let root = pos(&world.body_states()[PELVIS]);
        let want = root.truncate() + dir2(0.5) * 1.5;
        let got = far.position.unwrap();
        assert!((got[0] - want.x).abs() < 1e-5 && (got[1] - want.y).abs() < 1e-5);
        // Segments end and are redrawn within the configured bounds.
        let mut changes = 0;
        let mut last = (g.target.angle, g.target.speed);
        for _ in 0..600 {
            world.step_control(&vec![0.0; world.model.num_dofs()]);
            g.step(&world, &mut rng);
            if (g.target.angle, g.target.speed) != last {
                changes += 1;
                last = (g.target.angle, g.target.speed);
            }
        }
        assert!(
            (2..=7).contains(&changes),
            "{changes} goal changes in 600 steps"
        );
    }

    #[test]
    fn the_gait_variant_observes_its_phase_and_authors_a_reference_it_rewards() {
        let mut plain = Goals::new(GoalsConfig::default());
        assert_eq!(plain.obs_size(), 5);
        assert!(plain.reference_action().is_none());
        let (_, _) = world_for(&mut plain);

        let mut g = Goals::new(GoalsConfig::with_gait());
        let (mut world, mut rng) = world_for(&mut g);
        assert_eq!(g.obs_size(), 7);
        g.set_goal(0.0, 1.5, 0.0);
        let gait = GaitConfig::default();
        let mut want = vec![0.0; 69];
        let (mut phase, mut speed) = (0.0, 0.0);
        for _ in 0..20 {
            world.step_control(g.reference_action().unwrap());
            g.step(&world, &mut rng);
            // The gait state steps towards the goal speed (no segment change within 20 steps).
            (phase, speed) = gait.step(phase, speed, 1.5, CONTROL_DT);
            assert!((g.phase() - phase).abs() < 1e-5, "{} {phase}", g.phase());
        }
        assert!(g.phase() > 0.0);
        gait.reference_action(phase, speed, &mut want);
        assert_eq!(g.reference_action().unwrap(), want.as_slice());
        let mut obs = vec![0.0; 7];
        g.observe(&world, &mut obs);
        assert!((obs[5] - g.phase().sin()).abs() < 1e-6 && (obs[6] - g.phase().cos()).abs() < 1e-6);
        // Tracking reward: full weight on the reference, less off it.
        let on: Vec<f32> = want.iter().map(|a| a * std::f32::consts::PI).collect();
        assert!((g.gait_reward(&on) - g.cfg.gait_weight).abs() < 1e-6);
        let mut off = on.clone();
        off[LEG_PITCH_DOFS[1]] += 0.5;
        let r = g.gait_reward(&off);
        let expect = g.cfg.gait_weight * (-g.cfg.gait_scale * 0.25 / 6.0).exp();
        assert!((r - expect).abs() < 1e-6, "{r} {expect}");
    }
}
