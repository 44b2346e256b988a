//! Owned engine inputs (a [`Batch`]): random ones over every token kind, and the golden cases of
//! a reference's `cases.safetensors`.

use std::path::Path;

use tasktokens_runtime::config::{BfmConfig, TokenKind};
use tasktokens_runtime::engine::random::random_values;
use tasktokens_runtime::engine::{Engine, GroupInput, StepInput, Workspace};

/// Owned inputs of a batch, viewable as a [`StepInput`].
#[derive(Clone, Debug)]
pub struct Batch {
    pub batch: usize,
    pub self_obs: Vec<f32>,
    pub groups: Vec<(TokenKind, Vec<f32>, Option<Vec<u8>>)>,
    pub tasks: Vec<Option<usize>>,
    pub task_inputs: Vec<f32>,
    pub stride: usize,
}

impl Batch {
    pub fn run(&self, engine: &Engine, workspace: &mut Workspace) -> Vec<f32> {
        let groups: Vec<GroupInput<'_>> = self
            .groups
            .iter()
            .map(|(kind, values, visible)| GroupInput {
                kind: *kind,
                values,
                visible: visible.as_deref(),
            })
            .collect();
        let input = StepInput {
            batch: self.batch,
            self_obs: &self.self_obs,
            groups: &groups,
            tasks: &self.tasks,
            task_inputs: &self.task_inputs,
            task_input_stride: self.stride,
        };
        let mut out = vec![f32::NAN; self.batch * engine.action_size()];
        workspace.step(engine, &input, &mut out).unwrap();
        out
    }

    /// The rows `rows` (in that order) as a new batch.
    pub fn select(&self, bfm: &BfmConfig, rows: &[usize]) -> Batch {
        let s = bfm.self_obs_size();
        let pick = |v: &[f32], w: usize| {
            rows.iter()
                .flat_map(|&r| v[r * w..(r + 1) * w].to_vec())
                .collect::<Vec<_>>()
        };
        let groups = self
            .groups
            .iter()
            .map(|(kind, values, visible)| {
                let spec = bfm.token(*kind).unwrap();
                let vis = visible.as_ref().map(|v| {
                    rows.iter()
                        .flat_map(|&r| v[r * spec.count..(r + 1) * spec.count].to_vec())
                        .collect()
                });
                (*kind, pick(values, spec.count * spec.input_size), vis)
            })
            .collect();
        Batch {
            batch: rows.len(),
            self_obs: pick(&self.self_obs, s),
            groups,
            tasks: if self.tasks.is_empty() {
                vec![]
            } else {
                rows.iter().map(|&r| self.tasks[r]).collect()
            },
            task_inputs: pick(&self.task_inputs, self.stride),
            stride: self.stride,
        }
    }
}

/// The largest absolute difference between two equally long slices.
pub fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

/// The bit patterns of `v`, for exact comparisons that tell -0 from 0 and keep NaNs.
pub fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

/// A random batch: per row a visibility pattern chosen by `row % 4` (0: case (a) = history +
/// task; 1: + 2 target poses; 2: text and object, no task; 3: everything visible, task 1 when
/// there are two tasks), with random values everywhere (masked tokens included).
pub fn random_batch(c: &BfmConfig, b: usize, tasks: &[usize], seed: u64) -> Batch {
    let mut seed = seed;
    let mut next = |n: usize| {
        seed += 1;
        random_values(n, seed)
    };
    let mut groups = Vec::new();
    for spec in &c.tokens {
        if matches!(spec.kind, TokenKind::State | TokenKind::Task) {
            continue;
        }
        let values = next(b * spec.count * spec.input_size);
        let visible = spec.maskable.then(|| {
            (0..b)
                .flat_map(|r| {
                    (0..spec.count).map(move |t| {
                        let p = r % 4;
                        let vis = match spec.kind {
                            TokenKind::History => p != 2 || t % 2 == 0,
                            TokenKind::TargetPose => (p == 1 && t < 2) || p == 3,
                            TokenKind::Text | TokenKind::Object => p >= 2,
                            _ => true,
                        };
                        vis as u8
                    })
                })
                .collect()
        });
        groups.push((spec.kind, values, visible));
    }
    let stride = tasks.iter().copied().max().unwrap_or(0);
    let task_of = |r: usize| match (r % 4, tasks.len()) {
        (_, 0) | (2, _) => None,
        (3, n) if n > 1 => Some(1),
        _ => Some(0),
    };
    Batch {
        batch: b,
        self_obs: next(b * c.self_obs_size()),
        groups,
        tasks: (0..b).map(task_of).collect(),
        task_inputs: next(b * stride.max(1)),
        stride: stride.max(1),
    }
}

/// The token groups of a golden case and their tensor names in `cases.safetensors`.
pub const GOLDEN_GROUPS: [(TokenKind, &str); 5] = [
    (TokenKind::History, "history"),
    (TokenKind::TargetPose, "target_pose"),
    (TokenKind::Text, "text"),
    (TokenKind::Object, "object"),
    (TokenKind::Terrain, "terrain"),
];

/// Case `case` of the golden `cases.safetensors` in `dir` as a batch (task 0 when the case has
/// a task).
pub fn golden_batch(dir: &Path, bfm: &BfmConfig, case: &str) -> Batch {
    let cases = super::cases(dir);
    let get = |f: &str| cases.get(&format!("{case}.{f}")).cloned();
    let (shape, self_obs) = get("self_obs").unwrap();
    let b = shape[0];
    let mut groups = Vec::new();
    for (kind, name) in GOLDEN_GROUPS {
        assert!(bfm.token(kind).is_some());
        let vis =
            get(&format!("{name}_visible")).map(|(_, v)| v.into_iter().map(|x| x as u8).collect());
        groups.push((kind, get(name).unwrap().1, vis));
    }
    let (tasks, task_inputs, stride) = match get("task_input").filter(|_| case.ends_with("_task")) {
        Some((shape, values)) => (vec![Some(0); b], values, shape[1]),
        None => (vec![], vec![], 0),
    };
    Batch {
        batch: b,
        self_obs,
        groups,
        tasks,
        task_inputs,
        stride,
    }
}

/// The reference's action means and latents of case `case`.
pub fn golden_case_mu(dir: &Path, case: &str) -> (Vec<f32>, Vec<f32>) {
    let cases = super::cases(dir);
    let v = |f: &str| cases[&format!("{case}.{f}")].1.clone();
    (v("mu"), v("latent"))
}
