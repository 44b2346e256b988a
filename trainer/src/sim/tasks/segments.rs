//! Target segments ("measurement periods"): the unit the authors' evaluation scores Direction,
//! Steering and Reach by (docs/TASKS.md).
//!
//! Each target a task sets opens a segment. Its first `grace` steps are not measured; every
//! later step is, and the segment passes only if none of its measured steps fails. When the
//! target is replaced, or the episode ends, the segment closes and is recorded if it had at
//! least `min_measured` measured steps (the authors' `reset_heading_task` and Reach's
//! `reset_task` record a period only past its grace: two measured steps for Direction and
//! Steering, one for Reach).

use serde::Serialize;

/// The speed a Direction or Steering segment asked for and the speed the character kept over
/// its measured steps: why a segment failed (off the speed on average, or in the band on
/// average with some steps outside it).
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct SegmentSpeed {
    /// The target speed (m/s).
    pub target: f32,
    /// Mean root speed along the target direction over the measured steps (m/s).
    pub mean: f32,
    /// Standard deviation of that speed over the measured steps (m/s): the stride's swing.
    pub std: f32,
    /// Steering: the angle between the facing target and the walking target (rad, 0 to pi;
    /// both are fixed within a segment). 0 asks for a forward walk, pi for a backward one.
    pub facing_offset: Option<f32>,
}

/// Where a Reach segment's target was and how the hand kept to it over the measured steps:
/// whether a segment failed because the hand never got there or got there and did not stay.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct SegmentReach {
    /// Height of the target above the ground (m).
    pub target_height: f32,
    /// Mean distance from the hand to the target (m).
    pub mean_distance: f32,
    /// Measured steps with the hand within the success radius.
    pub steps_within: usize,
    /// Mean height of the hand (m).
    pub mean_hand_height: f32,
}

/// The verdict on one closed target segment.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Segment {
    /// No measured step failed.
    pub passed: bool,
    /// Steps measured (after the grace period).
    pub measured_steps: usize,
    /// The episode's end closed it (it was the episode's last target), not a target change.
    pub last: bool,
    /// The paper's protocol scores it. Every recorded segment, except for Steering, where the
    /// authors' bookkeeping records only the segment open at the episode's end.
    pub scored: bool,
    /// Speed asked and kept (Direction and Steering), when the task records it.
    pub speed: Option<SegmentSpeed>,
    /// Target and hand (Reach), when the task records them.
    pub reach: Option<SegmentReach>,
}

/// Which recorded segments the paper's protocol scores.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Scoring {
    /// Every recorded segment (Direction, Reach).
    Every,
    /// Only the segment the episode's end closes (Steering, as the authors' code does).
    LastOnly,
}

/// Measures the segments of one episode.
#[derive(Clone, Debug, PartialEq)]
pub struct SegmentMeter {
    grace: usize,
    min_measured: usize,
    scoring: Scoring,
    step: usize,
    measured: usize,
    failed: bool,
    any_failed: bool,
    /// Target speed and the sums of the measured steps' speeds and their squares.
    speed: Option<(f32, f64, f64)>,
    /// Steering's facing target relative to the walking target, for [`SegmentSpeed`].
    facing_offset: Option<f32>,
    /// Target height and the measured steps' sums of hand distance, steps within the radius
    /// and hand height.
    reach: Option<(f32, f64, usize, f64)>,
    closed: Vec<Segment>,
}

impl SegmentMeter {
    /// A meter that ignores the first `grace` steps of each segment and records segments with
    /// at least `min_measured` measured steps.
    pub fn new(grace: usize, min_measured: usize, scoring: Scoring) -> Self {
        SegmentMeter {
            grace,
            min_measured,
            scoring,
            step: 0,
            measured: 0,
            failed: false,
            any_failed: false,
            speed: None,
            facing_offset: None,
            reach: None,
            closed: Vec::new(),
        }
    }

    /// Starts a new episode: forgets every segment and opens the first.
    pub fn begin_episode(&mut self) {
        self.closed.clear();
        self.any_failed = false;
        self.open();
    }

