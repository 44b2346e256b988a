//! The `train` command: PPO of a task encoder through the frozen BFM on a simulator task (or the
//! fine-tune and from-scratch baselines), with a JSON-lines log and the encoder saved after every
//! update in the runtime's task-encoder format, a learning-curve PNG (`curve.png`) at the end,
//! plus a training checkpoint
//! (`checkpoint.safetensors`, see [`crate::checkpoint`]) from which `--resume` continues. With
//! `--eval-every N` the policy is also scored under the paper's protocol every `N` updates
//! (`curve.jsonl`, [`crate::eval::curve`]).
//!
//! On resume the optimiser, critic, normalisers, generator and counts continue exactly; the
//! simulator state is not checkpointed, so every environment starts a fresh episode (seeded from
//! the run's seed and the update count, so a resumed run does not replay the first episodes).

use std::io::Write;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use tasktokens_runtime::config::BfmConfig;
use tasktokens_runtime::format::Weight;
use tasktokens_runtime::{BfmFile, TaskEncoderFile};

use crate::checkpoint;
use crate::cli::args::{BfmArgs, EnvArgs, PromptChoice};
use crate::eval::curve::{CurveArgs, CurveWriter};
use crate::eval::{EvalOptions, PROTOCOL_EPISODE_STEPS};
use crate::ppo::imitate::{imitate_prompt, ImitateConfig};
use crate::ppo::policy::mean_prompt_token;
use crate::ppo::{
    FrozenBfmPolicy, MlpPolicy, Policy, Ppo, PpoConfig, TaskTokensPolicy, UpdateStats, VecEnv as _,
};
use crate::run_record::{EncoderNormRecord, EncoderProvenance, ImitateRecord, RunRecord};
pub use crate::run_record::{Method, TokenStart};
use crate::sim::adaptive_starts::AdaptiveStartsConfig;
use crate::sim::tasks::{TaskKind, Track, TrackConfig, DEFAULT_MAX_DRIFT};
use crate::sim::vec_env::{StartPose, VecEnvConfig};
use crate::sim_env::SimTaskEnv;
use tasktokens_runtime::config::PoseInput;

/// Observation fields of the MLP policy (from-scratch baseline and pretraining expert): the
/// self observation and the translation-invariant task observation (an MLP has no input
/// normalisation, so world coordinates would grow without bound as the character walks).
pub const MLP_INPUTS: [&str; 2] = ["self_obs", crate::sim_env::TASK_OBS];

/// The MLP policy for an environment's fields; where the task authors a reference action
/// (Goals with the reference gait) the MLP's output is added to it.
pub fn mlp_policy(
    spec: &crate::ppo::ObsSpec,
    widths: &[usize],
    action_size: usize,
    log_sigma: f32,
    seed: u64,
) -> Result<MlpPolicy> {
    let policy = MlpPolicy::new(spec, &MLP_INPUTS, widths, action_size, log_sigma, seed)?;
    match spec.index(crate::sim_env::REFERENCE_ACTION) {
        Some(_) => policy.with_offset(spec, crate::sim_env::REFERENCE_ACTION),
        None => Ok(policy),
    }
}

/// The MLP hidden widths a from-scratch training checkpoint records.
pub fn mlp_widths_of(meta: &checkpoint::CheckpointMeta) -> Result<Vec<usize>> {
    RunRecord::of_checkpoint(meta)?
        .mlp_widths
        .context("the checkpoint records no `mlp_widths` (not a from-scratch MLP run?)")
}

/// The actor of the from-scratch MLP checkpoint at `path` (`meta`: its metadata) on the
/// fields of `spec`: built to the widths its record names, its weights loaded.
pub fn load_mlp_actor(
    spec: &crate::ppo::ObsSpec,
    meta: &checkpoint::CheckpointMeta,
    path: &std::path::Path,
    action_size: usize,
    log_sigma: f32,
) -> Result<MlpPolicy> {
    let policy = mlp_policy(spec, &mlp_widths_of(meta)?, action_size, log_sigma, 0)?;
    checkpoint::load_actor(&policy.trainable(), path)?;
    Ok(policy)
}

