//! The tasktokens trainer: the rapier3d simulator and the five tasks; PPO to come.

pub mod convert_cmd;
pub mod ppo;
pub mod sim;
pub mod sim_env;
pub mod train;