    fn open(&mut self) {
        self.step = 0;
        self.measured = 0;
        self.failed = false;
        self.speed = None;
        self.facing_offset = None;
        self.reach = None;
    }

    /// One step of the open segment; `ok` whether it meets the success test (read only after the
    /// grace period).
    pub fn record(&mut self, ok: bool) {
        if self.step >= self.grace {
            self.measured += 1;
            if !ok {
                self.failed = true;
                self.any_failed = true;
            }
        }
        self.step += 1;
    }

    /// [`Self::record`] for a task with a target speed: also sums the root's speed `along` the
    /// target direction on measured steps, for the segment's [`SegmentSpeed`].
    pub fn record_speed(&mut self, ok: bool, target: f32, along: f32) {
        if self.step >= self.grace {
            let (_, sum, squares) = self.speed.get_or_insert((target, 0.0, 0.0));
            *sum += along as f64;
            *squares += (along as f64).powi(2);
        }
        self.record(ok);
    }

    /// Steering: the open segment's facing target lies `offset` (rad, 0 to pi) from its walking
    /// target (kept in its [`SegmentSpeed`]).
    pub fn set_facing_offset(&mut self, offset: f32) {
        self.facing_offset = Some(offset);
    }

    /// [`Self::record`] for Reach: `ok` is the hand within the success radius of a target at
    /// `target_height`, `distance` away, the hand at `hand_height`; measured steps are summed
    /// for the segment's [`SegmentReach`].
    pub fn record_reach(&mut self, ok: bool, target_height: f32, distance: f32, hand_height: f32) {
        if self.step >= self.grace {
            let (_, dist, within, height) =
                (self.reach).get_or_insert((target_height, 0.0, 0, 0.0));
            *dist += distance as f64;
            *within += ok as usize;
            *height += hand_height as f64;
        }
        self.record(ok);
    }

    /// Steps taken in the open segment.
    pub fn segment_step(&self) -> usize {
        self.step
    }

    fn close(&mut self, last: bool) {
        if self.measured >= self.min_measured && self.measured > 0 {
            let n = self.measured as f64;
            let speed = self.speed.map(|(target, sum, squares)| {
                let mean = sum / n;
                SegmentSpeed {
                    target,
                    mean: mean as f32,
                    std: (squares / n - mean * mean).max(0.0).sqrt() as f32,
                    facing_offset: self.facing_offset,
                }
            });
            let reach = self
                .reach
                .map(|(target_height, dist, within, height)| SegmentReach {
                    target_height,
                    mean_distance: (dist / n) as f32,
                    steps_within: within,
                    mean_hand_height: (height / n) as f32,
                });
            self.closed.push(Segment {
                passed: !self.failed,
                measured_steps: self.measured,
                last,
                scored: self.scoring == Scoring::Every || last,
                speed,
                reach,
            });
        }
    }

    /// The target changed: closes the open segment and opens the next.
    pub fn next_target(&mut self) {
        self.close(false);
        self.open();
    }

    /// The episode ended: closes the open segment and hands over the episode's segments.
    pub fn end_episode(&mut self) -> Vec<Segment> {
        self.close(true);
        self.open();
        std::mem::take(&mut self.closed)
    }