/// Arguments of `tasktokens train`.
#[derive(clap::Args, Clone, Debug)]
pub struct TrainArgs {
    /// Task: direction, steering, reach, strike or long_jump.
    #[arg(long, default_value = "direction")]
    pub task: String,
    /// What is trained: a task encoder through the frozen BFM, or one of the paper's baselines.
    #[arg(long, value_enum, default_value_t = Method::TaskTokens)]
    pub method: Method,
    /// The frozen BFM (`--method from-scratch` needs none: its observations follow a random
    /// compact BFM's configuration).
    #[command(flatten)]
    pub bfm: BfmArgs,
    /// With `--method fine-tune`: the BFM weights' learning rate (default: the encoder's
    /// `--actor-lr`). It keeps its ratio to the encoder's when an adaptive schedule changes that.
    #[arg(long)]
    pub bfm_lr: Option<f64>,
    /// Differentiate the actor with candle's autograd instead of the hand-written pass (through
    /// the frozen BFM, through every BFM weight with `--method fine-tune`, or the MLP with
    /// `--method from-scratch`): the reference the hand-written passes are tested against;
    /// through the frozen BFM about 13x slower to learn, fine-tuning 3x (docs/RESULTS.md).
    #[arg(long)]
    pub autograd: bool,
    /// With `--method from-scratch`: start the MLP from another from-scratch run's checkpoint (same
    /// widths; inputs it lacked, appended to the task observation, start at zero weight). The
    /// critic and the optimiser start fresh. With `--resume` the run's own checkpoint wins.
    #[arg(long)]
    pub init_actor: Option<PathBuf>,
    /// `--prompt` (or `--prompt task`): also feed the task's joint-conditioning prompt to the
    /// BFM's target-pose tokens (the paper's "+ J.C." rows: Task Tokens with the prompt). Needs a
    /// BFM with target-pose tokens; not with `--method from-scratch`.
    #[arg(
        long,
        value_enum,
        default_value_t = PromptChoice::Off,
        num_args = 0..=1,
        default_missing_value = "task"
    )]
    pub prompt: PromptChoice,
    /// A text embedding (JSON array of the BFM's text input size, e.g. a CLIP embedding of the
    /// task's text prompt) fed as the text token while the task's prompt has a text (Strike near
    /// the box). Not with `--method from-scratch`.
    #[arg(long)]
    pub text_embedding: Option<PathBuf>,
    /// Hidden widths of the MLP policy of `--method from-scratch` (the paper's: 1024,1024,512).
    #[arg(long, value_delimiter = ',', default_value = "1024,1024,512")]
    pub mlp_widths: Vec<usize>,
    /// Task encoder hidden widths (the last layer to d_model is added). Default 256,256 (the
    /// bundled encoders'): an encoder of 512,512,512 costs more to train than the BFM pass.
    #[arg(long, value_delimiter = ',', default_value = "256,256")]
    pub encoder_widths: Vec<usize>,
    /// The current-pose part of the task encoder's input (the authors' `current_pose_obs_type`):
    /// `root_head_coords` (world xyz of root and head, the paper's), `root_head_heights` (their
    /// z) or `heading_coords` (root z, head - root in the heading frame). Saved in the encoder.
    #[arg(long, value_parser = parse_pose_input, default_value = "root_head_coords")]
    pub pose_input: PoseInput,
    /// How the task encoder normalises its input: `running` statistics over every rollout (the
    /// authors' `MLP_WithNorm`), saved in the encoder, or `fixed` at the initial identity.
    #[arg(long, value_enum, default_value_t = EncoderNorm::Running)]
    pub encoder_norm: EncoderNorm,
    /// With `--encoder-norm running`: the clamp of the normalised input, saved in the encoder
    /// (0: none, as the authors').
    #[arg(long, default_value_t = 5.0)]
    pub encoder_obs_clamp: f32,
    /// Where the task encoder's output starts. `prompt`: its last bias is shifted to the mean
    /// of the BFM's embedded joint-conditioning prompt tokens of this task (visible ones, over
    /// the first observations of the environments), so the new token starts where the frozen
    /// model reads tokens (a task whose prompt is empty, Long Jump, starts at random).
    /// `random`: the freshly initialised MLP's output alone (the paper's start; our BFM nearly
    /// ignores such a token, docs/RESULTS.md "Where a task token starts"). `imitate`: the prompt
    /// start, then fitted so that the BFM acts under the token as it acts under the task's
    /// prompt (`--imitate-*`; its environment steps come before PPO's and are reported apart;
    /// with `--method fine-tune` the BFM is frozen while the token imitates, then trained).
    #[arg(long, value_enum, default_value_t = TokenStart::Prompt)]
    pub token_start: TokenStart,
    /// With `--token-start imitate`: rounds of imitating the prompt (each one rollout of
    /// `--horizon` steps in `--num-envs` separate environments, then `--imitate-epochs` passes).
    /// Default 20.
    #[arg(long)]
    pub imitate_rounds: Option<usize>,
    /// With `--token-start imitate`: passes over each round's samples. Default 4.
    #[arg(long)]
    pub imitate_epochs: Option<usize>,
    /// With `--token-start imitate`: Adam's learning rate for the imitation. Default 1e-3.
    #[arg(long)]
    pub imitate_lr: Option<f64>,
    /// Number of PPO updates.
    #[arg(long, default_value_t = 20)]
    pub updates: u64,
    /// Strength of the virtual assistant (0 off, 1 full) on tasks that define one (Goals): it
    /// holds the pelvis upright and pulls it towards the goal velocity, a curriculum aid for
    /// pretraining an expert that lowers it run by run (`--resume` with a smaller value; it is
    /// not part of the checkpoint's settings). Never used by `eval`.
    #[arg(long, default_value_t = 0.0)]
    pub assist: f32,
    /// With `--task track`: the motion files to track (`*.motion.safetensors`, e.g. from
    /// `tasktokens motion import`) instead of the bundled clips; recorded in the checkpoint,
    /// where `pretrain distill` and `--resume` find them.
    #[arg(long, value_delimiter = ',', num_args = 1..)]
    pub motions: Vec<PathBuf>,
    /// With `--task track`: relative chances of clips at a reset, `NAME=WEIGHT` (comma
    /// separated; a clip's mirror image gets its weight; the others keep theirs, e.g.
    /// `kick=4,punch=4,jump=4`); recorded in the checkpoint.
    #[arg(long, value_delimiter = ',', value_parser = parse_clip_weight)]
    pub clip_weights: Vec<(String, f32)>,
    /// With `--task track`: control steps ahead of the reference pose whose joint angles the
    /// expert's action adds to (1: the next step's; 3 leads the PD's 0.1-s lag); recorded.
    #[arg(long, default_value_t = 1)]
    pub reference_lead: usize,
    /// With `--task track`: the drift of a body from its reference that ends an episode (m;
    /// ProtoMotions trains its tracker at 0.25); recorded, and followed by `pretrain distill`.
    #[arg(long, default_value_t = DEFAULT_MAX_DRIFT)]
    pub max_drift: f32,
    /// With `--task track`: start episodes more often just before where they fail (each
    /// clip's failure rate per quarter second, half the starts still as without;
    /// `sim::adaptive_starts`); recorded. The statistics start afresh with `--resume`.
    #[arg(long)]
    pub adaptive_starts: bool,
    /// With `--task track`: the share of resets into a clip with a searched path (`motion
    /// targets`; the bundled kick, punch and jump) that start on that path instead of in the
    /// reference's state; recorded.
    #[arg(long, default_value_t = 0.0, value_parser = parse_share::<f32>)]
    pub path_starts: f32,
    /// The best checkpoint by a periodic whole-clip evaluation (`--keep-best`).
    #[command(flatten)]
    pub keep: KeepBestArgs,
    /// The learning curve under the paper's protocol (`--eval-every`).
    #[command(flatten)]
    pub curve: CurveArgs,
    /// Output folder: `encoder.safetensors`, `checkpoint.safetensors` and `log.jsonl` (and
    /// `curve.jsonl` with `--eval-every`).
    #[arg(long, default_value = "runs/train")]
    pub out: PathBuf,
    /// Continue the run in `--out` from its `checkpoint.safetensors` until `--updates` updates
    /// in all (the log is appended to; the environments restart with fresh episodes).
    #[arg(long)]
    pub resume: bool,
    /// The environments: how many, how long an episode, the character, the randomisation.
    #[command(flatten)]
    pub env: EnvArgs,
    /// PPO settings.
    #[command(flatten)]
    pub ppo: PpoConfig,
}

