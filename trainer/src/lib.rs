//! The tasktokens trainer: checkpoint conversion now; simulator, tasks and PPO to come.