    /// Whether no measured step of the episode has failed so far, in any segment (the strict
    /// per-episode rule).
    pub fn episode_ok(&self) -> bool {
        !self.any_failed
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Direction in a 299-step evaluation episode: the target changes after step 199, grace 59.
    /// Segment 1 measures steps 60..=199 (140), segment 2 steps 259..=299 (41).
    fn direction_episode(fail_at: &[usize]) -> (Vec<Segment>, bool) {
        let mut m = SegmentMeter::new(59, 2, Scoring::Every);
        m.begin_episode();
        for step in 1..=299 {
            m.record(!fail_at.contains(&step));
            if step % 199 == 0 {
                m.next_target();
            }
        }
        let ok = m.episode_ok();
        (m.end_episode(), ok)
    }

    #[test]
    fn each_segment_is_judged_on_its_own_measured_steps() {
        let (s, ok) = direction_episode(&[]);
        assert!(ok);
        assert_eq!(
            s.iter()
                .map(|s| (s.passed, s.measured_steps, s.last))
                .collect::<Vec<_>>(),
            [(true, 140, false), (true, 41, true)]
        );
        // A failure inside a grace period counts nowhere.
        let (s, ok) = direction_episode(&[59, 258]);
        assert!(ok && s.iter().all(|s| s.passed));
        // A failure at step 60 fails the first segment only: half the segments pass, where the
        // per-episode rule fails the whole episode.
        let (s, ok) = direction_episode(&[60]);
        assert!(!ok);
        assert_eq!(
            s.iter().map(|s| s.passed).collect::<Vec<_>>(),
            [false, true]
        );
        let (s, _) = direction_episode(&[299]);
        assert_eq!(
            s.iter().map(|s| s.passed).collect::<Vec<_>>(),
            [true, false]
        );
    }

    #[test]
    fn a_segments_speed_is_summed_over_its_measured_steps_only() {
        let mut m = SegmentMeter::new(2, 2, Scoring::Every);
        m.begin_episode();
        // Grace steps at 9 m/s are not counted; the measured ones swing 1 and 2 m/s.
        for along in [9.0, 9.0, 1.0, 2.0, 1.0, 2.0] {
            m.record_speed(true, 1.5, along);
        }
        m.next_target();
        // A task without a speed records none.
        for _ in 0..4 {
            m.record(true);
        }
        let s = m.end_episode();
        assert_eq!(
            s[0].speed,
            Some(SegmentSpeed {
                target: 1.5,
                mean: 1.5,
                std: 0.5,
                facing_offset: None,
            })
        );
        assert_eq!(s[1].speed, None);
    }

    #[test]
    fn a_reach_segment_sums_its_measured_steps_only() {
        let mut m = SegmentMeter::new(1, 1, Scoring::Every);
        m.begin_episode();
        // The grace step (far, low) is not counted; of the measured ones one is within.
        for (ok, d, h) in [(false, 9.0, 0.0), (true, 0.1, 1.0), (false, 0.3, 0.8)] {
            m.record_reach(ok, 0.9, d, h);
        }
        let s = m.end_episode();
        let r = s[0].reach.unwrap();
        assert_eq!((r.target_height, r.steps_within), (0.9, 1));
        assert!((r.mean_distance - 0.2).abs() < 1e-6 && (r.mean_hand_height - 0.9).abs() < 1e-6);
        assert!(!s[0].passed);
        assert_eq!(s[0].speed, None);
    }

    #[test]
    fn short_segments_are_not_recorded_and_steering_scores_only_the_last() {
        let mut m = SegmentMeter::new(79, 2, Scoring::LastOnly);
        m.begin_episode();
        for step in 1..=299 {
            m.record(true);
            if step % 199 == 0 {
                m.next_target();
            }
        }
        let s = m.end_episode();
        // Segment 1 measured 80..=199 (120), segment 2 measured 279..=299 (21).
        assert_eq!(
            s.iter()
                .map(|s| (s.measured_steps, s.last, s.scored))
                .collect::<Vec<_>>(),
            [(120, false, false), (21, true, true)]
        );
        // An episode that ends one step into the measurement: not recorded (2 needed).
        m.begin_episode();
        for _ in 0..80 {
            m.record(false);
        }
        assert!(m.end_episode().is_empty());
        // The strict rule still saw its failing step.
        assert!(!m.episode_ok());
        // Reach records a segment with a single measured step.
        let mut r = SegmentMeter::new(60, 1, Scoring::Every);
        r.begin_episode();
        for _ in 0..61 {
            r.record(true);
        }
        assert_eq!(r.end_episode().len(), 1);
        // A new episode forgets the old one's failures.
        r.begin_episode();
        r.record(true);
        assert!(r.episode_ok());
    }
}
