//! What PPO needs from a vectorised environment.

use anyhow::{bail, Result};
use candle_core::{Device, Tensor};

/// Names and per-row sizes of the observation fields an environment provides, e.g.
/// `self_obs` (358), `history` (15 x 217), `task_input` (9), `terrain` (256), `task_obs`.
/// Fields named after a BFM token kind (`history`, `target_pose`, `text`, `terrain`) feed that
/// token; `task_input` feeds the task encoder.
#[derive(Clone, Debug, PartialEq)]
pub struct ObsSpec {
    /// `(name, values per row)` in a fixed order.
    pub fields: Vec<(String, usize)>,
    /// Names of the fields the critic sees (concatenated, normalised by running statistics).
    pub critic: Vec<String>,
}

impl ObsSpec {
    /// Position of the field `name`.
    pub fn index(&self, name: &str) -> Option<usize> {
        self.fields.iter().position(|(n, _)| n == name)
    }

    /// One `[rows, size]` tensor per field of an observation (`observe`'s flat vectors, in
    /// this layout's order).
    pub fn tensors(&self, obs: &[Vec<f32>]) -> Result<Vec<Tensor>> {
        if obs.len() != self.fields.len() {
            bail!(
                "an observation of {} fields for a layout of {}",
                obs.len(),
                self.fields.len()
            );
        }
        let rows = self
            .fields
            .first()
            .map_or(0, |(_, s)| obs[0].len() / (*s).max(1));
        self.fields
            .iter()
            .zip(obs)
            .map(|((name, size), v)| {
                if v.len() != rows * size {
                    bail!("field `{name}` has {} values, not {rows} x {size}", v.len());
                }
                Ok(Tensor::from_slice(v, (rows, *size), &Device::Cpu)?)
            })
            .collect()
    }

    /// This layout's fields taken by name from an observation laid out as `from` (e.g. the
    /// fields of a training environment out of a prompted one's, which has more).
    pub fn select(&self, obs: &[Vec<f32>], from: &ObsSpec) -> Result<Vec<Vec<f32>>> {
        self.fields
            .iter()
            .map(|(name, size)| match from.index(name) {
                Some(i) if from.fields[i].1 == *size => Ok(obs[i].clone()),
                Some(i) => bail!(
                    "field `{name}` has {} values per row in one layout and {size} in the other",
                    from.fields[i].1
                ),
                None => bail!("the observation has no `{name}` field"),
            })
            .collect()
    }

    /// Values per row of the critic's input.
    pub fn critic_size(&self) -> usize {
        self.critic
            .iter()
            .filter_map(|n| self.index(n))
            .map(|i| self.fields[i].1)
            .sum()
    }
}

/// Outcome of one vectorised step.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct StepOutcome {
    /// Reward per environment.
    pub rewards: Vec<f32>,
    /// Whether the episode ended (it was reset automatically).
    pub dones: Vec<bool>,
    /// For ended episodes, whether the task succeeded.
    pub successes: Vec<bool>,
    /// For ended episodes, whether the step limit ended it (a time-limit truncation, not a
    /// terminal state: PPO bootstraps its value). Empty means none was.
    pub truncated: Vec<bool>,
}

/// N environments stepped together, reset automatically when an episode ends.
pub trait VecEnv {
    /// Number of environments.
    fn num_envs(&self) -> usize;
    /// Action values per environment.
    fn action_size(&self) -> usize;
    /// The observation layout.
    fn obs_spec(&self) -> ObsSpec;
    /// The current observation, one flat `num_envs x size` vector per field.
    fn observe(&mut self) -> Result<Vec<Vec<f32>>>;
    /// Applies `num_envs x action_size` actions.
    fn step(&mut self, actions: &[f32]) -> Result<StepOutcome>;
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn observation_tensors_take_the_layout_and_name_a_field_of_the_wrong_size() {
        let spec = ObsSpec {
            fields: vec![("a".into(), 2), ("b".into(), 3)],
            critic: vec![],
        };
        let t = spec.tensors(&[vec![0.0; 4], vec![1.0; 6]]).unwrap();
        assert_eq!((t[0].dims(), t[1].dims()), (&[2, 2][..], &[2, 3][..]));
        let e = spec.tensors(&[vec![0.0; 4], vec![1.0; 5]]).unwrap_err();
        assert!(e.to_string().contains("field `b`"), "{e}");
        assert!(spec.tensors(&[vec![0.0; 4]]).is_err());
    }
}
