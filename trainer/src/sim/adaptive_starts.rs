//! Adaptive starts: episodes start more often just before where they tend to fail.
//!
//! A task that starts its episodes at a point of a timeline (Track: a clip and a time in it)
//! cuts the timeline into cells ([`StartLayout`]). [`AdaptiveStarts`] counts, per cell, the
//! control steps spent there and the failures that happened there, both decaying with a
//! memory of [`AdaptiveStartsConfig::memory_steps`] environment steps, and turns them into a
//! failure rate per step (the cell's hazard). A cell's chance of being a start is the hazard
//! of the cells just after it, nearer ones counting more
//! ([`AdaptiveStartsConfig::lookahead_cells`], [`AdaptiveStartsConfig::lookahead_decay`]),
//! mixed with the task's own uniform starts ([`AdaptiveStartsConfig::uniform_share`]) so that
//! nothing already learnt is forgotten.
//!
//! This is the adaptive sampling of motion trackers (BeyondMimic's failure-weighted bins,
//! ProtoMotions' prioritised motion buckets), with the rate per step of experience in place of
//! a failure count, so that a cell drawn often is not drawn more for that alone. The counts
//! change only between steps of the whole batch, in the environments' order, so a seed gives
//! the same starts whatever the number of threads.

use std::sync::Arc;

use rand::Rng;
use rand_chacha::ChaCha8Rng;

/// Settings of [`AdaptiveStarts`].
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct AdaptiveStartsConfig {
    /// Share of starts drawn as the task draws them without adaptation (its weights, uniform
    /// in time), so that every cell keeps being practised.
    pub uniform_share: f32,
    /// Cells ahead of a start whose hazard draws it (1: only its own).
    pub lookahead_cells: usize,
    /// Weight of each further cell ahead relative to the one before.
    pub lookahead_decay: f32,
    /// Environment steps over which the counts decay by a factor e (the statistics' memory).
    pub memory_steps: f32,
}

impl Default for AdaptiveStartsConfig {
    /// Half the starts uniform; a start is drawn by the hazard of the next second (four
    /// quarter-second cells, each half as heavy as the one before); a memory of 200 k steps
    /// (about 50 of the expert's PPO updates).
    fn default() -> Self {
        AdaptiveStartsConfig {
            uniform_share: 0.5,
            lookahead_cells: 4,
            lookahead_decay: 0.5,
            memory_steps: 200_000.0,
        }
    }
}

impl AdaptiveStartsConfig {
    /// Checks the ranges, naming the setting that is out of them.
    pub fn validate(&self) -> Result<(), String> {
        if !(0.0..=1.0).contains(&self.uniform_share) {
            return Err(format!(
                "adaptive starts: uniform share {} must be within [0, 1]",
                self.uniform_share
            ));
        }
        if self.lookahead_cells == 0 {
            return Err("adaptive starts: at least 1 lookahead cell".into());
        }
        if !(self.lookahead_decay >= 0.0 && self.lookahead_decay.is_finite()) {
            return Err(format!(
                "adaptive starts: lookahead decay {} must be a finite number >= 0",
                self.lookahead_decay
            ));
        }
        if !(self.memory_steps >= 1.0 && self.memory_steps.is_finite()) {
            return Err(format!(
                "adaptive starts: memory of {} steps must be at least 1",
                self.memory_steps
            ));
        }
        Ok(())
    }
}

/// One timeline a task starts on (Track: one clip), cut into cells of equal length.
#[derive(Clone, Debug, PartialEq)]
pub struct StartGroup {
    /// Name, for reports (the clip's).
    pub name: String,
    /// Number of cells (at least 1).
    pub cells: usize,
    /// The share of a whole cell the last cell covers (in (0, 1]: a timeline is seldom a whole
    /// number of cells long).
    pub last_width: f32,
    /// Whether the timeline continues from its end at its beginning (a looping clip): the
    /// cells after the last are the first.
    pub looping: bool,
    /// The group's share of the task's own starts (relative; the clip's weight).
    pub weight: f32,
}

/// Where a task's episodes can start: its groups, their cells numbered one group after the
/// other.
#[derive(Clone, Debug, PartialEq)]
pub struct StartLayout {
    /// Length of a cell (s of the timeline), for reports.
    pub cell_seconds: f32,
    /// The groups.
    pub groups: Vec<StartGroup>,
}

impl StartLayout {
    /// Number of cells in all.
    pub fn num_cells(&self) -> usize {
        self.groups.iter().map(|g| g.cells).sum()
    }

    /// The group and the cell within it of cell `cell`.
    pub fn locate(&self, mut cell: usize) -> Option<(usize, usize)> {
        for (g, group) in self.groups.iter().enumerate() {
            if cell < group.cells {
                return Some((g, cell));
            }
            cell -= group.cells;
        }
        None
    }

