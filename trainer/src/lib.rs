//! The tasktokens trainer: the rapier3d simulator and the five tasks, PPO training, checkpoints and evaluation.

pub mod allocator;
pub mod checkpoint;
pub mod cli;
pub mod convert_cmd;
pub mod demo;
pub mod eval;
pub mod export;
pub mod jsonl;
pub mod motion;
pub mod ppo;
pub mod pretrain;
pub mod run_record;
pub mod sim;
pub mod sim_env;
pub mod track_score;
pub mod train;