/// How the task encoder's input is normalised ([`TrainArgs::encoder_norm`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum EncoderNorm {
    /// Running mean and variance over every rollout's inputs.
    Running,
    /// The encoder file's initial statistics (identity), as encoders before the option.
    Fixed,
}

fn parse_pose_input(s: &str) -> std::result::Result<PoseInput, String> {
    PoseInput::parse(s).ok_or_else(|| {
        format!(
            "`{s}` is not one of {}",
            PoseInput::ALL.map(PoseInput::name).join(", ")
        )
    })
}

fn log_line(log: &mut std::fs::File, s: &UpdateStats) -> Result<()> {
    writeln!(log, "{}", serde_json::to_string(s)?)?;
    Ok(())
}

/// Drops the log lines of updates after `updates` (written before a kill, not checkpointed).
fn truncate_log(path: &std::path::Path, updates: u64) -> Result<()> {
    let Ok(text) = std::fs::read_to_string(path) else {
        return Ok(());
    };
    let kept: String = text
        .lines()
        .filter(|l| serde_json::from_str::<UpdateStats>(l).is_ok_and(|s| s.update <= updates))
        .map(|l| format!("{l}\n"))
        .collect();
    tasktokens_runtime::format::write_atomically(path, kept.as_bytes())?;
    Ok(())
}

/// Opens a run's JSON-lines log: appended to when resuming, else started afresh.
pub fn open_log(path: &std::path::Path, resume: bool) -> Result<std::fs::File> {
    std::fs::OpenOptions::new()
        .create(true)
        .write(true)
        .append(resume)
        .truncate(!resume)
        .open(path)
        .with_context(|| format!("opening {}", path.display()))
}

/// Path of the training checkpoint in an output folder.
pub fn checkpoint_path(out: &std::path::Path) -> PathBuf {
    out.join("checkpoint.safetensors")
}

fn run_loop<P: Policy>(
    ppo: &mut Ppo<P>,
    env: &mut SimTaskEnv,
    args: &TrainArgs,
    record: RunRecord,
    mut curve: Option<Learning<'_>>,
    mut after_update: impl FnMut(&Ppo<P>) -> Result<()>,
) -> Result<()> {
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let ckpt = checkpoint_path(&args.out);
    if args.resume {
        let meta = checkpoint::load(ppo, &ckpt)?;
        let recorded =
            RunRecord::of_checkpoint(&meta).with_context(|| ckpt.display().to_string())?;
        if recorded != record {
            bail!(
                "{} was written by a different run (settings that differ: {}); it recorded {}, this run is {}",
                ckpt.display(),
                recorded.differences(&record).join(", "),
                meta.extra,
                record.to_json()?
            );
        }
        if meta.config != ppo.config {
            println!("note: PPO settings differ from the checkpoint's; using this command's");
        }
        if let Some(lr) = meta.actor_lr.filter(|lr| *lr != ppo.actor_lr) {
            println!(
                "note: the actor's learning rate starts at {} (--actor-lr; --kl-target {:?}), not at the checkpoint's {lr}",
                ppo.actor_lr, ppo.config.kl_target
            );
        }
        println!(
            "resumed from {} at update {} ({} env steps); environments restart with fresh episodes",
            ckpt.display(),
            ppo.updates,
            ppo.env_steps
        );
    }
    let log_path = args.out.join("log.jsonl");
    if args.resume {
        truncate_log(&log_path, ppo.updates)?;
    }
    let mut log = open_log(&log_path, args.resume)?;
    let start = Instant::now();
    let first_steps = ppo.env_steps;
    let (mut sim_s, mut learn_s, mut eval_s) = (0.0, 0.0, 0.0);
    if let Some(c) = curve.as_mut() {
        eval_s += c.point(ppo, args.updates)?;
    }
    while ppo.updates < args.updates {
        let s = ppo.iteration(env)?;
        sim_s += s.rollout_seconds;
        learn_s += s.learn_seconds;
        log_line(&mut log, &s)?;
        after_update(ppo)?;
        checkpoint::save(ppo, &ckpt, record.to_json()?)?;
        if let Some(c) = curve.as_mut() {
            eval_s += c.point(ppo, args.updates)?;
        }
        println!(
            "update {:4}  steps {:8}  {:6.0} steps/s  reward {:.4}  episodes {:4}  success {:.2}  kl {:.4}  clip {:.3}  ev {:.2}",
            s.update,
            s.env_steps,
            (s.env_steps - first_steps) as f64 / start.elapsed().as_secs_f64(),
            s.mean_reward,
            s.episodes,
            s.success_rate,
            s.approx_kl,
            s.clip_fraction,
            s.explained_variance
        );
        if let Some(starts) = env.adaptive_starts().filter(|_| s.update % 25 == 0) {
            let top: Vec<String> = starts
                .top(4)
                .into_iter()
                .map(|c| {
                    format!(
                        "{} {:.2}-{:.2} s {:.1}% ({:.1} fails/s)",
                        c.group,
                        c.seconds[0],
                        c.seconds[1],
                        100.0 * c.chance,
                        c.hazard / crate::sim::tasks::CONTROL_DT
                    )
                })
                .collect();
            println!("  most drawn starts: {}", top.join(", "));
        }
    }
    drop(log);
    let curve_png = args.out.join("curve.png");
    let named = crate::export::NamedLog {
        name: args.task.clone(),
        path: log_path.clone(),
    };
    crate::export::learning_curve_png(&[named], &curve_png)?;
    println!("learning curve: {}", curve_png.display());
    let total = start.elapsed().as_secs_f64();
    let imitated = record
        .imitate
        .map(|i| i.env_steps)
        .map_or(String::new(), |n| {
            format!(" after {n} steps of imitating the prompt")
        });
    let evaluated = match curve {
        Some(_) => format!(
            ", evaluating the learning curve {eval_s:.1} s ({})",
            args.out.join(crate::eval::curve::CURVE_FILE).display()
        ),
        None => String::new(),
    };
    println!(
        "done: {} updates, {} env steps{imitated} ({} this session in {total:.1} s); rollout (simulation + policy forward) {sim_s:.1} s, learning {learn_s:.1} s ({:.0}% of wall time){evaluated}",
        ppo.updates,
        ppo.env_steps,
        ppo.env_steps - first_steps,
        100.0 * learn_s / total.max(1e-9)
    );
    Ok(())
}

