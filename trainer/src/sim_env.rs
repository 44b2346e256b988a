//! The simulator's vectorised environments seen through the runtime's observation code: the
//! fields a BFM policy and the critic consume (self observation, history tokens, terrain, task
//! encoder input), built by exactly the functions the runtime and the C ABI use.

use anyhow::{bail, Result};
use tasktokens_runtime::config::{BfmConfig, TokenKind};
use tasktokens_runtime::observation::{self_observation, write_flat_terrain, History};

use crate::ppo::{ObsSpec, StepOutcome, VecEnv as PpoVecEnv};
use crate::sim::vec_env::{VecEnv, VecEnvConfig};

/// A simulator task as a PPO environment.
pub struct SimTaskEnv {
    env: VecEnv,
    config: BfmConfig,
    histories: Vec<History>,
    has_history: bool,
    terrain: usize,
    bodies: usize,
}

impl SimTaskEnv {
    /// Vectorised simulator environments observed as `config`'s model expects. Fails when the
    /// model's skeleton does not match the simulated character.
    pub fn new(cfg: VecEnvConfig, config: &BfmConfig) -> Result<Self> {
        let mut env = VecEnv::new(cfg);
        env.reset_all();
        let bodies = config.skeleton.num_bodies();
        let n = env.num_envs();
        if env.body_states().len() != n * bodies {
            bail!(
                "the BFM's skeleton has {bodies} bodies but the simulated character has {}",
                env.body_states().len() / n.max(1)
            );
        }
        let has_history = config.token(TokenKind::History).is_some();
        let mut histories = Vec::with_capacity(n);
        for i in 0..n {
            let mut h = History::from_config(config)?;
            h.reset(&env.body_states()[i * bodies..(i + 1) * bodies])?;
            histories.push(h);
        }
        Ok(SimTaskEnv {
            terrain: config.token(TokenKind::Terrain).map_or(0, |t| t.input_size),
            env,
            config: config.clone(),
            histories,
            has_history,
            bodies,
        })
    }

    /// The underlying simulator environments.
    pub fn sim(&mut self) -> &mut VecEnv {
        &mut self.env
    }
}

impl PpoVecEnv for SimTaskEnv {
    fn num_envs(&self) -> usize {
        self.env.num_envs()
    }

    fn action_size(&self) -> usize {
        self.env.action_size()
    }

    fn obs_spec(&self) -> ObsSpec {
        let mut fields = vec![("self_obs".to_string(), self.config.self_obs_size())];
        if self.has_history {
            fields.push(("history".into(), self.histories[0].output_size()));
        }
        if self.terrain > 0 {
            fields.push(("terrain".into(), self.terrain));
        }
        fields.push(("task_input".into(), self.env.encoder_input_size()));
        ObsSpec {
            fields,
            critic: vec!["self_obs".into(), "task_input".into()],
        }
    }

    fn observe(&mut self) -> Result<Vec<Vec<f32>>> {
        let n = self.num_envs();
        let s = self.config.self_obs_size();
        let ground = self.env.ground_heights();
        let states = self.env.body_states();
        let mut self_obs = vec![0f32; n * s];
        let hsize = if self.has_history {
            self.histories[0].output_size()
        } else {
            0
        };
        let mut history = vec![0f32; n * hsize];
        let mut terrain = vec![0f32; n * self.terrain];
        for i in 0..n {
            let bodies = &states[i * self.bodies..(i + 1) * self.bodies];
            self_observation(
                &self.config.skeleton,
                bodies,
                ground[i],
                &mut self_obs[i * s..(i + 1) * s],
            )?;
            if self.has_history {
                self.histories[i].write_tokens(bodies, &mut history[i * hsize..(i + 1) * hsize])?;
            }
            if self.terrain > 0 {
                write_flat_terrain(
                    bodies,
                    ground[i],
                    &mut terrain[i * self.terrain..(i + 1) * self.terrain],
                )?;
            }
        }
        let mut out = vec![self_obs];
        if self.has_history {
            out.push(history);
        }
        if self.terrain > 0 {
            out.push(terrain);
        }
        out.push(self.env.encoder_inputs().to_vec());
        Ok(out)
    }

    fn step(&mut self, actions: &[f32]) -> Result<StepOutcome> {
        let b = self.bodies;
        // The observed pose becomes the newest history frame, then the world moves on.
        for (i, h) in self.histories.iter_mut().enumerate() {
            h.push(&self.env.body_states()[i * b..(i + 1) * b])?;
        }
        self.env.step(actions);
        let dones = self.env.dones().to_vec();
        for (i, d) in dones.iter().enumerate() {
            if *d {
                self.histories[i].reset(&self.env.body_states()[i * b..(i + 1) * b])?;
            }
        }
        Ok(StepOutcome {
            rewards: self.env.rewards().to_vec(),
            successes: self
                .env
                .episode_ends()
                .iter()
                .map(|e| e.is_some_and(|e| e.success))
                .collect(),
            dones,
        })
    }
}
