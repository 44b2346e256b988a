//! `pretrain distill --ema`: a running (Polyak) average of the student's trainable weights.
//!
//! A student's neighbouring iterations can differ between tracking a clip in none and in all
//! episodes; the average over the last iterations sits between those swings. The live weights
//! still drive the rollouts (DAgger samples the states of the policy that learns); the average
//! is written beside them as its own BFM file.

use std::path::Path;

use anyhow::{bail, Context, Result};
use tasktokens_runtime::format::{Weight, Weights};
use tasktokens_runtime::BfmFile;

/// Checks `--ema`'s decay: the share of the average kept per update, from 0 to below 1.
pub fn check_decay(decay: f32) -> Result<()> {
    if !(0.0..1.0).contains(&decay) {
        bail!(
            "--ema {decay}: the share of the average kept per iteration must be from 0 to below 1"
        );
    }
    Ok(())
}

/// An exponential moving average of named float tensors, moved once per iteration.
#[derive(Clone, Debug)]
pub struct WeightAverage {
    decay: f32,
    /// Name, shape and averaged values of each tensor.
    entries: Vec<(String, Vec<usize>, Vec<f32>)>,
}

impl WeightAverage {
    /// Starts at the values of the tensors `names` in `weights`; each later
    /// [`update`](Self::update) keeps `decay` of the average (from 0 to 1, exclusive of 1).
    pub fn start<'a>(
        decay: f32,
        weights: &Weights,
        names: impl IntoIterator<Item = &'a str>,
    ) -> Result<Self> {
        check_decay(decay)?;
        let entries = (names.into_iter())
            .map(|name| {
                let w = weights
                    .get(name)
                    .with_context(|| format!("`{name}` is missing"))?;
                let values = w
                    .values()
                    .with_context(|| format!("`{name}` is not a float tensor"))?;
                Ok((name.to_string(), w.shape.clone(), values.to_vec()))
            })
            .collect::<Result<_>>()?;
        Ok(WeightAverage { decay, entries })
    }

    /// The average of a run: on a resume at iteration `resumed`, continued from the BFM file at
    /// `path` where there is one of `student`'s configuration written at that iteration (as
    /// `written_at` reads it from the file); otherwise started at `student`, with a note on a
    /// resume.
    pub fn resume_or_start<'a>(
        decay: f32,
        path: &Path,
        resumed: Option<u64>,
        written_at: impl Fn(&BfmFile) -> Option<u64>,
        student: &BfmFile,
        names: impl IntoIterator<Item = &'a str>,
    ) -> Result<Self> {
        let kept = match resumed {
            Some(iteration) if path.exists() => {
                let f = BfmFile::load(path)?;
                if f.config != student.config {
                    bail!(
                        "{} has another configuration than the student's",
                        path.display()
                    );
                }
                let written = written_at(&f);
                if written == Some(iteration) {
                    println!("the weight average continues from {}", path.display());
                    Some(f.weights)
                } else {
                    println!(
                        "note: {} was written at iteration {}, the run resumes at {iteration}: the weight average starts at the student",
                        path.display(),
                        written.map_or("unknown".into(), |w| w.to_string())
                    );
                    None
                }
            }
            Some(_) => {
                println!(
                    "note: no {}: the weight average starts at the student",
                    path.display()
                );
                None
            }
            None => None,
        };
        let from = kept.unwrap_or_else(|| student.weights.clone());
        Self::start(decay, &from, names)
            .with_context(|| format!("the weight average ({})", path.display()))
    }

    /// The share of the average each update keeps.
    pub fn decay(&self) -> f32 {
        self.decay
    }

    /// Moves the average towards the same tensors in `weights`: `average = decay x average
    /// + (1 - decay) x weights`.
    pub fn update(&mut self, weights: &Weights) -> Result<()> {
        let d = self.decay;
        for (name, shape, avg) in &mut self.entries {
            let w = weights
                .get(name)
                .with_context(|| format!("`{name}` is missing"))?;
            match w.values() {
                Some(v) if w.shape == *shape => {
                    for (a, x) in avg.iter_mut().zip(v) {
                        *a = d * *a + (1.0 - d) * x;
                    }
                }
                _ => bail!(
                    "`{name}`: the average is a float tensor of shape {shape:?}, the weights' is {:?}",
                    w.shape
                ),
            }
        }
        Ok(())
    }

    /// `base` with the averaged tensors in place of its own.
    pub fn apply(&self, base: &Weights) -> Weights {
        let mut out = base.clone();
        for (name, shape, avg) in &self.entries {
            out.insert(name.clone(), Weight::f32(shape.clone(), avg.clone()));
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn weights(a: f32, b: f32) -> Weights {
        let mut w = Weights::new();
        w.insert("a", Weight::f32(vec![2], vec![a, -a]));
        w.insert("b", Weight::f32(vec![1], vec![b]));
        w
    }

    #[test]
    fn the_average_moves_by_one_minus_decay_and_leaves_other_tensors_alone() {
        let mut avg = WeightAverage::start(0.75, &weights(0.0, 5.0), ["a"]).unwrap();
        avg.update(&weights(4.0, 7.0)).unwrap();
        avg.update(&weights(4.0, 9.0)).unwrap();
        let out = avg.apply(&weights(8.0, 3.0));
        // 0 -> 1 -> 1.75; `b` is not averaged: the base's.
        assert_eq!(out.values("a").unwrap(), &[1.75, -1.75]);
        assert_eq!(out.values("b").unwrap(), &[3.0]);
        // A decay of 0 is the latest weights.
        let mut latest = WeightAverage::start(0.0, &weights(0.0, 0.0), ["a", "b"]).unwrap();
        latest.update(&weights(2.0, 3.0)).unwrap();
        assert_eq!(latest.apply(&Weights::new()), weights(2.0, 3.0));
    }

    #[test]
    fn a_missing_tensor_another_shape_or_a_decay_of_one_is_refused() {
        let err = WeightAverage::start(0.9, &weights(0.0, 0.0), ["c"]).unwrap_err();
        assert!(format!("{err:#}").contains("`c` is missing"));
        for decay in [1.0, -0.1, f32::NAN] {
            let err = WeightAverage::start(decay, &weights(0.0, 0.0), ["a"]).unwrap_err();
            assert!(format!("{err:#}").contains("--ema"), "{err:#}");
        }
        let mut avg = WeightAverage::start(0.9, &weights(0.0, 0.0), ["b"]).unwrap();
        let mut other = Weights::new();
        other.insert("b", Weight::f32(vec![2], vec![1.0, 2.0]));
        let err = avg.update(&other).unwrap_err();
        assert!(format!("{err:#}").contains("shape [1]"), "{err:#}");
    }
}