/// A run's learning curve ([`CurveWriter`]) with the BFM configuration it evaluates under.
struct Learning<'a> {
    writer: CurveWriter,
    config: &'a BfmConfig,
}

impl Learning<'_> {
    /// Scores the policy where the curve takes a point at its update (printing it); the
    /// seconds it took.
    fn point<P: Policy>(&mut self, ppo: &Ppo<P>, last_update: u64) -> Result<f64> {
        if !self.writer.due(ppo.updates, last_update) {
            return Ok(0.0);
        }
        let t = Instant::now();
        let p = self
            .writer
            .record(&ppo.policy, self.config, ppo.updates, ppo.env_steps)?;
        let s = t.elapsed().as_secs_f64();
        println!(
            "  protocol at update {}: success {:.1}% [{:.1}, {:.1}] of {} {}s, strict {:.1}%, return {:.1} ({s:.1} s)",
            p.update,
            100.0 * p.success.rate,
            100.0 * p.success.interval[0],
            100.0 * p.success.interval[1],
            p.success.count,
            p.unit,
            100.0 * p.strict_episode.rate,
            p.mean_return
        );
        Ok(s)
    }
}

/// `--keep-best` of a tracking expert's run (`train`, `pretrain expert`) or a student's
/// (`pretrain distill`).
#[derive(clap::Args, Clone, Debug)]
pub struct KeepBestArgs {
    /// With `--task track` and the from-scratch MLP (or `pretrain distill` of tracking
    /// experts): every this many updates (iterations), score the actor (the student, under
    /// the full-body prompt) on `--keep-best-episodes` whole episodes of each clip at each
    /// `--keep-best-warps` (from its start, as `examples/track_eval` plays them) and keep the
    /// best so far as `best.safetensors`, its scores in `best.json` (0: off). Not recorded: it
    /// does not change the training.
    #[arg(long, default_value_t = 0)]
    pub keep_best: u64,
    /// See `--keep-best`.
    #[arg(long, default_value_t = 32)]
    pub keep_best_episodes: usize,
    /// The time warps each clip is scored at (comma-separated, each above 0; 1: as recorded),
    /// every one an entry of the score (`CLIP`, or `CLIP@WARP` at another warp). Training draws
    /// 0.75-1.3: a checkpoint that keeps the recorded clip on its searched path alone may lose
    /// it at another warp. Not recorded: give the same list on `--resume` (a best scored on
    /// other entries is refused). Each warp costs one more set of episodes.
    #[arg(long, value_delimiter = ',', default_value = "1")]
    pub keep_best_warps: Vec<f32>,
}

impl KeepBestArgs {
    /// The keeper these flags ask for, scoring `track`'s clips and keeping the best in `dir`
    /// (none at `--keep-best 0`); `track` is `None` where the run tracks no clips, which
    /// `--keep-best` refuses.
    pub fn keeper(
        &self,
        track: Option<&TrackConfig>,
        dir: &std::path::Path,
        resume: bool,
    ) -> Result<Option<crate::track_score::KeepBest>> {
        if self.keep_best == 0 {
            return Ok(None);
        }
        let Some(track) = track else {
            bail!("--keep-best: the expert does not track clips");
        };
        let k = crate::track_score::KeepBest::new(
            self.keep_best,
            self.keep_best_episodes,
            &self.keep_best_warps,
            track,
            dir,
            resume,
        )?;
        Ok(Some(k))
    }
}

/// A share from 0 to 1 (`--path-starts`, `--expert-floor`, `--visible-probability`).
pub(crate) fn parse_share<T>(s: &str) -> std::result::Result<T, String>
where
    T: std::str::FromStr + PartialOrd + From<f32>,
    T::Err: std::fmt::Display,
{
    let v: T = s.trim().parse().map_err(|e: T::Err| e.to_string())?;
    if !(v >= T::from(0.0) && v <= T::from(1.0)) {
        return Err("a share from 0 to 1".into());
    }
    Ok(v)
}

/// `NAME=WEIGHT` of `--clip-weights`.
pub(crate) fn parse_clip_weight(s: &str) -> std::result::Result<(String, f32), String> {
    let (name, w) = s
        .split_once('=')
        .ok_or_else(|| format!("`{s}`: expected NAME=WEIGHT"))?;
    let w: f32 = w
        .trim()
        .parse()
        .map_err(|e| format!("`{s}`: weight {w:?}: {e}"))?;
    Ok((name.trim().to_string(), w))
}

