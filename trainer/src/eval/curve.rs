//! Learning curves under the paper's protocol: `train --eval-every N` scores the policy being
//! trained every `N` updates (and before the first) exactly as `tasktokens eval` does, on
//! environments of its own, and appends one [`CurvePoint`] per evaluation to `curve.jsonl` in
//! the run's folder. `tasktokens plot --curve` draws them.
//!
//! The evaluation reads the policy's action means and nothing else, so a run trains the same
//! with or without it (tested). Its seed is the same for every run by default, so that runs of
//! every method and training seed are scored on the same episodes.

use std::io::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use tasktokens_runtime::config::BfmConfig;

use super::{evaluate, EvalOptions, Rate};
use crate::ppo::Policy;
use crate::sim::tasks::TaskKind;

/// File name of a run's learning curve in its output folder.
pub const CURVE_FILE: &str = "curve.jsonl";

/// `train`'s learning-curve flags.
#[derive(clap::Args, Clone, Debug)]
pub struct CurveArgs {
    /// Every this many updates, and before the first, score the policy under the paper's
    /// protocol (`tasktokens eval`'s: deterministic actions, whole 299-step episodes, no
    /// randomisation) and append the result to `curve.jsonl` in `--out` (0: off). Only for the
    /// paper's five tasks. Not recorded: the evaluation runs on environments of its own and
    /// does not change the training.
    #[arg(long, default_value_t = 0)]
    pub eval_every: u64,
    /// With `--eval-every`: environments of each evaluation.
    #[arg(long, default_value_t = 64)]
    pub eval_envs: usize,
    /// With `--eval-every`: episodes per environment.
    #[arg(long, default_value_t = 2)]
    pub eval_games: usize,
    /// With `--eval-every`: the evaluation's seed. The default is the same for every run, so
    /// that every method and training seed is scored on the same episodes, and differs from
    /// the training seeds in use (0-9) and `tasktokens eval`'s default (0).
    #[arg(long, default_value_t = 1000)]
    pub eval_seed: u64,
}

/// One evaluation of a learning curve.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CurvePoint {
    /// PPO updates done when it was scored.
    pub update: u64,
    /// PPO's environment steps so far (an imitating start's come before and are not counted).
    pub env_steps: u64,
    /// What `success` counts: `segment` or `episode`.
    pub unit: String,
    /// The protocol's headline success.
    pub success: Rate,
    /// The strict per-episode rule.
    pub strict_episode: Rate,
    /// Mean undiscounted return of the evaluation's episodes.
    pub mean_return: f64,
    /// Fraction of episodes in which a fall or a task failure rule fired.
    pub rule_fired_rate: f64,
    /// The evaluation's seed, environments and episodes per environment.
    pub seed: u64,
    /// See `seed`.
    pub num_envs: usize,
    /// See `seed`.
    pub games: usize,
}

/// A run's learning curve being written: the evaluation's settings and the file.
pub struct CurveWriter {
    every: u64,
    options: EvalOptions,
    path: PathBuf,
    last: Option<u64>,
}

impl CurveWriter {
    /// The writer `args` asks for (none at `--eval-every 0`), evaluating as `options` says
    /// (their seed, environments and games are replaced by `args`'s), into `out`'s
    /// `curve.jsonl`. A fresh run (`resume` false) starts the file anew; a resumed one drops
    /// the points after `done_updates` (written before a kill, past the checkpoint).
    pub fn new(
        args: &CurveArgs,
        mut options: EvalOptions,
        out: &Path,
        resume: bool,
        done_updates: u64,
    ) -> Result<Option<Self>> {
        if args.eval_every == 0 {
            return Ok(None);
        }
        if !TaskKind::ALL.contains(&options.task) {
            bail!("--eval-every scores the paper's five tasks under their protocol; this run's task has none");
        }
        if args.eval_envs == 0 || args.eval_games == 0 {
            bail!(
                "--eval-envs and --eval-games must be positive, got {} and {}",
                args.eval_envs,
                args.eval_games
            );
        }
        options.num_envs = args.eval_envs;
        options.games = args.eval_games;
        options.seed = args.eval_seed;
        let path = out.join(CURVE_FILE);
        let mut last = None;
        if resume {
            let kept: Vec<CurvePoint> = match path.exists() {
                true => read_curve(&path)?
                    .into_iter()
                    .filter(|p| p.update <= done_updates)
                    .collect(),
                false => Vec::new(),
            };
            let on = (options.seed, options.num_envs, options.games);
            if let Some(p) = kept.iter().find(|p| (p.seed, p.num_envs, p.games) != on) {
                bail!(
                    "{} was scored with --eval-seed {} --eval-envs {} --eval-games {}, this run asks for {} {} {}: give the same, so that its points stay comparable",
                    path.display(),
                    p.seed,
                    p.num_envs,
                    p.games,
                    on.0,
                    on.1,
                    on.2
                );
            }
            last = kept.last().map(|p| p.update);
            let mut text = String::new();
            for p in &kept {
                text.push_str(&serde_json::to_string(p)?);
                text.push('\n');
            }
            tasktokens_runtime::format::write_atomically(&path, text.as_bytes())?;
        } else {
            std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
            tasktokens_runtime::format::write_atomically(&path, b"")?;
        }
        Ok(Some(CurveWriter {
            every: args.eval_every,
            options,
            path,
            last,
        }))
    }

    /// Whether the curve takes a point at `update`: a multiple of `--eval-every` or the run's
    /// last (`last_update`), unless it holds one already.
    pub fn due(&self, update: u64, last_update: u64) -> bool {
        (update.is_multiple_of(self.every) || update == last_update) && self.last != Some(update)
    }

    /// Scores `policy` and appends the point of `update` / `env_steps`.
    pub fn record(
        &mut self,
        policy: &dyn Policy,
        config: &BfmConfig,
        update: u64,
        env_steps: u64,
    ) -> Result<CurvePoint> {
        let r = evaluate(policy, config, &self.options)?;
        let point = CurvePoint {
            update,
            env_steps,
            unit: r.unit,
            success: r.success,
            strict_episode: r.strict_episode,
            mean_return: r.mean_return,
            rule_fired_rate: r.rule_fired_rate,
            seed: self.options.seed,
            num_envs: self.options.num_envs,
            games: self.options.games,
        };
        let mut f = std::fs::OpenOptions::new()
            .append(true)
            .create(true)
            .open(&self.path)
            .with_context(|| format!("opening {}", self.path.display()))?;
        writeln!(f, "{}", serde_json::to_string(&point)?)
            .with_context(|| format!("writing {}", self.path.display()))?;
        self.last = Some(update);
        Ok(point)
    }
}

/// Reads a learning curve (`curve.jsonl`: one [`CurvePoint`] per line, blank lines skipped).
pub fn read_curve(path: impl AsRef<Path>) -> Result<Vec<CurvePoint>> {
    crate::jsonl::read_json_lines(path, "learning curve", "a point of `train --eval-every`")
}
