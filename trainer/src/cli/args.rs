//! The argument groups several commands share, each declared once and taken with
//! `#[command(flatten)]`: the BFM source ([`BfmArgs`]), the training environments
//! ([`EnvArgs`]), the simulated character ([`CharacterArgs`]), the per-episode randomisation
//! ([`RandomizeArgs`]), the solver's effort ([`SolverArgs`]) and whether the BFM sees the task's
//! prompt ([`PromptChoice`]). The PPO settings are [`crate::ppo::PpoConfig`].

use std::path::PathBuf;
use std::sync::Arc;

use anyhow::{bail, Context, Result};
use tasktokens_runtime::BfmFile;

use crate::run_record::RunRecord;
use crate::sim::character::BodyRole;
use crate::sim::vec_env::{SimRandomization, StartPose};
use crate::sim::CharacterModel;

/// Where the frozen BFM comes from: a file or a freshly initialised one (at most one of them).
#[derive(clap::Args, Clone, Debug, Default)]
#[group(multiple = false)]
pub struct BfmArgs {
    /// The frozen BFM file (the bundled one: models/bfm.safetensors).
    #[arg(long, value_name = "FILE")]
    pub bfm: Option<PathBuf>,
    /// Use a freshly initialised compact BFM on the character's skeleton instead (pipeline and
    /// throughput checks only: an untrained BFM cannot walk).
    #[arg(long)]
    pub random_bfm: bool,
}

impl BfmArgs {
    /// The BFM: the `--bfm` file, or with `--random-bfm` a random compact one of `seed` on
    /// `character`'s skeleton. Without either, a policy that needs no BFM (`optional`) gets the
    /// random compact one of seed 0 (its configuration gives the observations); else an error.
    pub fn load(&self, character: &CharacterModel, seed: u64, optional: bool) -> Result<BfmFile> {
        let random = |seed| BfmFile::random(crate::sim_env::compact_config(character), seed);
        Ok(match (&self.bfm, self.random_bfm) {
            (Some(p), _) => BfmFile::load(p)?,
            (None, true) => random(seed)?,
            (None, false) if optional => random(0)?,
            (None, false) => {
                bail!("--bfm PATH is required (or --random-bfm for a pipeline check)")
            }
        })
    }
}

/// The simulated training environments.
#[derive(clap::Args, Clone, Debug, Default)]
pub struct EnvArgs {
    /// Parallel simulated environments (the authors: 1024).
    #[arg(long, default_value_t = 64)]
    pub num_envs: usize,
    /// Episode length in control steps (the authors: 999 in training, docs/TASKS.md).
    #[arg(long, default_value_t = 1000)]
    pub episode_steps: usize,
    /// The simulated character.
    #[command(flatten)]
    pub character: CharacterArgs,
    /// Simulator settings drawn per episode.
    #[command(flatten)]
    pub randomize: RandomizeArgs,
    /// The pose every episode starts in: `rest` (the character file's, the SMPL T-pose) or
    /// `stand` (arms lowered, as the motion-capture student was trained to stand). Track starts
    /// from its clip's pose either way.
    #[arg(long, value_enum, default_value_t = StartPose::Rest)]
    pub start_pose: StartPose,
    /// Direction's prompt turns the pelvis towards the target direction by at most this many
    /// degrees per second of look-ahead beyond where it faces now, instead of facing the target
    /// at once (the authors' prompt); the prompt that `--prompt task` feeds and
    /// `--token-start imitate` imitates. Recorded.
    #[arg(long, value_name = "DEG_PER_S")]
    pub prompt_turn_rate: Option<f32>,
}

/// Whether the BFM's target-pose tokens are fed the task's joint-conditioning prompt
/// (`--prompt`, or `--prompt task`; `--prompt none` masks them).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, clap::ValueEnum)]
pub enum PromptChoice {
    /// Every target-pose token masked: the BFM sees no prompt.
    #[default]
    #[value(name = "none")]
    Off,
    /// The task's joint-conditioning prompt (the paper's "J.C." rows).
    Task,
}