/// The Track clips of `--motions` (the bundled ones when empty) with `--clip-weights`, both
/// written to `record`; `None` when neither is given (the task's defaults).
fn track_motions(
    paths: &[PathBuf],
    weights: &[(String, f32)],
    record: &mut RunRecord,
) -> Result<Option<TrackConfig>> {
    if !paths.is_empty() {
        record.motions = Some(paths.to_vec());
    }
    if !weights.is_empty() {
        // One entry per clip (the last given wins), by name: the record does not depend on
        // the flag's order.
        let by_name: std::collections::BTreeMap<&str, f32> =
            weights.iter().map(|(n, w)| (n.as_str(), *w)).collect();
        record.clip_weights = Some(
            by_name
                .into_iter()
                .map(|(n, w)| (n.to_string(), w))
                .collect(),
        );
    }
    recorded_motions(record)
}

/// Fails, naming the clip, where a clip of `recorded` (name to content hash) is missing from
/// `now` or differs there: a tracker trained on one version of a clip would go on with another.
pub fn check_clip_hashes(
    recorded: &std::collections::BTreeMap<String, String>,
    now: &std::collections::BTreeMap<String, String>,
) -> Result<()> {
    for (name, hash) in recorded {
        match now.get(name) {
            None => bail!("the run was trained on the clip `{name}`, which this run lacks"),
            Some(h) if h != hash => bail!(
                "the clip `{name}` differs from the one the run was trained on (content hash {} against {}): regenerated or re-imported since",
                &h[..12.min(h.len())],
                &hash[..12.min(hash.len())]
            ),
            Some(_) => {}
        }
    }
    Ok(())
}

/// The Track clips a run's record holds (`motions`, `clip_weights`), or `None` for the
/// bundled ones at their default chances.
pub fn recorded_motions(record: &RunRecord) -> Result<Option<TrackConfig>> {
    let mut track = match &record.motions {
        None if record.clip_weights.is_none()
            && record.reference_lead.is_none()
            && record.max_drift.is_none()
            && record.path_starts.is_none() =>
        {
            return Ok(None)
        }
        None => TrackConfig::default(),
        Some(paths) => TrackConfig::from_files(paths)
            .context("the motion files this expert was trained on (recorded in its checkpoint)")?,
    };
    if let Some(weights) = &record.clip_weights {
        track = track.with_clip_weights(weights).context("--clip-weights")?;
    }
    if let Some(lead) = record.reference_lead {
        track.reference_lead = lead;
    }
    if let Some(drift) = record.max_drift {
        track.max_drift = drift;
    }
    if let Some(share) = record.path_starts {
        track.path_starts = share;
    }
    Ok(Some(track))
}

/// The environments of `cfg`; a Track task plays `motions` when given.
pub fn task_env(
    cfg: VecEnvConfig,
    config: &BfmConfig,
    motions: Option<&TrackConfig>,
) -> Result<SimTaskEnv> {
    match motions {
        Some(track) if cfg.task == TaskKind::Track => {
            SimTaskEnv::with_tasks(cfg, config, &|_| Box::new(Track::new(track.clone())))
        }
        _ => SimTaskEnv::new(cfg, config),
    }
}

