//! PPO training of task encoders through the frozen BFM (and the paper's baselines).

pub mod actor_loss;
pub mod adam;
pub mod algorithm;
pub mod critic;
pub mod dense;
pub mod engine_policy;
pub mod env;
pub mod imitate;
pub mod normalizer;
pub mod policy;
pub mod rng;
pub mod schedule;
#[cfg(test)]
mod tests;
pub mod token_grad;
pub mod weight_grad;

pub use algorithm::{gae, Ppo, PpoConfig, UpdateStats};
pub use critic::Critic;
pub use engine_policy::EnginePolicy;
pub use env::{ObsSpec, StepOutcome, VecEnv};
pub use policy::{FrozenBfmPolicy, MlpPolicy, Policy, TaskTokensPolicy};