impl PromptChoice {
    /// Whether the prompt is fed.
    pub fn is_on(self) -> bool {
        self == PromptChoice::Task
    }
}

/// The simulated character, as every command that simulates takes it.
#[derive(clap::Args, Clone, Debug, Default)]
pub struct CharacterArgs {
    /// The character's MJCF file (default: the shipped humanoid, trainer/assets/humanoid.xml).
    /// Its bodies must be the BFM's skeleton (same names, parents and joints, in order).
    #[arg(long, value_name = "FILE")]
    pub mjcf: Option<PathBuf>,
    /// Bodies of the roles the trainer uses, as ROLE=BODY (roles: left_foot, right_foot, head,
    /// left_hand, right_hand), over a `<site name="ROLE">` in a body and the usual body names
    /// (SMPL's `L_Ankle`, or `left_foot`, `LeftFoot`, ...).
    #[arg(long, value_delimiter = ',', value_name = "ROLE=BODY")]
    pub body_roles: Vec<String>,
}

impl CharacterArgs {
    /// Loads the character: the `--mjcf` file, else the shipped humanoid.
    pub fn load(&self) -> Result<Arc<CharacterModel>> {
        let roles = self.roles()?;
        let (mjcf, source) = match &self.mjcf {
            None if roles.is_empty() => return Ok(CharacterModel::default_humanoid()),
            None => (
                crate::sim::MjcfModel::parse(crate::sim::character::DEFAULT_HUMANOID_MJCF)?,
                "the shipped humanoid".to_string(),
            ),
            Some(path) => (
                crate::sim::MjcfModel::from_file(path)
                    .with_context(|| format!("--mjcf {}", path.display()))?,
                format!("--mjcf {}", path.display()),
            ),
        };
        Ok(Arc::new(
            CharacterModel::from_mjcf(mjcf, &roles).with_context(|| source)?,
        ))
    }

    /// `--body-roles`, parsed.
    pub fn roles(&self) -> Result<Vec<(BodyRole, String)>> {
        self.body_roles
            .iter()
            .map(|item| {
                let (role, body) = item.split_once('=').with_context(|| {
                    format!("--body-roles {item:?}: expected ROLE=BODY, e.g. head=head")
                })?;
                let role = BodyRole::parse(role.trim()).with_context(|| {
                    format!(
                        "--body-roles {item:?}: unknown role {role:?} (roles: {})",
                        BodyRole::CONDITIONING.map(BodyRole::name).join(", ")
                    )
                })?;
                Ok((role, body.trim().to_string()))
            })
            .collect()
    }

    /// Records the options given (only those, so that the shipped humanoid's checkpoints stay
    /// as they were) in a run's record.
    pub fn record(&self, record: &mut RunRecord) {
        record.mjcf = self.mjcf.clone();
        record.body_roles = (!self.body_roles.is_empty()).then(|| self.body_roles.join(","));
    }

    /// The options a run recorded with [`CharacterArgs::record`].
    pub fn recorded(record: &RunRecord) -> CharacterArgs {
        CharacterArgs {
            mjcf: record.mjcf.clone(),
            body_roles: record.body_roles(),
        }
    }
}

/// Simulator settings drawn per training episode ([`SimRandomization`]).
#[derive(clap::Args, Clone, Debug, Default)]
pub struct RandomizeArgs {
    /// Draw the scale of every PD gain per episode from LOW,HIGH (e.g. 0.6,1.4).
    #[arg(long, value_delimiter = ',', num_args = 1, value_name = "LOW,HIGH")]
    pub randomize_gains: Vec<f32>,
    /// Draw the ground friction per episode from LOW,HIGH.
    #[arg(long, value_delimiter = ',', num_args = 1, value_name = "LOW,HIGH")]
    pub randomize_friction: Vec<f32>,
    /// Draw the solver iterations per episode from LOW,HIGH (integers; default 4).
    #[arg(long, value_delimiter = ',', num_args = 1, value_name = "LOW,HIGH")]
    pub randomize_solver: Vec<usize>,
}