/// Runs `tasktokens train`.
pub fn run(args: TrainArgs) -> Result<()> {
    let Some(task) = TaskKind::parse(&args.task) else {
        bail!(
            "unknown task `{}` (direction, steering, reach, strike, long_jump, or goals for pretraining)",
            args.task
        )
    };
    let method = args.method;
    let from_scratch = method == Method::FromScratch;
    let prompt = args.prompt.is_on();
    let character = args.env.character.load()?;
    let bfm = args.bfm.load(&character, args.ppo.seed, from_scratch)?;
    let ckpt = checkpoint_path(&args.out);
    let done = match args.resume {
        true => {
            checkpoint::read_meta(&ckpt)
                .with_context(|| format!("--resume needs {}", ckpt.display()))?
                .updates
        }
        false => 0,
    };
    if args.resume && done >= args.updates {
        println!(
            "{} already holds {done} updates (--updates {}): nothing to do",
            ckpt.display(),
            args.updates
        );
        return Ok(());
    }
    let env_seed = match args.resume {
        true => args
            .ppo
            .seed
            .wrapping_add(done.wrapping_mul(0x9E37_79B9_7F4A_7C15)),
        false => args.ppo.seed,
    };
    if args.init_actor.is_some() && !from_scratch {
        bail!("--init-actor starts the from-scratch MLP; give --method from-scratch too");
    }
    if args.bfm_lr.is_some() && method != Method::FineTune {
        bail!("--bfm-lr sets the learning rate of the BFM's weights: give --method fine-tune too");
    }
    let imitating = args.token_start == TokenStart::Imitate;
    let imitate_flags =
        args.imitate_rounds.is_some() || args.imitate_epochs.is_some() || args.imitate_lr.is_some();
    if imitate_flags && !imitating {
        bail!("--imitate-rounds, --imitate-epochs and --imitate-lr set the imitating start: give --token-start imitate too");
    }
    if imitating && (from_scratch || prompt || args.autograd) {
        bail!("--token-start imitate fits a task token to replace the prompt through the frozen BFM's hand-written pass: only with --method task-tokens or fine-tune (whose BFM then learns from the imitated token), not with --prompt or --autograd");
    }
    if prompt && from_scratch {
        bail!("--prompt feeds the BFM's target-pose tokens; the from-scratch MLP has no BFM");
    }
    let mut record = RunRecord::new(
        method,
        &args.task,
        bfm.content_hash(),
        args.env.num_envs,
        &args.encoder_widths,
    );
    record.text_embedding = args.text_embedding.clone();
    // Only recorded where given, so that the shipped humanoid's checkpoints stay resumable.
    args.env.character.record(&mut record);
    if let Some(lr) = args.bfm_lr {
        if !(lr > 0.0 && lr.is_finite()) {
            bail!("--bfm-lr must be a positive learning rate, got {lr}");
        }
        record.bfm_lr = Some(lr);
    }
    let randomization = args.env.randomize.to_randomization()?;
    record.randomization = randomization.clone();
    record.start_pose = (args.env.start_pose != StartPose::Rest).then_some(args.env.start_pose);
    if let Some(rate) = args.env.prompt_turn_rate {
        if task != TaskKind::Direction {
            bail!(
                "--prompt-turn-rate shapes Direction's prompt; this run's task is {}",
                args.task
            );
        }
        if !(rate > 0.0 && rate.is_finite()) {
            bail!("--prompt-turn-rate {rate}: degrees per second above 0");
        }
    }
    record.prompt_turn_rate = args.env.prompt_turn_rate;
    if from_scratch {
        record.mlp_widths = Some(args.mlp_widths.clone());
    }
    // Recorded only away from what runs before these options did, so that their checkpoints
    // stay resumable (with `--encoder-norm fixed`).
    if !from_scratch {
        if args.encoder_norm == EncoderNorm::Running {
            record.encoder_norm = Some(EncoderNormRecord {
                clamp: args.encoder_obs_clamp,
            });
        }
        if args.pose_input != PoseInput::default() {
            record.pose_input = Some(args.pose_input);
        }
    }
    if args.encoder_obs_clamp.is_nan() || args.encoder_obs_clamp < 0.0 {
        bail!(
            "--encoder-obs-clamp must be >= 0 (0: none), got {}",
            args.encoder_obs_clamp
        );
    }
    // Only recorded when on, so that checkpoints of runs without a prompt stay resumable.
    record.prompt = prompt;
    if !(0.0..=1.0).contains(&args.assist) {
        bail!("--assist must be in [0, 1], got {}", args.assist);
    }
    if args.assist > 0.0 && task.build().assist_velocity().is_none() {
        bail!(
            "--assist: task {} has no virtual assistant (only the pretraining Goals tasks do)",
            args.task
        );
    }
    if !args.motions.is_empty() && task != TaskKind::Track {
        bail!(
            "--motions gives the clips of the track task; this run's task is {}",
            args.task
        );
    }
    if args.reference_lead != 1 && task != TaskKind::Track {
        bail!(
            "--reference-lead sets the track task's reference action; this run's task is {}",
            args.task
        );
    }
    if args.reference_lead == 0 {
        bail!("--reference-lead must be at least 1 control step");
    }
    if args.reference_lead != 1 {
        record.reference_lead = Some(args.reference_lead);
    }
    if args.max_drift != DEFAULT_MAX_DRIFT && task != TaskKind::Track {
        bail!(
            "--max-drift sets when the track task's episodes end; this run's task is {}",
            args.task
        );
    }
    if !(args.max_drift > 0.0 && args.max_drift.is_finite()) {
        bail!("--max-drift {}: a distance above 0 m", args.max_drift);
    }
    if args.max_drift != DEFAULT_MAX_DRIFT {
        record.max_drift = Some(args.max_drift);
    }
    if !args.clip_weights.is_empty() && task != TaskKind::Track {
        bail!(
            "--clip-weights weighs the clips of the track task; this run's task is {}",
            args.task
        );
    }
    if args.adaptive_starts && task != TaskKind::Track {
        bail!(
            "--adaptive-starts draws the track task's start times; this run's task is {}",
            args.task
        );
    }
    if args.adaptive_starts {
        record.adaptive_starts = Some(AdaptiveStartsConfig::default());
    }
    if args.path_starts != 0.0 && task != TaskKind::Track {
        bail!(
            "--path-starts draws the track task's start states; this run's task is {}",
            args.task
        );
    }
    if args.path_starts != 0.0 {
        record.path_starts = Some(args.path_starts);
    }
    if args.keep.keep_best > 0 && !(from_scratch && task == TaskKind::Track) {
        bail!(
            "--keep-best scores a tracking expert (--method from-scratch --task track) on whole clips; this run is --method {} --task {}",
            method.name(),
            args.task
        );
    }
    let mut motions = track_motions(&args.motions, &args.clip_weights, &mut record)?;
    // A Track run holds its clips here (the default task's where the record names none).
    if task == TaskKind::Track {
        let track = motions.get_or_insert_with(TrackConfig::default);
        record.clip_hashes = Some(track.clip_hashes());
        if args.resume {
            let recorded = RunRecord::of_checkpoint(&checkpoint::read_meta(&ckpt)?)?;
            match &recorded.clip_hashes {
                // A run from before the record: nothing to compare, and nothing added.
                None => record.clip_hashes = None,
                // Where the clip files themselves differ, the settings' comparison names them.
                Some(old) if recorded.motions == record.motions => {
                    check_clip_hashes(old, record.clip_hashes.as_ref().expect("set above"))
                        .with_context(|| format!("--resume {}", ckpt.display()))?
                }
                Some(_) => {}
            }
        }
    }
    let env_cfg = VecEnvConfig {
        num_envs: args.env.num_envs,
        task,
        seed: env_seed,
        max_episode_steps: args.env.episode_steps,
        early_termination: true,
        pose_input: args.pose_input,
        sim: crate::sim::SimConfig {
            assist: args.assist,
            ..Default::default()
        },
        character: character.clone(),
        randomization,
        start_pose: args.env.start_pose,
        prompt_turn_rate: args.env.prompt_turn_rate.map(f32::to_radians),
        adaptive_starts: record.adaptive_starts.clone(),
    };
    if args.assist > 0.0 {
        println!("virtual assistant at strength {}", args.assist);
    }
    let text = match &args.text_embedding {
        Some(p) if from_scratch => {
            bail!(
                "--text-embedding {} feeds the BFM's text token; the from-scratch MLP has no BFM",
                p.display()
            )
        }
        Some(p) => Some(crate::sim_env::read_text_embedding(p)?),
        None => None,
    };
    let mut env = task_env(env_cfg.clone(), &bfm.config, motions.as_ref())?
        .with_prompt(prompt)?
        .with_text(text.clone())?;
    let spec = env.obs_spec();
    // The protocol's evaluation of the policy as trained: its prompt, text, pose input and
    // start, on the simulator as configured (no randomisation, no assistant).
    let curve_options = EvalOptions {
        task,
        num_envs: args.curve.eval_envs,
        games: args.curve.eval_games,
        episode_steps: PROTOCOL_EPISODE_STEPS,
        early_termination: false,
        seed: args.curve.eval_seed,
        sim: crate::sim::SimConfig::default(),
        character: character.clone(),
        prompt,
        text: text.clone(),
        ability: None,
        pose_input: args.pose_input,
        start_pose: args.env.start_pose,
        prompt_turn_rate: env_cfg.prompt_turn_rate,
        quality_envs: 0,
        pose_library: None,
    };
    let curve_writer = CurveWriter::new(&args.curve, curve_options, &args.out, args.resume, done)?;
    let curve = curve_writer.map(|writer| Learning {
        writer,
        config: &bfm.config,
    });
    let input = spec.fields[spec.index("task_input").expect("always provided")].1;
    println!(
        "task {} ({} envs, encoder input {input}), {} mode{}",
        args.task,
        args.env.num_envs,
        method.name(),
        if prompt {
            " with the joint-conditioning prompt"
        } else {
            ""
        }
    );
    if from_scratch {
        let mut policy = mlp_policy(
            &spec,
            &args.mlp_widths,
            env.action_size(),
            bfm.config.action_log_sigma,
            args.ppo.seed,
        )?;
        if args.autograd {
            policy = policy.with_autograd();
        }
        if let Some(p) = &args.init_actor {
            // Recorded either way, so that the same command with --resume continues the run
            // (whose checkpoint then holds the weights).
            record.init_actor = Some(p.clone());
            if !args.resume {
                checkpoint::load_actor_grown(&policy.trainable(), p).context("--init-actor")?;
            }
        }
        let trainable: usize = policy.trainable().iter().map(|v| v.elem_count()).sum();
        println!("trainable actor parameters: {trainable}");
        let mut ppo = Ppo::new(policy, spec, args.ppo.clone())?;
        let mut keep = args.keep.keeper(motions.as_ref(), &args.out, args.resume)?;
        if let Some(b) = keep.as_ref().and_then(|k| k.best()) {
            println!("best so far: {}", b.summary());
        }
        let record_json = record.to_json()?;
        return run_loop(&mut ppo, &mut env, &args, record, curve, |p| {
            let Some(k) = keep.as_mut() else {
                return Ok(());
            };
            let save = |path: &std::path::Path| checkpoint::save(p, path, record_json.clone());
            let score_clip = |clip: &crate::track_score::WholeClip, episodes| {
                crate::track_score::score_expert(&p.policy, clip, episodes, &character, &bfm.config)
            };
            if let Some(score) = k.after_update(p.updates, score_clip, save)? {
                let best = k.best().map_or(0, |b| b.update);
                println!("  whole clips, {}; best: update {best}", score.summary());
            }
            Ok(())
        });
    }
    let mut template = TaskEncoderFile::random_with_pose(
        &bfm,
        &args.task,
        args.pose_input,
        input,
        &args.encoder_widths,
        args.ppo.seed,
    )?;
    if args.encoder_norm == EncoderNorm::Running {
        template.config.obs_clamp =
            (args.encoder_obs_clamp > 0.0).then_some(args.encoder_obs_clamp);
    }
    template = TaskEncoderFile::new(template.config, template.weights)?;
    let start = args.token_start;
    let imitation = ImitateConfig {
        rounds: args.imitate_rounds.unwrap_or(20),
        horizon: args.ppo.horizon,
        epochs: args.imitate_epochs.unwrap_or(4),
        minibatch: args.ppo.minibatch,
        lr: args.imitate_lr.unwrap_or(1e-3),
        max_grad_norm: args.ppo.max_grad_norm,
        seed: args.ppo.seed ^ 0x5EED_1A17,
    };
    // What the imitating start did, in the checkpoint (a resume must match it) and in every
    // encoder file the run writes.
    let imitate_record = ImitateRecord {
        rounds: imitation.rounds,
        epochs: imitation.epochs,
        lr: imitation.lr,
        env_steps: imitation.env_steps(args.env.num_envs),
    };
    let mut imitated_stats = None;
    if !args.resume && start != TokenStart::Random {
        let flag = format!("--token-start {}", start.name());
        match task_prompt_token(&bfm, &env_cfg).context(flag.clone())? {
            Some(anchor) => {
                shift_last_bias(&mut template, &anchor)?;
                let norm = anchor.iter().map(|x| x * x).sum::<f32>().sqrt();
                println!("task token starts at the task's mean prompt token (norm {norm:.2})");
            }
            None if start == TokenStart::Imitate => {
                bail!(
                    "{flag}: task {} has no joint-conditioning prompt to imitate",
                    args.task
                )
            }
            None => println!(
                "{flag}: task {} shows no prompt token; the task token starts at random",
                args.task
            ),
        }
        if imitating {
            let mut imitate_env = prompted_envs(&bfm, &env_cfg, 0x1A17_A7E5)?.with_text(text)?;
            imitated_stats = imitate_start(
                &bfm,
                &mut imitate_env,
                &spec,
                &mut template,
                &imitation,
                args.encoder_norm == EncoderNorm::Running,
                &args.out,
            )?;
        }
    }
    // Recorded for the prompt starts only, so that random-start checkpoints, including those
    // from before the option existed, resume with `--token-start random`.
    if start != TokenStart::Random {
        record.token_start = Some(start);
    }
    let imitated = imitating.then_some(imitate_record);
    record.imitate = imitated;
    let provenance = EncoderProvenance {
        command: Some(std::env::args().collect::<Vec<_>>().join(" ")),
        prompt: Some(prompt),
        token_start: Some(start),
        imitate: imitated,
        start_pose: record.start_pose,
        ..EncoderProvenance::default()
    };
    template.config.provenance = provenance.to_map();
    let mut policy = TaskTokensPolicy::new(&bfm, &template, &spec, method == Method::FineTune)?;
    if args.autograd {
        policy = policy.with_autograd();
    }
    if args.encoder_norm == EncoderNorm::Running {
        policy = policy.with_running_norm()?;
        // PPO goes on from the statistics the imitation fitted under: from the identity, its
        // first update would move every normalised input, and with them the token.
        if let Some(stats) = imitated_stats {
            policy.set_input_stats(stats)?;
        }
    }
    let trainable: usize = policy.trainable().iter().map(|v| v.elem_count()).sum();
    println!("trainable actor parameters: {trainable}");
    let mut ppo = Ppo::new(policy, spec, args.ppo.clone())?;
    if let Some(lr) = args.bfm_lr {
        let scales = ppo.policy.lr_scales((lr / args.ppo.actor_lr) as f32);
        ppo.actor_opt.set_lr_scales(scales);
        println!(
            "BFM weights at learning rate {lr} (the encoder's {})",
            args.ppo.actor_lr
        );
    }
    let out = args.out.join("encoder.safetensors");
    run_loop(&mut ppo, &mut env, &args, record, curve, |p| {
        let mut f = p.policy.encoder_file(&template)?;
        f.config.provenance = EncoderProvenance {
            updates: Some(p.updates),
            env_steps: Some(p.env_steps),
            ..provenance.clone()
        }
        .to_map();
        f.save(&out)?;
        Ok(())
    })
}

