//! A procedural reference gait: the style help of the pretraining expert.
//!
//! No motion capture is used anywhere in the project, so the expert's sense of "walking" comes
//! from this authored cycle: hips swing fore and aft in antiphase, each knee bends while its leg
//! swings forward, the ankles keep the feet near level, and the arms swing against the legs.
//! The expert adds the cycle's joint angles to its own output (a feed-forward reference it
//! learns a residual on) and is rewarded for keeping its legs near it (see
//! [`super::tasks::Goals`]). Amplitudes grow with the walking speed and vanish when standing.
//!
//! Joint axes (docs/SIMULATOR.md, rest pose: x forward, y left, z up, arms out to the sides): a
//! negative rotation about y flexes a hip (leg forward), a positive one flexes a knee (shank
//! back) and plantar-flexes an ankle (toes down); about z a negative rotation swings the left
//! arm forward and a positive one the right arm.

use std::f32::consts::{PI, TAU};

/// Degrees of freedom of the SMPL humanoid the cycle is written for (23 joints x 3).
pub const ACTION_SIZE: usize = 69;

/// Action index of each degree of freedom: body `b` (1..=23), hinge axis `a` (0 = x, 1 = y, 2 = z).
const fn dof(body: usize, axis: usize) -> usize {
    (body - 1) * 3 + axis
}

const L_HIP: usize = 1;
const L_KNEE: usize = 2;
const L_ANKLE: usize = 3;
const R_HIP: usize = 5;
const R_KNEE: usize = 6;
const R_ANKLE: usize = 7;
const L_SHOULDER: usize = 15;
const R_SHOULDER: usize = 20;

/// Indices of the leg pitch angles the tracking reward compares: hip, knee, ankle (left, right).
pub const LEG_PITCH_DOFS: [usize; 6] = [
    dof(L_HIP, 1),
    dof(L_KNEE, 1),
    dof(L_ANKLE, 1),
    dof(R_HIP, 1),
    dof(R_KNEE, 1),
    dof(R_ANKLE, 1),
];

/// Numbers of the reference cycle (angles in radians at full amplitude).
#[derive(Clone, Debug, PartialEq)]
pub struct GaitConfig {
    /// Hip flexion amplitude (fore and aft swing).
    pub hip: f32,
    /// Peak extra knee flexion during the swing.
    pub knee: f32,
    /// Knee flexion kept during stance.
    pub stance_knee: f32,
    /// Share of the hip and knee pitch the ankle cancels (1 keeps the sole parallel to the pelvis).
    pub ankle_level: f32,
    /// Shoulder swing amplitude.
    pub shoulder: f32,
    /// Gait cycles per second: `cadence[0] + cadence[1] * speed`.
    pub cadence: [f32; 2],
    /// Speed (m/s) at which the amplitudes reach 1; they scale linearly below it.
    pub full_speed: f32,
    /// Largest amplitude scale (reached at `max_scale * full_speed`).
    pub max_scale: f32,
    /// Time constant (s) with which the gait's speed follows the goal's, so that a walk starts
    /// and ends with a growing or fading amplitude instead of a jump.
    pub onset_seconds: f32,
    /// Below this gait speed (m/s) the gait is at rest: its phase returns to 0 (the left leg
    /// swings first), so that every walk starts the same way, which a student that does not
    /// observe the phase can learn.
    pub rest_speed: f32,
}

impl Default for GaitConfig {
    fn default() -> Self {
        GaitConfig {
            hip: 0.4,
            knee: 0.8,
            stance_knee: 0.05,
            ankle_level: 0.7,
            shoulder: 0.3,
            cadence: [0.7, 0.35],
            full_speed: 1.5,
            max_scale: 1.3,
            onset_seconds: 0.25,
            rest_speed: 0.05,
        }
    }
}

impl GaitConfig {
    /// Gait cycles per second at `speed` (m/s).
    pub fn frequency(&self, speed: f32) -> f32 {
        self.cadence[0] + self.cadence[1] * speed
    }

    /// The gait speed after `dt` seconds of following the goal speed `target`.
    pub fn follow(&self, speed: f32, target: f32, dt: f32) -> f32 {
        speed + (target - speed) * (1.0 - (-dt / self.onset_seconds).exp())
    }

    /// One control step of the gait state `(phase, speed)` towards the goal speed `target`: the
    /// speed follows, the phase advances at the cadence, and a gait at rest returns to phase 0.
    pub fn step(&self, phase: f32, speed: f32, target: f32, dt: f32) -> (f32, f32) {
        let speed = self.follow(speed, target, dt);
        if speed < self.rest_speed {
            (0.0, speed)
        } else {
            (self.advance(phase, speed, dt), speed)
        }
    }

    /// The phase after `dt` seconds at `speed`, wrapped to [0, 2 pi).
    pub fn advance(&self, phase: f32, speed: f32, dt: f32) -> f32 {
        (phase + TAU * self.frequency(speed) * dt).rem_euclid(TAU)
    }

