//! Staged input, as a game loop feeds it: each character's input is given when the engine's
//! physics has it ([`Controller::set_input`]), and one [`Controller::step_fed`] steps every fed
//! character, writing its outputs into the row of its id. The C ABI's `tt_session_set_input` /
//! `tt_session_step` are this, so Rust and C callers get the same behaviour.

use super::{CharacterId, CharacterInput, Controller};
use crate::error::{Error, Result};
use crate::observation::math::try_normalize_xyzw;
use crate::observation::BodyState;

/// One character's input for the next [`Controller::step_fed`].
#[derive(Default)]
pub(super) struct StagedInput {
    fed: bool,
    bodies: Vec<BodyState>,
    ground_height: f32,
    task_obs: Vec<f32>,
}

/// The staged inputs (by character id) and the scratch of [`Controller::step_fed`].
#[derive(Default)]
pub(super) struct Staging {
    inputs: Vec<StagedInput>,
    /// The characters the last `step_fed` stepped, in id order.
    order: Vec<CharacterId>,
    /// A batch of the staged inputs; empty between steps, its allocation reused.
    batch: Vec<CharacterInput<'static>>,
    means: Vec<f32>,
    sampled: Vec<f32>,
}

impl Staging {
    /// Makes room for character `id`'s input and clears it (a new or removed character).
    pub(super) fn reset(&mut self, id: CharacterId, bodies: usize, task_obs: usize) {
        if self.inputs.len() <= id.0 {
            self.inputs.resize_with(id.0 + 1, StagedInput::default);
        }
        let s = &mut self.inputs[id.0];
        s.fed = false;
        s.bodies.clear();
        s.bodies.reserve(bodies);
        s.task_obs.clear();
        s.task_obs.reserve(task_obs);
    }

    /// Makes room in every character's input for `task_obs` task values (a task was added).
    pub(super) fn reserve_task_obs(&mut self, task_obs: usize) {
        for s in &mut self.inputs {
            s.task_obs
                .reserve(task_obs.saturating_sub(s.task_obs.len()));
        }
    }

    /// Makes room for `capacity` characters' outputs of `action_size` values.
    pub(super) fn reserve(&mut self, capacity: usize, action_size: usize) -> Result<()> {
        use crate::memory::{filled, with_capacity};
        if self.means.len() < capacity * action_size {
            // All or nothing: the old buffers stay if any allocation fails.
            let means = filled(capacity * action_size, 0.0, "staged step outputs")?;
            let sampled = filled(capacity * action_size, 0.0, "staged step outputs")?;
            let order = with_capacity(capacity, "staged step order")?;
            let batch = with_capacity(capacity, "staged step batch")?;
            (self.means, self.sampled, self.order, self.batch) = (means, sampled, order, batch);
        }
        Ok(())
    }
}

/// An empty vector of another lifetime, reusing the allocation (in-place collect).
fn recycle<'b>(mut v: Vec<CharacterInput<'_>>) -> Vec<CharacterInput<'b>> {
    v.clear();
    v.into_iter()
        .map(|_| -> CharacterInput<'b> { unreachable!("the vector is empty") })
        .collect()
}

/// Checks that every body state is finite and its rotation normalisable.
pub fn check_body_states(bodies: &[BodyState]) -> Result<()> {
    for (i, b) in bodies.iter().enumerate() {
        let all = b
            .position
            .iter()
            .chain(&b.rotation)
            .chain(&b.linear_velocity)
            .chain(&b.angular_velocity);
        if !all.into_iter().all(|v| v.is_finite()) {
            return Err(Error::argument(
                "bodies",
                format!("body {i} has a non-finite value"),
            ));
        }
        if try_normalize_xyzw(b.rotation).is_none() {
            return Err(Error::argument(
                "bodies",
                format!(
                    "body {i}: rotation {:?} is not a normalisable quaternion",
                    b.rotation
                ),
            ));
        }
    }
    Ok(())
}

impl Controller {
    /// The most task-observation values any loaded task takes.
    pub fn max_task_obs_size(&self) -> usize {
        self.tasks.iter().map(|t| t.obs_size()).max().unwrap_or(0)
    }

