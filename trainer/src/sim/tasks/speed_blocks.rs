//! Direction's success rule (docs/TASKS.md) applied to a tracked clip: a block of
//! [`BLOCK_STEPS`] control steps (a Direction segment's measured steps) passes when the root's
//! speed along the block's direction stays within [`BLOCK_TOLERANCE`] of a constant target at
//! every step (the speed by finite differences, as Direction measures it). Against the
//! reference's mean speed it says whether a BFM that tracks a clip would pass Direction at that
//! speed; against the character's own mean speed, how much of the failure is the stride's speed
//! swing rather than the wrong speed.

use rapier3d::glamx::Vec2;

use super::CONTROL_DT;

/// Control steps per block: the measured steps of Direction's first segment (60 to 199).
pub const BLOCK_STEPS: usize = 140;

/// The largest speed error a step may have ([`super::speed_error`]: Direction's 20%, absolute
/// in m/s for a stop).
pub const BLOCK_TOLERANCE: f32 = 0.2;

/// Below this reference speed (m/s) a block has no direction and every step's ground speed
/// counts.
pub const STILL_SPEED: f32 = 1e-4;

/// Counts the blocks of an episode and those that passed.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct SpeedBlocks {
    /// Root ground positions (character, reference) since the open block started.
    points: Vec<(Vec2, Vec2)>,
    /// Blocks completed.
    pub blocks: usize,
    /// Of them, those whose every step kept the reference's mean speed within the tolerance.
    pub passed: usize,
    /// Of them, those whose every step kept the character's own mean speed within it.
    pub passed_own: usize,
}

impl SpeedBlocks {
    /// Forgets the episode's blocks and opens one at these root positions (character,
    /// reference).
    pub fn start(&mut self, character: Vec2, reference: Vec2) {
        *self = SpeedBlocks::default();
        self.points.push((character, reference));
    }

    /// The root positions after one more control step; closes a block every [`BLOCK_STEPS`].
    pub fn push(&mut self, character: Vec2, reference: Vec2) {
        self.points.push((character, reference));
        if self.points.len() <= BLOCK_STEPS {
            return;
        }
        let (first, last) = (self.points[0], self.points[BLOCK_STEPS]);
        let moved = last.1 - first.1;
        let seconds = BLOCK_STEPS as f32 * CONTROL_DT;
        let target = moved.length() / seconds;
        // A still reference has no direction; its speed rule is about any motion.
        let direction = moved.normalize_or_zero();
        let speeds: Vec<f32> = self
            .points
            .windows(2)
            .map(|w| {
                let step = w[1].0 - w[0].0;
                if target < STILL_SPEED {
                    step.length() / CONTROL_DT
                } else {
                    step.dot(direction) / CONTROL_DT
                }
            })
            .collect();
        let own = speeds.iter().sum::<f32>() / speeds.len() as f32;
        let holds = |v: f32| {
            speeds
                .iter()
                .all(|&s| super::speed_error(v, s).abs() <= BLOCK_TOLERANCE)
        };
        self.blocks += 1;
        self.passed += holds(target) as usize;
        self.passed_own += holds(own) as usize;
        self.points.clear();
        self.points.push(last);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A root speed swinging around the reference's steady 1.3 m/s: +-15% passes, +-25% does
    /// not, and a steady 1.6 m/s (23% fast) passes only against its own mean.
    #[test]
    fn a_block_passes_only_when_every_step_keeps_the_speed() {
        let run = |speed: &dyn Fn(usize) -> f32| {
            let mut b = SpeedBlocks::default();
            b.start(Vec2::ZERO, Vec2::ZERO);
            let (mut c, mut r) = (Vec2::ZERO, Vec2::ZERO);
            for k in 0..2 * BLOCK_STEPS + 10 {
                c += Vec2::new(speed(k) * CONTROL_DT, 0.0);
                r += Vec2::new(1.3 * CONTROL_DT, 0.0);
                b.push(c, r);
            }
            (b.blocks, b.passed, b.passed_own)
        };
        let swing = |a: f32| move |k: usize| 1.3 * (1.0 + a * (k as f32 * 0.2).sin());
        assert_eq!(run(&swing(0.15)), (2, 2, 2));
        assert_eq!(run(&swing(0.25)), (2, 0, 0));
        assert_eq!(run(&|_| 1.6), (2, 0, 2));
        // A still reference asks for any motion below 0.2 m/s.
        let mut b = SpeedBlocks::default();
        b.start(Vec2::ZERO, Vec2::ZERO);
        for k in 0..BLOCK_STEPS {
            b.push(Vec2::new(0.001 * k as f32, 0.0), Vec2::ZERO);
        }
        assert_eq!((b.blocks, b.passed), (1, 1));
    }
}