/// A separate set of the environments of `env_cfg` (seed mixed with `salt`; the training ones
/// are untouched) that observes the task's prompt.
fn prompted_envs(bfm: &BfmFile, env_cfg: &VecEnvConfig, salt: u64) -> Result<SimTaskEnv> {
    let cfg = VecEnvConfig {
        seed: env_cfg.seed ^ salt,
        ..env_cfg.clone()
    };
    SimTaskEnv::new(cfg, &bfm.config)?.with_prompt(true)
}

/// The mean embedded prompt token of the task of `env_cfg` ([`mean_prompt_token`]) over the
/// first observations of a separate set of its environments.
fn task_prompt_token(bfm: &BfmFile, env_cfg: &VecEnvConfig) -> Result<Option<Vec<f32>>> {
    let mut probe = prompted_envs(bfm, env_cfg, 0x7A5C_0F5E)?;
    let obs = probe.observe()?;
    mean_prompt_token(bfm, &probe.obs_spec(), &obs)
}

/// Fits `template`'s encoder to imitate the task's prompt ([`imitate_prompt`]) in `env` (a
/// separate set of environments that observes the prompt), logging each round to
/// `imitate.jsonl` in `out`.
fn imitate_start(
    bfm: &BfmFile,
    env: &mut SimTaskEnv,
    spec: &crate::ppo::ObsSpec,
    template: &mut TaskEncoderFile,
    cfg: &ImitateConfig,
    running_norm: bool,
    out: &std::path::Path,
) -> Result<Option<crate::ppo::normalizer::RunningMeanStd>> {
    let teacher = FrozenBfmPolicy::new(bfm, &env.obs_spec())?;
    let mut student = TaskTokensPolicy::new(bfm, template, spec, false)?;
    if running_norm {
        student = student.with_running_norm()?;
    }
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let mut log = open_log(&out.join("imitate.jsonl"), false)?;
    let mut failed = Ok(());
    let steps = imitate_prompt(&mut student, &teacher, env, spec, cfg, |r| {
        println!(
            "imitate round {:3}  steps {:7}  acting {:6}  reward {:.4}  mse {:.5} -> {:.5}",
            r.round, r.env_steps, r.actor, r.reward, r.mse_first, r.mse_last
        );
        if failed.is_ok() {
            failed = writeln!(log, "{}", serde_json::json!(r)).map_err(anyhow::Error::from);
        }
    })
    .context("--token-start imitate")?;
    failed?;
    *template = student.encoder_file(template)?;
    println!("the task token imitates the prompt after {steps} environment steps (not counted in PPO's steps below)");
    Ok(student.input_stats().cloned())
}

