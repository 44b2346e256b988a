//! Why segments fail, by target: the scored segments of Direction and Steering by target speed
//! (the speed kept and its swing within a segment), and Reach's by target height (how close the
//! hand came and whether it stayed).

use serde::Serialize;

use crate::sim::tasks::{speed_error, Segment};

/// The scored segments whose target speed lies in `[low, high)`, and how the character kept it.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct SpeedBand {
    /// Lowest target speed of the band (m/s).
    pub low: f32,
    /// Upper end of the band (m/s, exclusive).
    pub high: f32,
    /// Scored segments.
    pub segments: usize,
    /// Of them, passed.
    pub passed: usize,
    /// Mean target speed of the segments (m/s).
    pub mean_target: f64,
    /// Mean over the segments of their mean speed along the target (m/s).
    pub mean_speed: f64,
    /// Mean over the segments of the speed's standard deviation within a segment (m/s).
    pub mean_swing: f64,
    /// Failed segments whose mean speed was outside the success band (the speed was wrong).
    pub failed_off_speed: usize,
    /// Failed segments whose mean speed was inside the band (some steps strayed out of it:
    /// the stride's swing, a turn, or Steering's facing rule).
    pub failed_in_band: usize,
}

/// Edges of the target-speed bands [`speed_bands`] reports (m/s): stops, the authors' first
/// target (1 m/s), then the draws' range [1.2, 6].
const SPEED_EDGES: [f32; 8] = [0.0, 1e-3, 1.2, 1.5, 2.0, 3.0, 4.5, 6.01];

/// The scored segments that carry a [`SegmentSpeed`](crate::sim::tasks::SegmentSpeed), by
/// target speed; a segment fails "off speed" when its mean speed misses the target by more
/// than `max_error` (relative; absolute for a stop). Empty bands are left out.
pub fn speed_bands(segments: &[Segment], max_error: f32) -> Vec<SpeedBand> {
    let mut bands: Vec<SpeedBand> = SPEED_EDGES
        .windows(2)
        .map(|w| SpeedBand {
            low: w[0],
            high: w[1],
            ..SpeedBand::default()
        })
        .collect();
    for s in segments.iter().filter(|s| s.scored) {
        let Some(v) = s.speed else { continue };
        let Some(b) = bands
            .iter_mut()
            .find(|b| v.target >= b.low && v.target < b.high)
        else {
            continue;
        };
        b.segments += 1;
        b.passed += s.passed as usize;
        b.mean_target += v.target as f64;
        b.mean_speed += v.mean as f64;
        b.mean_swing += v.std as f64;
        if !s.passed {
            if speed_error(v.target, v.mean).abs() > max_error {
                b.failed_off_speed += 1;
            } else {
                b.failed_in_band += 1;
            }
        }
    }
    bands.retain(|b| b.segments > 0);
    for b in &mut bands {
        b.mean_target /= b.segments as f64;
        b.mean_speed /= b.segments as f64;
        b.mean_swing /= b.segments as f64;
    }
    bands
}

/// The scored Reach segments whose target height lies in `[low, high)`, and how the hand kept
/// to them.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct ReachBand {
    /// Lowest target height of the band (m).
    pub low: f32,
    /// Upper end of the band (m, exclusive).
    pub high: f32,
    /// Scored segments.
    pub segments: usize,
    /// Of them, passed.
    pub passed: usize,
    /// Mean over the segments of the hand's mean distance to the target (m).
    pub mean_distance: f64,
    /// Mean over the segments of the hand's mean height (m).
    pub mean_hand_height: f64,
    /// Share of all measured steps with the hand within the success radius.
    pub share_within: f64,
    /// Failed segments in which the hand was never within the radius on a measured step.
    pub failed_never_within: usize,
    /// Failed segments in which it was within on some measured steps, not all.
    pub failed_not_held: usize,
}

/// Edges of the target-height bands [`reach_bands`] reports (m): Reach draws heights in
/// [0.05, 1.6].
const HEIGHT_EDGES: [f32; 6] = [0.0, 0.4, 0.8, 1.0, 1.2, 1.61];

/// The scored segments that carry a [`SegmentReach`](crate::sim::tasks::SegmentReach), by
/// target height. Empty bands are left out.
pub fn reach_bands(segments: &[Segment]) -> Vec<ReachBand> {
    let mut bands: Vec<ReachBand> = HEIGHT_EDGES
        .windows(2)
        .map(|w| ReachBand {
            low: w[0],
            high: w[1],
            ..ReachBand::default()
        })
        .collect();
    let mut steps = vec![(0usize, 0usize); bands.len()];
    for s in segments.iter().filter(|s| s.scored) {
        let Some(r) = s.reach else { continue };
        let Some(k) =
            (bands.iter()).position(|b| r.target_height >= b.low && r.target_height < b.high)
        else {
            continue;
        };
        let b = &mut bands[k];
        b.segments += 1;
        b.passed += s.passed as usize;
        b.mean_distance += r.mean_distance as f64;
        b.mean_hand_height += r.mean_hand_height as f64;
        steps[k].0 += r.steps_within;
        steps[k].1 += s.measured_steps;
        if !s.passed {
            if r.steps_within == 0 {
                b.failed_never_within += 1;
            } else {
                b.failed_not_held += 1;
            }
        }
    }
    for (b, (within, measured)) in bands.iter_mut().zip(steps) {
        if b.segments > 0 {
            b.mean_distance /= b.segments as f64;
            b.mean_hand_height /= b.segments as f64;
            b.share_within = within as f64 / measured.max(1) as f64;
        }
    }
    bands.retain(|b| b.segments > 0);
    bands
}