    /// The task's own start chances per cell: each group's weight spread over its cells by
    /// the time each covers (uniform in time).
    fn uniform(&self) -> Vec<f32> {
        let total: f32 = self.groups.iter().map(|g| g.weight).sum();
        self.groups
            .iter()
            .flat_map(|g| {
                let length = (g.cells - 1) as f32 + g.last_width;
                let p = if total > 0.0 {
                    g.weight / total / length
                } else {
                    0.0
                };
                (0..g.cells).map(move |k| {
                    if k + 1 == g.cells {
                        p * g.last_width
                    } else {
                        p
                    }
                })
            })
            .collect()
    }
}

/// One cell as [`AdaptiveStarts::top`] reports it.
#[derive(Clone, Debug, PartialEq)]
pub struct CellReport {
    /// Its group's name (the clip's).
    pub group: String,
    /// Where the cell starts and ends on the group's timeline (s).
    pub seconds: [f32; 2],
    /// Its chance of being drawn as a start.
    pub chance: f32,
    /// Its failures per control step.
    pub hazard: f32,
}

/// Start chances per cell, summing to 1, shared by every environment of a batch.
pub type StartWeights = Arc<[f32]>;

/// Draws a cell from `weights` (chances summing to about 1).
pub fn draw_cell(weights: &[f32], rng: &mut ChaCha8Rng) -> usize {
    let mut x = rng.random::<f32>() * weights.iter().sum::<f32>();
    for (c, w) in weights.iter().enumerate() {
        if x < *w {
            return c;
        }
        x -= w;
    }
    // Rounding: the last cell with a chance.
    weights.iter().rposition(|w| *w > 0.0).unwrap_or(0)
}

/// The per-cell statistics of a batch and the start chances they give (see the module docs).
#[derive(Clone, Debug)]
pub struct AdaptiveStarts {
    cfg: AdaptiveStartsConfig,
    layout: StartLayout,
    uniform: Vec<f32>,
    /// Decaying counts per cell: steps spent there, failures there.
    visits: Vec<f32>,
    failures: Vec<f32>,
    weights: StartWeights,
}

/// Prior of every cell's hazard: as if each had seen this many steps and one failure per
/// 1,000 of them, so that a cell barely visited is neither ignored nor everything.
const PRIOR_STEPS: f32 = 30.0;
const PRIOR_HAZARD: f32 = 1e-3;

impl AdaptiveStarts {
    /// Statistics over `layout`'s cells, starting from the task's own chances.
    ///
    /// # Panics
    /// When the layout has no cell or `cfg` is out of range ([`AdaptiveStartsConfig::validate`]).
    pub fn new(cfg: AdaptiveStartsConfig, layout: StartLayout) -> Self {
        if let Err(e) = cfg.validate() {
            panic!("{e}");
        }
        let n = layout.num_cells();
        assert!(n > 0, "adaptive starts need at least one cell");
        let uniform = layout.uniform();
        AdaptiveStarts {
            weights: uniform.clone().into(),
            uniform,
            visits: vec![0.0; n],
            failures: vec![0.0; n],
            cfg,
            layout,
        }
    }

    /// The current start chances per cell.
    pub fn weights(&self) -> &StartWeights {
        &self.weights
    }

    /// The layout.
    pub fn layout(&self) -> &StartLayout {
        &self.layout
    }

    /// One environment spent a control step in `cell`, and failed there when `failed`.
    pub fn record(&mut self, cell: usize, failed: bool) {
        if let Some(v) = self.visits.get_mut(cell) {
            *v += 1.0;
            self.failures[cell] += if failed { 1.0 } else { 0.0 };
        }
    }

    /// The batch finished a step of `num_envs` environments: the counts decay and the start
    /// chances are recomputed.
    pub fn end_step(&mut self, num_envs: usize) {
        let keep = (-(num_envs as f32) / self.cfg.memory_steps).exp();
        for (v, f) in self.visits.iter_mut().zip(&mut self.failures) {
            *v *= keep;
            *f *= keep;
        }
        self.weights = self.chances().into();
    }

    /// Failures per control step in each cell, with the prior.
    pub fn hazards(&self) -> Vec<f32> {
        self.visits
            .iter()
            .zip(&self.failures)
            .map(|(v, f)| (f + PRIOR_HAZARD * PRIOR_STEPS) / (v + PRIOR_STEPS))
            .collect()
    }

    fn chances(&self) -> Vec<f32> {
        let hazard = self.hazards();
        let mut score = vec![0f32; hazard.len()];
        let mut first = 0;
        for g in &self.layout.groups {
            for c in 0..g.cells {
                // The weighted mean hazard of the cells ahead (fewer near a clip's end).
                let (mut w, mut used) = (1.0, 0.0);
                for k in 0..self.cfg.lookahead_cells {
                    let ahead = if g.looping {
                        (c + k) % g.cells
                    } else if c + k < g.cells {
                        c + k
                    } else {
                        break;
                    };
                    score[first + c] += w * hazard[first + ahead];
                    used += w;
                    w *= self.cfg.lookahead_decay;
                }
                score[first + c] /= used;
            }
            first += g.cells;
        }
        // Groups the task never starts (weight 0) are never drawn by their hazard either.
        let mut first = 0;
        for g in &self.layout.groups {
            if g.weight <= 0.0 {
                score[first..first + g.cells].fill(0.0);
            }
            first += g.cells;
        }
        let total: f32 = score.iter().sum();
        let u = self.cfg.uniform_share;
        self.uniform
            .iter()
            .zip(&score)
            .map(|(p, s)| {
                if total > 0.0 {
                    u * p + (1.0 - u) * s / total
                } else {
                    *p
                }
            })
            .collect()
    }