/// Adds `shift` to the bias of the encoder's last layer (its output token).
fn shift_last_bias(encoder: &mut TaskEncoderFile, shift: &[f32]) -> Result<()> {
    let name = tasktokens_runtime::format::schema::Module::TaskEncoder
        .mlp_layer(encoder.config.widths.len() - 1)
        .bias();
    let mut bias = encoder.weights.values(&name)?.to_vec();
    if bias.len() != shift.len() {
        bail!(
            "`{name}` has {} values, the token shift {}",
            bias.len(),
            shift.len()
        );
    }
    for (b, s) in bias.iter_mut().zip(shift) {
        *b += s;
    }
    encoder
        .weights
        .insert(&name, Weight::f32(vec![bias.len()], bias));
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::run_record::Method;

    /// A Track run's recorded reference lead and drift reach the task it resumes or is
    /// distilled on; a record with neither (nor clips) keeps the default task.
    #[test]
    fn recorded_track_settings_reach_the_task() {
        let mut record = RunRecord::new(Method::FromScratch, "track", "h", 128, &[]);
        assert!(recorded_motions(&record).unwrap().is_none());
        record.reference_lead = Some(3);
        record.max_drift = Some(0.25);
        let track = recorded_motions(&record).unwrap().unwrap();
        assert_eq!((track.reference_lead, track.max_drift), (3, 0.25));
        assert_eq!(track.path_starts, 0.0);
        // Path starts alone make a record that changes the task.
        let mut record = RunRecord::new(Method::FromScratch, "track", "h", 128, &[]);
        record.path_starts = Some(0.5);
        let track = recorded_motions(&record).unwrap().unwrap();
        assert_eq!(track.path_starts, 0.5);
    }
}
