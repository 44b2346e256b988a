//! The BFM on the runtime's lean engine ([`tasktokens_runtime::engine`]), for rollouts that
//! need no gradients: the distillation's student acts through it instead of the candle model,
//! with the same action means (the engine equals the candle model within 5e-6).

use anyhow::{bail, Result};
use tasktokens_runtime::engine::{Engine, GroupInput, StepInput, Workspace};
use tasktokens_runtime::{BfmFile, TokenKind};

use super::env::ObsSpec;
use super::policy::BfmFields;

/// A BFM file loaded into the engine, fed by an environment's observation fields (the same
/// mapping as [`BfmFields`]), for batches of up to `max_rows` environments.
pub struct EnginePolicy {
    engine: Engine,
    workspace: Workspace,
    self_obs: usize,
    groups: Vec<(TokenKind, usize, Option<usize>)>,
    /// Visibility masks as the engine takes them (one byte per token), per group.
    visible: Vec<Vec<u8>>,
    action_size: usize,
}

impl EnginePolicy {
    /// Loads `bfm` into the engine for observations laid out as `spec`.
    pub fn new(bfm: &BfmFile, spec: &ObsSpec, max_rows: usize) -> Result<Self> {
        let fields = BfmFields::new(spec, bfm)?;
        let engine = Engine::new(bfm, &[])?;
        let workspace = Workspace::try_new(&engine, max_rows)?;
        let groups = fields.groups().to_vec();
        Ok(EnginePolicy {
            action_size: engine.action_size(),
            visible: vec![Vec::new(); groups.len()],
            self_obs: fields.self_obs(),
            groups,
            engine,
            workspace,
        })
    }

    /// Replaces the weights (after a training step), keeping the field mapping.
    pub fn reload(&mut self, bfm: &BfmFile) -> Result<()> {
        if bfm.config != *self.engine.config() {
            bail!("the new weights have another model configuration");
        }
        let engine = Engine::new(bfm, &[])?;
        self.workspace = Workspace::try_new(&engine, self.workspace.max_characters())?;
        self.engine = engine;
        Ok(())
    }

    /// Action means `[rows, action_size]` for observation fields `obs` (one flat row-major
    /// vector per field of the spec).
    pub fn mean(&mut self, obs: &[Vec<f32>]) -> Result<Vec<f32>> {
        let config = self.engine.config();
        let self_size = config.self_obs_size();
        let rows = obs[self.self_obs].len() / self_size.max(1);
        for ((_, _, v), bytes) in self.groups.iter().zip(&mut self.visible) {
            bytes.clear();
            if let Some(v) = v {
                bytes.extend(obs[*v].iter().map(|&x| (x > 0.5) as u8));
            }
        }
        let groups: Vec<GroupInput<'_>> = self
            .groups
            .iter()
            .zip(&self.visible)
            .map(|((kind, i, v), bytes)| GroupInput {
                kind: *kind,
                values: &obs[*i],
                visible: v.map(|_| bytes.as_slice()),
            })
            .collect();
        let input = StepInput {
            batch: rows,
            self_obs: &obs[self.self_obs],
            groups: &groups,
            tasks: &[],
            task_inputs: &[],
            task_input_stride: 0,
        };
        let mut actions = vec![0f32; rows * self.action_size];
        self.workspace.step(&self.engine, &input, &mut actions)?;
        Ok(actions)
    }
}