impl RandomizeArgs {
    /// The ranges, checked.
    pub fn to_randomization(&self) -> Result<SimRandomization> {
        fn range<T: Copy>(name: &str, v: &[T]) -> Result<Option<[T; 2]>> {
            match v {
                [] => Ok(None),
                [lo, hi] => Ok(Some([*lo, *hi])),
                _ => bail!("--{name} takes two values LOW,HIGH, got {}", v.len()),
            }
        }
        let r = SimRandomization {
            gain_scale: range("randomize-gains", &self.randomize_gains)?,
            ground_friction: range("randomize-friction", &self.randomize_friction)?,
            solver_iterations: range("randomize-solver", &self.randomize_solver)?,
        };
        r.validate()
            .map_err(|e| anyhow::anyhow!("--randomize-*: {e}"))?;
        Ok(r)
    }
}

/// The constraint solver's effort: more iterations make the joints and contacts stiffer.
#[derive(clap::Args, Clone, Debug, Default)]
pub struct SolverArgs {
    /// rapier solver iterations (TGS substeps) per physics step (default 4).
    #[arg(long)]
    pub solver_iterations: Option<usize>,
    /// rapier internal PGS iterations (default 3).
    #[arg(long)]
    pub pgs_iterations: Option<usize>,
}

impl SolverArgs {
    /// Sets the given iterations on `sim`.
    pub fn apply(&self, sim: &mut crate::sim::SimConfig) {
        if let Some(n) = self.solver_iterations {
            sim.solver_iterations = n;
        }
        if let Some(n) = self.pgs_iterations {
            sim.pgs_iterations = n;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `--randomize-*` parse to their ranges and a malformed one names its flag.
    #[test]
    fn randomize_flags_parse() {
        use clap::Parser;
        #[derive(Parser)]
        struct Cli {
            #[command(flatten)]
            r: RandomizeArgs,
        }
        let cli = Cli::parse_from([
            "x",
            "--randomize-gains",
            "0.6,1.4",
            "--randomize-solver",
            "2,8",
        ]);
        let r = cli.r.to_randomization().unwrap();
        assert_eq!(r.gain_scale, Some([0.6, 1.4]));
        assert_eq!(r.solver_iterations, Some([2, 8]));
        assert_eq!(r.ground_friction, None);
        let one = Cli::parse_from(["x", "--randomize-friction", "0.5"]);
        let e = one.r.to_randomization().unwrap_err().to_string();
        assert!(e.contains("--randomize-friction"), "{e}");
        let backwards = Cli::parse_from(["x", "--randomize-gains", "1.4,0.6"]);
        assert!(backwards.r.to_randomization().is_err());
    }

    /// `--bfm` and `--random-bfm` exclude each other (the group), and `--prompt` alone means
    /// `--prompt task`.
    #[test]
    fn the_bfm_source_is_one_of_two_and_a_bare_prompt_is_the_task_prompt() {
        use clap::Parser;
        #[derive(Parser)]
        struct Cli {
            #[command(flatten)]
            bfm: BfmArgs,
            #[arg(long, value_enum, num_args = 0..=1, default_missing_value = "task")]
            prompt: Option<PromptChoice>,
        }
        assert!(Cli::try_parse_from(["x", "--bfm", "a", "--random-bfm"]).is_err());
        let c = Cli::parse_from(["x", "--random-bfm", "--prompt"]);
        assert!(c.bfm.random_bfm && c.bfm.bfm.is_none());
        assert_eq!(c.prompt, Some(PromptChoice::Task));
        let c = Cli::parse_from(["x", "--prompt", "none", "--bfm", "b"]);
        assert_eq!(c.prompt, Some(PromptChoice::Off));
        assert_eq!(c.bfm.bfm, Some(PathBuf::from("b")));
        let c = Cli::parse_from(["x", "--prompt", "--bfm", "b"]);
        assert_eq!(c.prompt, Some(PromptChoice::Task));
        let e = BfmArgs::default()
            .load(&CharacterModel::default_humanoid(), 0, false)
            .unwrap_err();
        assert!(e.to_string().contains("--bfm PATH is required"), "{e}");
    }
}