/// The height table under a Reach result.
pub(super) fn print_reaches(bands: &[ReachBand]) {
    if bands.is_empty() {
        return;
    }
    println!("scored segments by target height (hand: the right hand over the measured steps; within: steps inside the success radius):");
    println!("| target height (m) | segments | passed | hand distance (m) | hand height (m) | steps within | failed, never within | failed, not held |");
    println!("|---|---|---|---|---|---|---|---|");
    for b in bands {
        println!(
            "| {:.2}-{:.2} | {} | {} | {:.2} | {:.2} | {:.1}% | {} | {} |",
            b.low.max(0.05),
            b.high.min(1.6),
            b.segments,
            b.passed,
            b.mean_distance,
            b.mean_hand_height,
            100.0 * b.share_within,
            b.failed_never_within,
            b.failed_not_held
        );
    }
}

/// The speed table under a Direction or Steering result.
pub(super) fn print_speeds(bands: &[SpeedBand]) {
    if bands.is_empty() {
        return;
    }
    println!("scored segments by target speed (speed: mean along the target over the measured steps; swing: its standard deviation within a segment):");
    println!("| target (m/s) | segments | passed | mean target (m/s) | speed (m/s) | swing (m/s) | failed off speed | failed in band |");
    println!("|---|---|---|---|---|---|---|---|");
    for b in bands {
        let target = if b.high <= 1e-3 {
            "0 (stop)".to_string()
        } else if b.high >= 6.0 {
            format!("{:.1}-6.0", b.low)
        } else {
            format!("{:.1}-{:.1}", b.low, b.high)
        };
        println!(
            "| {target} | {} | {} | {:.2} | {:.2} | {:.2} | {} | {} |",
            b.segments,
            b.passed,
            b.mean_target,
            b.mean_speed,
            b.mean_swing,
            b.failed_off_speed,
            b.failed_in_band
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Failed segments are told apart by their mean speed: off the target by more than the
    /// success band (relative, absolute for a stop), or inside it with some steps outside.
    #[test]
    fn speed_bands_sort_failures_by_the_mean_speed() {
        let seg = |passed, scored, target, mean| Segment {
            passed,
            measured_steps: 100,
            last: true,
            scored,
            speed: Some(crate::sim::tasks::SegmentSpeed {
                target,
                mean,
                std: 0.1,
                facing_offset: None,
            }),
            reach: None,
        };
        let bands = speed_bands(
            &[
                seg(true, true, 1.3, 1.3),
                // 1.3 -> 1.6 is 23% off: off speed; 1.3 -> 1.45 is 11.5%: in the band.
                seg(false, true, 1.3, 1.6),
                seg(false, true, 1.3, 1.45),
                // Not scored (a Steering segment closed by a target change): left out.
                seg(false, false, 1.3, 0.0),
                // A stop is judged in m/s: 0.15 m/s is inside 0.2, 0.75 outside.
                seg(false, true, 0.0, 0.15),
                seg(false, true, 0.0, 0.75),
                seg(false, true, 5.0, 3.9),
            ],
            0.2,
        );
        let rows: Vec<_> = bands
            .iter()
            .map(|b| {
                (
                    b.low,
                    b.segments,
                    b.passed,
                    b.failed_off_speed,
                    b.failed_in_band,
                )
            })
            .collect();
        assert_eq!(
            rows,
            [(0.0, 2, 0, 1, 1), (1.2, 3, 1, 1, 1), (4.5, 1, 0, 1, 0)]
        );
        assert!((bands[1].mean_speed - (1.3 + 1.6 + 1.45) / 3.0).abs() < 1e-6);
        assert!((bands[1].mean_target - 1.3).abs() < 1e-6);
        assert!((bands[1].mean_swing - 0.1).abs() < 1e-6);
    }

    /// Reach segments are banded by target height; a failed one either never had the hand
    /// within the radius or had it there on some steps.
    #[test]
    fn reach_bands_tell_never_reached_from_not_held() {
        let seg = |passed, height, within| Segment {
            passed,
            measured_steps: 50,
            last: false,
            scored: true,
            speed: None,
            reach: Some(crate::sim::tasks::SegmentReach {
                target_height: height,
                mean_distance: 0.3,
                steps_within: within,
                mean_hand_height: 0.9,
            }),
        };
        let bands = reach_bands(&[
            seg(false, 0.1, 0),
            seg(false, 0.2, 0),
            seg(true, 1.1, 50),
            seg(false, 1.15, 10),
        ]);
        let rows: Vec<_> = bands
            .iter()
            .map(|b| {
                (
                    b.low,
                    b.segments,
                    b.passed,
                    b.failed_never_within,
                    b.failed_not_held,
                )
            })
            .collect();
        assert_eq!(rows, [(0.0, 2, 0, 2, 0), (1.0, 2, 1, 0, 1)]);
        assert!((bands[1].share_within - 60.0 / 100.0).abs() < 1e-9);
        assert!((bands[0].mean_distance - 0.3).abs() < 1e-6);
    }
}