    /// Writes the reference in action units (PD target angle / pi, docs/C_API.md) for the
    /// left leg's `phase` and the walking `speed` into `out` (69 values; every degree of
    /// freedom the cycle does not move is 0, the rest pose; [`ACTION_SIZE`] values). At speed 0
    /// the reference is the rest pose.
    pub fn reference_action(&self, phase: f32, speed: f32, out: &mut [f32]) {
        out.fill(0.0);
        let scale = (speed / self.full_speed).clamp(0.0, self.max_scale);
        if scale == 0.0 {
            return;
        }
        let leg = |out: &mut [f32], hip: usize, knee: usize, ankle: usize, phase: f32| {
            let hip_pitch = -self.hip * scale * phase.sin();
            let knee_pitch = scale * (self.stance_knee + self.knee * phase.cos().max(0.0));
            out[dof(hip, 1)] = hip_pitch / PI;
            out[dof(knee, 1)] = knee_pitch / PI;
            out[dof(ankle, 1)] = -self.ankle_level * (hip_pitch + knee_pitch) / PI;
        };
        leg(out, L_HIP, L_KNEE, L_ANKLE, phase);
        leg(out, R_HIP, R_KNEE, R_ANKLE, phase + PI);
        // Each arm swings forward with the opposite leg.
        let arm = self.shoulder * scale * phase.sin() / PI;
        out[dof(L_SHOULDER, 2)] = arm;
        out[dof(R_SHOULDER, 2)] = arm;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn reference(phase: f32, speed: f32) -> Vec<f32> {
        let mut out = vec![1.0; 69];
        GaitConfig::default().reference_action(phase, speed, &mut out);
        out
    }

    #[test]
    fn standing_is_the_rest_pose_and_amplitude_grows_with_speed() {
        assert!(reference(1.0, 0.0).iter().all(|v| *v == 0.0));
        let hip = |speed| reference(PI / 2.0, speed)[dof(L_HIP, 1)];
        assert!(
            hip(0.5) < 0.0 && hip(1.5) < hip(0.5),
            "{} {}",
            hip(0.5),
            hip(1.5)
        );
        // Capped above max_scale * full_speed.
        assert_eq!(hip(10.0), hip(1.3 * 1.5));
    }

    #[test]
    fn the_legs_move_in_antiphase_and_the_knee_bends_in_the_swing() {
        let g = reference(PI / 2.0, 1.5);
        // Left leg forward (hip flexed), right leg back by the same angle.
        assert!(g[dof(L_HIP, 1)] < 0.0);
        assert!((g[dof(L_HIP, 1)] + g[dof(R_HIP, 1)]).abs() < 1e-6);
        // Half a cycle later the legs have swapped.
        let h = reference(PI / 2.0 + PI, 1.5);
        assert!((g[dof(L_HIP, 1)] - h[dof(R_HIP, 1)]).abs() < 1e-6);
        // Phase 0: the left leg swings forward through the vertical with its knee most bent;
        // the right leg is in stance with only the stance flexion.
        let s = reference(0.0, 1.5);
        assert!((s[dof(L_KNEE, 1)] * PI - 0.85).abs() < 1e-5);
        assert!((s[dof(R_KNEE, 1)] * PI - 0.05).abs() < 1e-5);
        // Arms swing with the opposite leg: left arm forward (negative z) when the right leg is.
        let r = reference(-PI / 2.0, 1.5);
        assert!(r[dof(R_HIP, 1)] < 0.0 && r[dof(L_SHOULDER, 2)] < 0.0);
        // Only hips, knees, ankles (pitch) and shoulders (swing) move.
        assert_eq!(g.iter().filter(|v| **v != 0.0).count(), 8);
    }

    #[test]
    fn a_walk_starts_at_phase_zero_with_a_growing_amplitude_and_fades_back_to_rest() {
        let c = GaitConfig::default();
        let dt = 1.0 / 30.0;
        let (mut phase, mut speed) = (0.0, 0.0);
        let mut speeds = Vec::new();
        for _ in 0..30 {
            (phase, speed) = c.step(phase, speed, 1.5, dt);
            speeds.push(speed);
        }
        assert!(speeds.windows(2).all(|w| w[1] > w[0]), "{speeds:?}");
        // After n steps, 1 - exp(-n dt / tau) of the way.
        for (n, s) in speeds.iter().enumerate().take(10) {
            let want = 1.5 * (1.0 - (-((n + 1) as f32) * dt / c.onset_seconds).exp());
            assert!((s - want).abs() < 1e-4, "step {n}: {s} {want}");
        }
        assert!(phase > 0.0 && speed > 1.4);
        for _ in 0..60 {
            (phase, speed) = c.step(phase, speed, 0.0, dt);
        }
        assert_eq!(phase, 0.0);
        assert!(speed < c.rest_speed);
    }

    #[test]
    fn the_phase_advances_with_the_cadence_and_wraps() {
        let c = GaitConfig::default();
        let p = c.advance(0.0, 1.0, 0.1);
        assert!((p - TAU * 1.05 * 0.1).abs() < 1e-6);
        let q = c.advance(TAU - 0.01, 1.0, 0.1);
        assert!((0.0..TAU).contains(&q) && q < 1.0);
    }
}