    /// Gives character `id` its input for the next [`Controller::step_fed`]: the world states of
    /// its bodies (skeleton order), the ground height under its root and its task observation
    /// (empty without a task). The values are copied; calling again before the step replaces
    /// them. Lengths and finiteness are checked now, the match with the active task at the step.
    /// Does not allocate once the character has had an input of these sizes.
    pub fn set_input(
        &mut self,
        id: CharacterId,
        bodies: &[BodyState],
        ground_height: f32,
        task_obs: &[f32],
    ) -> Result<()> {
        self.character(id)?;
        let n = self.bfm.file.config.skeleton.num_bodies();
        if bodies.len() != n {
            return Err(Error::argument(
                "bodies",
                format!(
                    "{} body states given, the skeleton has {n} bodies",
                    bodies.len()
                ),
            ));
        }
        check_body_states(bodies)?;
        let most = self.max_task_obs_size();
        if task_obs.len() > most {
            return Err(Error::argument(
                "task_obs",
                format!(
                    "{} values given, the controller's tasks take at most {most}",
                    task_obs.len()
                ),
            ));
        }
        if let Some(k) = task_obs.iter().position(|v| !v.is_finite()) {
            return Err(Error::argument(
                "task_obs",
                format!("task_obs[{k}] is not finite"),
            ));
        }
        if !ground_height.is_finite() {
            return Err(Error::argument("ground_height", "not finite"));
        }
        let s = &mut self.staging.inputs[id.0];
        s.bodies.clear();
        s.bodies.extend_from_slice(bodies);
        s.task_obs.clear();
        s.task_obs.extend_from_slice(task_obs);
        s.ground_height = ground_height;
        s.fed = true;
        Ok(())
    }

    /// One step of every fed character ([`Controller::set_input`]), batched; returns the ids it
    /// stepped, in id order. Row `id` of `means` (`action_size` values from `id * action_size`)
    /// receives character `id`'s action means, and of `sampled`, if given, its sampled actions.
    /// Both hold at least `(highest id + 1) * action_size` values; rows of characters not
    /// stepped are untouched. A character without input fails the step (an error naming it)
    /// unless `skip_unfed`, which leaves it out: its history does not advance. Inputs are
    /// consumed by a step that succeeds; on failure nothing is written and nothing changes.
    pub fn step_fed(
        &mut self,
        skip_unfed: bool,
        means: &mut [f32],
        mut sampled: Option<&mut [f32]>,
    ) -> Result<&[CharacterId]> {
        let a = self.bfm.file.config.action_size;
        let rows = self.characters.len() * a;
        for (name, len) in [
            ("means", Some(means.len())),
            ("sampled", sampled.as_ref().map(|s| s.len())),
        ] {
            if let Some(len) = len.filter(|&l| l < rows) {
                return Err(Error::argument(
                    name,
                    format!(
                        "{len} values, the controller's {} character slots need {rows}",
                        self.characters.len()
                    ),
                ));
            }
        }
        let mut st = std::mem::take(&mut self.staging);
        st.order.clear();
        for (i, c) in self.characters.iter().enumerate() {
            if c.is_none() {
                continue;
            }
            match st.inputs.get(i) {
                Some(s) if s.fed => st.order.push(CharacterId(i)),
                _ if skip_unfed => {}
                _ => {
                    self.staging = st;
                    return Err(Error::MissingInput.in_character(i));
                }
            }
        }
        let b = st.order.len();
        let mut batch = recycle(std::mem::take(&mut st.batch));
        batch.extend(st.order.iter().map(|&id| {
            let s = &st.inputs[id.0];
            CharacterInput {
                id,
                bodies: &s.bodies,
                ground_height: s.ground_height,
                task_obs: &s.task_obs,
            }
        }));
        let (compact_means, compact_sampled) = (&mut st.means, &mut st.sampled);
        let result = self.step(
            &batch,
            &mut compact_means[..b * a],
            sampled.is_some().then(|| &mut compact_sampled[..b * a]),
        );
        st.batch = recycle(batch);
        if let Err(e) = result {
            self.staging = st;
            return Err(e);
        }
        for (row, &id) in st.order.iter().enumerate() {
            let (src, dst) = (row * a..(row + 1) * a, id.0 * a..(id.0 + 1) * a);
            means[dst.clone()].copy_from_slice(&st.means[src.clone()]);
            if let Some(s) = sampled.as_deref_mut() {
                s[dst].copy_from_slice(&st.sampled[src]);
            }
            st.inputs[id.0].fed = false;
        }
        self.staging = st;
        Ok(&self.staging.order)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn recycle_keeps_the_allocation() {
        let bodies = [BodyState::default()];
        let mut v: Vec<CharacterInput<'_>> = Vec::with_capacity(8);
        v.push(CharacterInput {
            id: CharacterId(0),
            bodies: &bodies,
            ground_height: 0.0,
            task_obs: &[],
        });
        let ptr = v.as_ptr() as usize;
        let r: Vec<CharacterInput<'static>> = recycle(v);
        assert!(r.is_empty());
        assert_eq!(r.capacity(), 8);
        assert_eq!(r.as_ptr() as usize, ptr);
    }
}
