//! The tasktokens trainer: the rapier3d simulator and the five tasks; PPO to come.

pub mod ppo;
pub mod sim;