    /// The `n` cells most likely to be drawn now, likeliest first.
    pub fn top(&self, n: usize) -> Vec<CellReport> {
        let hazard = self.hazards();
        let mut order: Vec<usize> = (0..self.weights.len()).collect();
        order.sort_by(|a, b| self.weights[*b].total_cmp(&self.weights[*a]));
        order
            .into_iter()
            .take(n)
            .filter_map(|c| {
                let (g, k) = self.layout.locate(c)?;
                let s = self.layout.cell_seconds;
                Some(CellReport {
                    group: self.layout.groups[g].name.clone(),
                    seconds: [k as f32 * s, (k + 1) as f32 * s],
                    chance: self.weights[c],
                    hazard: hazard[c],
                })
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn layout() -> StartLayout {
        StartLayout {
            cell_seconds: 0.25,
            groups: vec![
                StartGroup {
                    name: "a".into(),
                    cells: 4,
                    last_width: 1.0,
                    looping: false,
                    weight: 1.0,
                },
                StartGroup {
                    name: "b".into(),
                    cells: 2,
                    last_width: 1.0,
                    looping: true,
                    weight: 3.0,
                },
            ],
        }
    }

    /// `steps` batch steps of one environment in each of the six cells of [`layout`], failing
    /// in `failing`.
    fn feed(s: &mut AdaptiveStarts, steps: usize, failing: Option<usize>) {
        for _ in 0..steps {
            for c in 0..6 {
                s.record(c, Some(c) == failing);
            }
            s.end_step(6);
        }
    }

    #[test]
    fn without_failures_the_starts_are_the_tasks_own() {
        let mut s = AdaptiveStarts::new(AdaptiveStartsConfig::default(), layout());
        let w = s.weights().to_vec();
        assert_eq!(w, vec![0.0625, 0.0625, 0.0625, 0.0625, 0.375, 0.375]);
        feed(&mut s, 100, None);
        // Equal hazards everywhere: the adaptive half is uniform over the cells, a clip's end
        // (less ahead of it) included.
        let w = s.weights();
        assert!((w.iter().sum::<f32>() - 1.0).abs() < 1e-5);
        assert!((w[0] - w[3]).abs() < 1e-6, "{w:?}");
        assert!((w[4] - w[5]).abs() < 1e-6, "{w:?}");
        assert!((w[0] - (0.5 * 0.0625 + 0.5 / 6.0)).abs() < 1e-5, "{w:?}");
    }

    #[test]
    fn starts_gather_just_before_the_cell_that_fails() {
        let cfg = AdaptiveStartsConfig {
            uniform_share: 0.2,
            ..Default::default()
        };
        let mut s = AdaptiveStarts::new(cfg, layout());
        feed(&mut s, 200, Some(2));
        let w = s.weights();
        // Cell 2 fails every step: cells 2 and 1 (one before) lead, cell 3 (after) trails.
        assert!(w[2] > w[1] && w[1] > w[0] && w[0] > w[3], "{w:?}");
        assert!(
            w[2] > w[4],
            "the failing cell outweighs the heavier clip: {w:?}"
        );
        // The uniform share still reaches every cell.
        assert!(w.iter().all(|p| *p >= 0.2 * 0.0625 - 1e-6), "{w:?}");
        let top = s.top(1);
        assert_eq!((top[0].group.as_str(), top[0].seconds), ("a", [0.5, 0.75]));
    }

    #[test]
    fn old_failures_are_forgotten() {
        let cfg = AdaptiveStartsConfig {
            memory_steps: 60.0,
            ..Default::default()
        };
        let mut s = AdaptiveStarts::new(cfg, layout());
        feed(&mut s, 1, Some(2));
        let early = s.weights()[2];
        feed(&mut s, 200, None);
        let late = s.weights()[2];
        assert!(late < 0.5 * early, "{early} -> {late}");
    }

    #[test]
    fn draws_follow_the_weights_and_skip_empty_cells() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let w = [0.0, 0.75, 0.0, 0.25];
        let mut n = [0usize; 4];
        for _ in 0..4000 {
            n[draw_cell(&w, &mut rng)] += 1;
        }
        assert_eq!((n[0], n[2]), (0, 0));
        assert!((2800..3200).contains(&n[1]), "{n:?}");
    }

    #[test]
    fn out_of_range_settings_name_themselves() {
        let bad = AdaptiveStartsConfig {
            uniform_share: 1.5,
            ..Default::default()
        };
        assert!(bad.validate().unwrap_err().contains("uniform share"));
        let bad = AdaptiveStartsConfig {
            lookahead_cells: 0,
            ..Default::default()
        };
        assert!(bad.validate().unwrap_err().contains("lookahead"));
    }
}
