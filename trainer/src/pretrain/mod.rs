//! `tasktokens pretrain`: our own BFM by the MaskedMimic recipe, at the scale of a CPU.
//!
//! 1. `pretrain expert`: PPO of an MLP expert on the Goals task ([`crate::sim::tasks::Goals`]:
//!    stand still, or walk at a velocity while facing a heading), which sees the goal as a task
//!    observation. It is `train --method from-scratch --task goals` with this recipe's settings.
//! 2. `pretrain distill`: online distillation (DAgger) of the expert into the masked-token
//!    transformer ([`tasktokens_runtime::config::BfmConfig::compact_smpl`] on the character's
//!    skeleton). The student sees the goal only through the joint-conditioning prompt
//!    (target-pose tokens), with tokens masked at random, and is trained to reproduce the
//!    expert's action means on the states it visits itself (the expert drives a decreasing share
//!    of the environments during the first iterations). Standing goals carry no prompt, so the
//!    student learns that an empty prompt means "stand still". Several tracking experts
//!    distil into one student, each clip taught by its specialist ([`teachers`]).
//!
//! Outputs of `distill` in `--out`: `bfm.safetensors` (the runtime's BFM format, rewritten
//! atomically after every iteration, provenance in its metadata), `distill_state.safetensors`
//! (Adam moments, counters, generator: `--resume` continues from it; the sample buffer is not
//! kept, so a resumed run first refills it), `log.jsonl` (one line per iteration) and, with
//! `--keep-best`, `best.safetensors` and `best.json` (the best student so far on whole clips);
//! with `--ema`, `bfm_ema.safetensors` (the running average of the student's weights,
//! [`average`]).

use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use candle_core::{Device, Tensor, Var};
use clap::Parser;
use safetensors::tensor::{Dtype, TensorView};
use safetensors::SafeTensors;
use serde::{Deserialize, Serialize};
use tasktokens_model::Bfm;
use tasktokens_runtime::config::TokenKind;
use tasktokens_runtime::format::schema::Module;
use tasktokens_runtime::format::{write_atomically, Weight};
use tasktokens_runtime::BfmFile;

use crate::cli::args::{CharacterArgs, EnvArgs, RandomizeArgs};
use crate::ppo::adam::Adam;
use crate::ppo::policy::{overwrite, BfmFields};
use crate::ppo::rng::SplitMix;
use crate::ppo::weight_grad::WeightGradModel;
use crate::ppo::{EnginePolicy, ObsSpec, VecEnv as _};
use crate::run_record::DistillProvenance;
use crate::sim::vec_env::{SimRandomization, StartPose, VecEnvConfig};
use crate::sim_env::{TARGET_POSE, TARGET_POSE_VISIBLE};
use crate::train::TrainArgs;

pub mod average;
pub mod teachers;
use average::WeightAverage;
use teachers::{merged_track, read_experts, Teachers};

/// The two stages of pretraining.
#[derive(clap::Subcommand, Clone, Debug)]
pub enum PretrainCommand {
    /// Stage 1: PPO of the MLP expert on the Goals task.
    Expert(Box<ExpertArgs>),
    /// Stage 2: DAgger distillation of the expert into the masked-token BFM.
    Distill(Box<DistillArgs>),
    /// Write the standing clip's pose into a BFM file as the pose its characters start from
    /// (`tasktokens.standing_pose`, read by the runtime and `tt_bfm_standing_pose`). The
    /// content hash does not change: its task encoders stay compatible.
    StandingPose(StandingPoseArgs),
}

/// Arguments of `tasktokens pretrain standing-pose`.
#[derive(clap::Args, Clone, Debug)]
pub struct StandingPoseArgs {
    /// The BFM file (rewritten in place, atomically, unless `--out` is given).
    pub bfm: PathBuf,
    /// Write the result here instead.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// The character whose standing pose is written (the BFM's skeleton).
    #[command(flatten)]
    pub character: CharacterArgs,
}

/// Arguments of `tasktokens pretrain expert`.
#[derive(clap::Args, Clone, Debug)]
pub struct ExpertArgs {
    /// Output folder (as `train --out`).
    #[arg(long, default_value = "runs/expert")]
    pub out: PathBuf,
    /// PPO updates in all (4096 environment steps each).
    #[arg(long, default_value_t = 3000)]
    pub updates: u64,
    /// Seed.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Continue the run in `--out`.
    #[arg(long)]
    pub resume: bool,
    /// The expert's task.
    #[arg(long, value_enum, default_value_t = ExpertTask::Goals)]
    pub task: ExpertTask,
    /// With `--task track`: track these motion files (`*.motion.safetensors`) instead of the
    /// bundled clips (`train --motions`).
    #[arg(long, value_delimiter = ',', num_args = 1..)]
    pub motions: Vec<PathBuf>,
    /// With `--task track`: relative chances of clips at a reset (`train --clip-weights`).
    #[arg(long, value_delimiter = ',')]
    pub clip_weights: Vec<String>,
    /// With `--task track`: `train --reference-lead`.
    #[arg(long, default_value_t = 1)]
    pub reference_lead: usize,
    /// With `--task track`: `train --max-drift` (m).
    #[arg(long, default_value_t = crate::sim::tasks::DEFAULT_MAX_DRIFT)]
    pub max_drift: f32,
    /// With `--task track`: `train --adaptive-starts`.
    #[arg(long)]
    pub adaptive_starts: bool,
    /// With `--task track`: `train --path-starts`.
    #[arg(long, default_value_t = 0.0, value_parser = crate::train::parse_share::<f32>)]
    pub path_starts: f32,
    /// With `--task track`: the best checkpoint by a periodic whole-clip evaluation (`train
    /// --keep-best`).
    #[command(flatten)]
    pub keep: crate::train::KeepBestArgs,
    /// Start the actor from another expert's checkpoint (same MLP widths); input columns the
    /// other lacks (the gait's phase) start at zero weight, so the start acts as that expert
    /// plus the reference. Give it again with `--resume` (the run's checkpoint then wins).
    #[arg(long)]
    pub init_actor: Option<PathBuf>,
    /// Strength of the virtual assistant (0 off, 1 full; `train --assist`): holds the pelvis
    /// upright and pulls it towards the goal velocity. Lower it stage by stage with `--resume`.
    #[arg(long, default_value_t = 0.0)]
    pub assist: f32,
    /// The simulated character.
    #[command(flatten)]
    pub character: CharacterArgs,
    /// Simulator settings drawn per episode.
    #[command(flatten)]
    pub randomize: RandomizeArgs,
}

/// The task of `pretrain expert`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, clap::ValueEnum)]
pub enum ExpertTask {
    /// Goals (`sim::tasks::Goals`): stand still, or walk at a velocity while facing a
    /// heading; the expert of the bundled BFM.
    #[default]
    Goals,
    /// Goals with the procedural reference gait (`goals_gait`): the expert observes the gait's
    /// phase, adds the gait's joint angles to its output and is rewarded for tracking its leg
    /// pitch angles.
    #[value(alias = "goals_gait")]
    GoalsGait,
    /// The tracking expert of the motion-capture BFM: the Track task on the bundled clips (walk,
    /// run, the walking turns, kick, punch, jump; `DEFAULT_TRACK_CLIPS`) or `--motions`, and
    /// their mirror images, time-warped 0.75-1.3x (reference-state starts, the reference's
    /// joint angles added to the output, PHC's reward, episodes end at 0.5 m drift).
    Track,
}

impl ExpertTask {
    /// The task's name for `train --task`.
    pub fn train_task(self) -> &'static str {
        match self {
            ExpertTask::Goals => "goals",
            ExpertTask::GoalsGait => "goals_gait",
            ExpertTask::Track => "track",
        }
    }
}

impl ExpertArgs {
    /// The `train` arguments of this recipe: a 256-256 MLP and critic, 128 environments x 32
    /// steps per update, 4 epochs of 1024-sample minibatches, actor learning rate 3e-5 (the
    /// expert's fixed sigma of e^-2.9 makes larger steps overshoot: clip fractions above 0.3).
    pub fn train_args(&self) -> TrainArgs {
        #[derive(Parser)]
        struct Wrapper {
            #[command(flatten)]
            args: TrainArgs,
        }
        let (updates, seed) = (self.updates.to_string(), self.seed.to_string());
        let out = self.out.to_string_lossy().into_owned();
        let mut argv = vec![
            "train",
            "--method",
            "from-scratch",
            "--task",
            self.task.train_task(),
            "--mlp-widths",
            "256,256",
            "--critic-widths",
            "256,256",
            "--num-envs",
            "128",
            "--horizon",
            "32",
            "--minibatch",
            "1024",
            "--epochs",
            "4",
            "--actor-lr",
            "3e-5",
            "--critic-lr",
            "3e-4",
            "--updates",
            &updates,
            "--seed",
            &seed,
            "--out",
            &out,
        ];
        if self.resume {
            argv.push("--resume");
        }
        let init = self
            .init_actor
            .as_ref()
            .map(|p| p.to_string_lossy().into_owned());
        if let Some(p) = &init {
            argv.extend(["--init-actor", p]);
        }
        let assist = self.assist.to_string();
        argv.extend(["--assist", &assist]);
        let motions: Vec<String> = self
            .motions
            .iter()
            .map(|p| p.to_string_lossy().into_owned())
            .collect();
        if !motions.is_empty() {
            argv.push("--motions");
            argv.extend(motions.iter().map(String::as_str));
        }
        let weights = self.clip_weights.join(",");
        if !weights.is_empty() {
            argv.extend(["--clip-weights", &weights]);
        }
        let lead = self.reference_lead.to_string();
        argv.extend(["--reference-lead", &lead]);
        let drift = self.max_drift.to_string();
        argv.extend(["--max-drift", &drift]);
        if self.adaptive_starts {
            argv.push("--adaptive-starts");
        }
        let path_starts = self.path_starts.to_string();
        argv.extend(["--path-starts", &path_starts]);
        let mut args = Wrapper::parse_from(argv).args;
        args.keep = self.keep.clone();
        args.env.character = self.character.clone();
        args.env.randomize = self.randomize.clone();
        args
    }
}

/// Arguments of `tasktokens pretrain distill`.
#[derive(clap::Args, Clone, Debug)]
pub struct DistillArgs {
    /// The expert's training checkpoint (`pretrain expert`'s `checkpoint.safetensors`). Give
    /// several tracking experts (`--expert ALL KICK PUNCH`) to distil them into one student:
    /// it plays every clip of any of them, each clip taught by the expert trained on the fewest
    /// clips that include it (`pretrain::teachers`).
    #[arg(long, num_args = 1.., required = true)]
    pub expert: Vec<PathBuf>,
    /// With tracking experts: relative chances of clips at a reset, as NAME=WEIGHT,... (a
    /// clip's mirror image shares its weight; unnamed clips keep the experts' weights).
    /// May change on `--resume` (a curriculum), as may `--expert`.
    #[arg(long, value_delimiter = ',', value_parser = crate::train::parse_clip_weight)]
    pub clip_weights: Vec<(String, f32)>,
    /// With tracking experts: the share of resets within a clip's searched path that start on
    /// it (`train --path-starts`); default the share the broadest expert was trained with.
    #[arg(long, value_parser = crate::train::parse_share::<f32>)]
    pub path_starts: Option<f32>,
    /// Output folder: `bfm.safetensors`, `distill_state.safetensors`, `log.jsonl`.
    #[arg(long, default_value = "runs/bfm")]
    pub out: PathBuf,
    /// Distillation iterations in all.
    #[arg(long, default_value_t = 300)]
    pub iterations: u64,
    /// Steps per environment per iteration.
    #[arg(long, default_value_t = 32)]
    pub horizon: usize,
    /// Samples kept (the newest; DAgger's aggregated data set, bounded).
    #[arg(long, default_value_t = 32768)]
    pub buffer: usize,
    /// Minibatch size.
    #[arg(long, default_value_t = 512)]
    pub minibatch: usize,
    /// Minibatches per iteration, as a multiple of the new samples per iteration.
    #[arg(long, default_value_t = 1.0)]
    pub epochs: f64,
    /// Adam learning rate.
    #[arg(long, default_value_t = 3e-4)]
    pub lr: f64,
    /// Gradient norm clip.
    #[arg(long, default_value_t = 1.0)]
    pub max_grad_norm: f64,
    /// Iterations over which the expert's share of driving falls from 1 to `--expert-floor`
    /// (DAgger's beta).
    #[arg(long, default_value_t = 20)]
    pub expert_iterations: u64,
    /// The share of environments the expert drives after that (0: the student drives all,
    /// DAgger's end state). Above 0, the samples keep states on the expert's own path, which
    /// the student reaches only where it already follows a skill; may change on `--resume`.
    #[arg(long, default_value_t = 0.0, value_parser = crate::train::parse_share::<f64>)]
    pub expert_floor: f64,
    /// Probability that each prompt token stays visible (at least one always does).
    #[arg(long, default_value_t = 0.5, value_parser = crate::train::parse_share::<f32>)]
    pub visible_probability: f32,
    /// Steps per environment of the expert-driven warm-up rollout whose samples set the
    /// student's normalisation statistics.
    #[arg(long, default_value_t = 64)]
    pub stats_steps: usize,
    /// Seed (student initialisation, environments, masking, noise).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Continue the run in `--out`.
    #[arg(long)]
    pub resume: bool,
    /// Learn through candle's autograd instead of the hand-written pass (`ppo::weight_grad`):
    /// the reference that pass is tested against, slower (docs/RESULTS.md).
    #[arg(long)]
    pub autograd: bool,
    /// With tracking experts: the best student (with `--ema`, the best weight average) by a
    /// periodic whole-clip evaluation under the full-body prompt (`best.safetensors`).
    #[command(flatten)]
    pub keep: crate::train::KeepBestArgs,
    /// Also keep a running average of the student's trainable weights as
    /// `bfm_ema.safetensors`, keeping this share of it per iteration (0.98: about the last 50
    /// iterations); `--keep-best` then scores the average. The live weights still drive the
    /// rollouts. On `--resume` the average continues from that file (or starts at the
    /// student where there is none).
    #[arg(long)]
    pub ema: Option<f32>,
    /// The environments (the character by default the one the expert was trained on).
    #[command(flatten)]
    pub env: EnvArgs,
}

/// What one distillation iteration measured (a line of `log.jsonl`).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct DistillStats {
    /// Iteration (1-based).
    pub iteration: u64,
    /// Environment steps so far.
    pub env_steps: u64,
    /// Share of environments the expert drove.
    pub beta: f64,
    /// Mean squared error of the student's action means against the expert's (last minibatch).
    pub loss: f64,
    /// Mean reward per step of the student-driven environments (none if the expert drove all).
    pub student_reward: Option<f64>,
    /// Mean reward per step of the expert-driven environments (none if the student drove all).
    pub expert_reward: Option<f64>,
    /// Episodes that ended in this iteration (student-driven environments).
    pub student_episodes: u64,
    /// Success rate of those episodes (none if no episode ended).
    pub student_success: Option<f64>,
    /// Samples in the buffer.
    pub buffer: usize,
    /// Seconds spent in rollouts (simulation, both policies).
    pub rollout_seconds: f64,
    /// Seconds spent learning.
    pub learn_seconds: f64,
}

/// What `distill_state.safetensors` records besides Adam's moments.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
struct DistillMeta {
    iterations: u64,
    env_steps: u64,
    adam_t: u64,
    rng_state: String,
    expert: String,
    seed: u64,
    /// The simulator settings drawn per episode (absent in states from before the option).
    #[serde(default, skip_serializing_if = "SimRandomization::is_off")]
    randomization: SimRandomization,
    /// `--clip-weights` and `--path-starts` (absent in states from before the options).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    clip_weights: Vec<(String, f32)>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    path_starts: Option<f32>,
}

const STATE_KEY: &str = "tasktokens.distill_state";

/// The metadata key of `bfm_ema.safetensors` that records `--ema`.
pub const EMA_KEY: &str = "tasktokens.provenance.ema_decay";

/// Samples for the student: every observation field, the expert's action mean.
struct Buffer {
    sizes: Vec<usize>,
    fields: Vec<Vec<f32>>,
    labels: Vec<f32>,
    action: usize,
    capacity: usize,
    len: usize,
    next: usize,
}

impl Buffer {
    fn new(spec: &ObsSpec, action: usize, capacity: usize) -> Self {
        let sizes: Vec<usize> = spec.fields.iter().map(|f| f.1).collect();
        Buffer {
            fields: sizes.iter().map(|s| vec![0.0; s * capacity]).collect(),
            sizes,
            labels: vec![0.0; action * capacity],
            action,
            capacity,
            len: 0,
            next: 0,
        }
    }

    fn push(&mut self, fields: &[Vec<f32>], labels: &[f32]) {
        let rows = labels.len() / self.action;
        for r in 0..rows {
            let k = self.next;
            for (f, s) in self.sizes.iter().enumerate() {
                self.fields[f][k * s..(k + 1) * s].copy_from_slice(&fields[f][r * s..(r + 1) * s]);
            }
            let a = self.action;
            self.labels[k * a..(k + 1) * a].copy_from_slice(&labels[r * a..(r + 1) * a]);
            self.next = (self.next + 1) % self.capacity;
            self.len = (self.len + 1).min(self.capacity);
        }
    }

    /// The rows `idx` of every field and their labels.
    fn rows(&self, idx: &[usize]) -> (Vec<Vec<f32>>, Vec<f32>) {
        let gather = |values: &[f32], s: usize| {
            let mut v = Vec::with_capacity(idx.len() * s);
            for &k in idx {
                v.extend_from_slice(&values[k * s..(k + 1) * s]);
            }
            v
        };
        let fields = (self.fields.iter().zip(&self.sizes))
            .map(|(f, &s)| gather(f, s))
            .collect();
        (fields, gather(&self.labels, self.action))
    }

    /// Tensors of the rows `idx` (one per field) and their labels.
    fn batch(&self, idx: &[usize]) -> Result<(Vec<Tensor>, Tensor)> {
        let cpu = &Device::Cpu;
        let (fields, labels) = self.rows(idx);
        let out = (fields.into_iter().zip(&self.sizes))
            .map(|(v, &s)| Tensor::from_vec(v, (idx.len(), s), cpu))
            .collect::<candle_core::Result<_>>()?;
        Ok((
            out,
            Tensor::from_vec(labels, (idx.len(), self.action), cpu)?,
        ))
    }
}

/// Masks prompt tokens at random: each visible token stays visible with probability `p`, and
/// at least one does (a walking goal must stay observable).
fn mask_prompt(visible: &mut [f32], count: usize, p: f32, rng: &mut SplitMix) {
    for row in visible.chunks_mut(count) {
        let shown: Vec<usize> = (0..count).filter(|&k| row[k] > 0.5).collect();
        if shown.is_empty() {
            continue;
        }
        let keep = shown[(rng.next_u64() % shown.len() as u64) as usize];
        for &k in &shown {
            if k != keep && rng.uniform(0.0, 1.0) >= p {
                row[k] = 0.0;
            }
        }
    }
}

/// Mean and variance per column of `rows x size` values, over the rows where `take` holds.
fn column_stats(values: &[f32], size: usize, take: impl Fn(usize) -> bool) -> (Vec<f32>, Vec<f32>) {
    let mut sum = vec![0f64; size];
    let mut sq = vec![0f64; size];
    let mut n = 0f64;
    for (r, row) in values.chunks(size).enumerate() {
        if !take(r) {
            continue;
        }
        n += 1.0;
        for (j, &x) in row.iter().enumerate() {
            sum[j] += x as f64;
            sq[j] += (x as f64) * (x as f64);
        }
    }
    let n = n.max(1.0);
    let mean: Vec<f32> = sum.iter().map(|s| (s / n) as f32).collect();
    // Features that did not vary in the samples (flat terrain, fixed offsets, prompt slots the
    // warm-up never showed) get unit variance, so that a value they take at run time passes
    // at its own scale instead of being blown up (a 1e-4 floor multiplied it by 100, and a
    // student then fell under prompts whose root heading and velocity it had not seen).
    let var = sum
        .iter()
        .zip(&sq)
        .map(|(s, q)| {
            let v = (q / n - (s / n).powi(2)).max(0.0) as f32;
            if v < 1e-4 {
                1.0
            } else {
                v
            }
        })
        .collect();
    (mean, var)
}

/// Sets the student's normalisation statistics from observed samples.
fn set_statistics(file: &mut BfmFile, spec: &ObsSpec, obs: &[Vec<f32>]) -> Result<()> {
    let cfg = file.config.clone();
    let field = |name: &str| spec.index(name).map(|i| (&obs[i], spec.fields[i].1));
    let mut put = |module: Module, (mean, var): (Vec<f32>, Vec<f32>)| {
        let n = mean.len();
        let names = module.stats();
        file.weights.insert(names.mean, Weight::f32(vec![n], mean));
        file.weights.insert(names.var, Weight::f32(vec![n], var));
    };
    let (self_obs, s) = field("self_obs").context("no self_obs field")?;
    put(
        Module::Token(TokenKind::State),
        column_stats(self_obs, s, |_| true),
    );
    put(Module::Decoder, column_stats(self_obs, s, |_| true));
    for t in cfg.tokens.iter().filter(|t| t.normalized) {
        let (values, visible) = match t.kind {
            TokenKind::State | TokenKind::Task => continue,
            TokenKind::TargetPose => (field(TARGET_POSE), field(TARGET_POSE_VISIBLE)),
            k => (field(k.as_str()), None),
        };
        let Some((values, _)) = values else { continue };
        let stats = match visible {
            Some((v, _)) => column_stats(values, t.input_size, |r| v[r] > 0.5),
            None => column_stats(values, t.input_size, |_| true),
        };
        put(Module::Token(t.kind), stats);
    }
    *file = BfmFile::new(file.config.clone(), file.weights.clone())?;
    Ok(())
}

fn save_state(path: &Path, opt: &Adam, meta: &DistillMeta) -> Result<()> {
    let mut bytes = Vec::new();
    for (i, (m, v)) in opt.m.iter().zip(&opt.v).enumerate() {
        for (name, t) in [(format!("m.{i}"), m), (format!("v.{i}"), v)] {
            let data: Vec<u8> = t
                .flatten_all()?
                .to_vec1::<f32>()?
                .iter()
                .flat_map(|x| x.to_le_bytes())
                .collect();
            bytes.push((name, t.dims().to_vec(), data));
        }
    }
    let views = bytes
        .iter()
        .map(|(n, s, b)| Ok((n.clone(), TensorView::new(Dtype::F32, s.clone(), b)?)))
        .collect::<Result<Vec<_>>>()?;
    let metadata = HashMap::from([(STATE_KEY.to_string(), serde_json::to_string(meta)?)]);
    write_atomically(path, &safetensors::serialize(views, Some(metadata))?)
        .with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}

fn load_state(path: &Path, opt: &mut Adam) -> Result<DistillMeta> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let st = SafeTensors::deserialize(&bytes).with_context(|| format!("in {}", path.display()))?;
    let (_, header) = SafeTensors::read_metadata(&bytes)?;
    let Some(json) = header.metadata().as_ref().and_then(|m| m.get(STATE_KEY)) else {
        bail!(
            "{} is not a distillation state (no `{STATE_KEY}`)",
            path.display()
        );
    };
    let meta: DistillMeta = serde_json::from_str(json)?;
    for i in 0..opt.m.len() {
        for (name, slot) in [
            (format!("m.{i}"), &mut opt.m[i]),
            (format!("v.{i}"), &mut opt.v[i]),
        ] {
            *slot = crate::checkpoint::f32_tensor(&st, &name, slot.dims())
                .with_context(|| format!("{} (the student's Adam moments)", path.display()))?;
        }
    }
    opt.t = meta.adam_t;
    Ok(meta)
}

/// The student: the BFM with every weight trainable, fed by the environment's fields.
struct Student {
    bfm: Bfm,
    fields: BfmFields,
}

impl Student {
    fn mean(&self, fields: &[Tensor]) -> Result<Tensor> {
        let inputs = self.fields.inputs(self.bfm.config(), fields, None)?;
        Ok(self.bfm.forward(&inputs)?.mu)
    }
}

/// Runs `tasktokens pretrain`.
pub fn run(cmd: PretrainCommand) -> Result<()> {
    match cmd {
        PretrainCommand::Expert(a) => crate::train::run(a.train_args()),
        PretrainCommand::Distill(a) => distill(*a),
        PretrainCommand::StandingPose(a) => write_standing_pose(&a),
    }
}

/// `pretrain standing-pose`: the standing clip's pose into the BFM file.
fn write_standing_pose(args: &StandingPoseArgs) -> Result<()> {
    let mut file = BfmFile::load(&args.bfm)?;
    let character = args.character.load()?;
    crate::sim_env::check_skeleton(&file.config.skeleton, &character)?;
    let pose = crate::motion::standing::standing_pose(&character)?;
    let height = pose.pelvis_height;
    file.set_standing_pose(Some(pose))?;
    let out = args.out.as_ref().unwrap_or(&args.bfm);
    file.save(out)
        .with_context(|| format!("writing {}", out.display()))?;
    println!(
        "{}: standing pose written (pelvis at {height:.4} m, {} joint angles); content hash {} unchanged",
        out.display(),
        file.config.action_size,
        &file.content_hash()[..12]
    );
    Ok(())
}

/// Stage 2: DAgger distillation of the expert into the masked-token BFM.
pub fn distill(args: DistillArgs) -> Result<()> {
    if args.minibatch == 0 || args.buffer < args.minibatch {
        bail!(
            "--buffer ({}) must hold at least one --minibatch ({}) of samples",
            args.buffer,
            args.minibatch
        );
    }
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let bfm_path = args.out.join("bfm.safetensors");
    let state_path = args.out.join("distill_state.safetensors");
    let experts = read_experts(&args.expert)?;
    let (task, record) = (experts[0].task, experts[0].record.clone());
    let experts_label = (args.expert.iter())
        .map(|p| p.display().to_string())
        .collect::<Vec<_>>()
        .join(", ");
    let character = expert_character(&args.env.character, &record)?;
    let config = crate::sim_env::compact_config(&character);
    let randomization = args.env.randomize.to_randomization()?;
    let resumed = if args.resume {
        let meta = read_state_meta(&state_path)?;
        if meta.randomization != randomization {
            bail!(
                "{} was distilled with the simulator randomisation {:?}, this run asks for {:?} (give the same --randomize-* flags)",
                state_path.display(),
                meta.randomization,
                randomization
            );
        }
        if meta.clip_weights != args.clip_weights || meta.path_starts != args.path_starts {
            println!(
                "note: the run was distilled with --clip-weights {:?} --path-starts {:?}; continuing with {:?} {:?}",
                meta.clip_weights, meta.path_starts, args.clip_weights, args.path_starts
            );
        }
        if meta.iterations >= args.iterations {
            println!(
                "{} already holds {} iterations (--iterations {}): nothing to do",
                state_path.display(),
                meta.iterations,
                args.iterations
            );
            return Ok(());
        }
        Some(meta)
    } else {
        None
    };
    let env_seed = args.seed.wrapping_add(
        resumed
            .as_ref()
            .map_or(0, |m| m.iterations.wrapping_mul(0x9E37_79B9_7F4A_7C15)),
    );
    // The expert's start pose unless this run names another (Track starts from its clips'
    // poses either way).
    let start_pose = match (args.env.start_pose, record.start_pose) {
        (StartPose::Rest, Some(recorded)) => recorded,
        (given, Some(recorded)) if given != recorded => bail!(
            "--start-pose {given:?}: the expert was trained with {recorded:?} (its checkpoint records it)"
        ),
        (given, _) => given,
    };
    let env_cfg = VecEnvConfig {
        num_envs: args.env.num_envs,
        task,
        seed: env_seed,
        max_episode_steps: args.env.episode_steps,
        character: character.clone(),
        randomization: randomization.clone(),
        start_pose,
        ..VecEnvConfig::default()
    };
    let tracks: Vec<_> = experts.iter().map(|e| e.track.as_ref()).collect();
    let mut motions = merged_track(&tracks)?;
    for note in teachers::setting_differences(&tracks) {
        println!("note: {note}");
    }
    if !args.clip_weights.is_empty() {
        let Some(track) = motions.take() else {
            bail!("--clip-weights: the expert does not track clips");
        };
        motions = Some(
            track
                .with_clip_weights(&args.clip_weights)
                .context("--clip-weights")?,
        );
    }
    if let Some(share) = args.path_starts {
        let Some(track) = motions.as_mut() else {
            bail!("--path-starts: the expert does not track clips");
        };
        track.path_starts = share;
    }
    // The flags that need no rollout are checked before any.
    if let Some(decay) = args.ema {
        average::check_decay(decay)?;
    }
    let mut keep = (args.keep.keeper(motions.as_ref(), &args.out, args.resume)?)
        .map(|k| k.scoring(args.ema.map(|_| "weight average")))
        .transpose()?;
    if let Some(b) = keep.as_ref().and_then(|k| k.best()) {
        println!("best so far: iteration {}: {}", b.update, b.entries());
    }
    let mut env = crate::train::task_env(env_cfg, &config, motions.as_ref())?.with_prompt(true)?;
    let spec = env.obs_spec();
    let action = env.action_size();
    let visible_field = spec.index(TARGET_POSE_VISIBLE).expect("prompt on");
    let prompt_count = spec.fields[visible_field].1;
    let teachers = Teachers::load(
        &experts,
        motions.as_ref(),
        &spec,
        action,
        config.action_log_sigma,
    )?;
    // Each expert teaches the clips it was trained on, not another version of them.
    if let Some(track) = &motions {
        let now = track.clip_hashes();
        for (e, expert) in experts.iter().enumerate() {
            let Some(recorded) = &expert.record.clip_hashes else {
                continue;
            };
            let taught: std::collections::BTreeMap<String, String> = (recorded.iter())
                .filter(|(name, _)| teachers.teacher_of(Some(name.as_str())).ok() == Some(e))
                .map(|(n, h)| (n.clone(), h.clone()))
                .collect();
            crate::train::check_clip_hashes(&taught, &now)
                .with_context(|| format!("--expert {}", expert.path.display()))?;
        }
    }
    if teachers.len() > 1 {
        println!("teachers of the clips:");
        for (clip, path) in teachers.routing() {
            println!("  {clip:<24} {}", path.display());
        }
    }
    // Each environment's teacher for its current clip.
    let teacher_rows = |env: &mut crate::sim_env::SimTaskEnv| -> Result<Vec<usize>> {
        let sim = env.sim();
        (0..sim.num_envs())
            .map(|i| teachers.teacher_of(sim.reference_clip(i)))
            .collect()
    };
    let sigma = config.action_log_sigma.exp();
    let mut rng = SplitMix::new(args.seed ^ 0xD1B5_4A32_D192_ED03);
    let n = args.env.num_envs;

    // The student's file: resumed, or fresh with statistics from an expert-driven warm-up.
    let mut file = if resumed.is_some() {
        let f = BfmFile::load(&bfm_path)?;
        if f.config != config {
            bail!(
                "{} has another configuration than this recipe's",
                bfm_path.display()
            );
        }
        f
    } else {
        let mut f = BfmFile::random(config.clone(), args.seed)?;
        let mut warm: Vec<Vec<f32>> = vec![Vec::new(); spec.fields.len()];
        for _ in 0..args.stats_steps {
            let obs = env.observe()?;
            let rows = teacher_rows(&mut env)?;
            let mut a = teachers.means(&spec.tensors(&obs)?, &rows)?;
            for x in &mut a {
                *x += sigma * rng.normal();
            }
            for (w, o) in warm.iter_mut().zip(obs) {
                w.extend(o);
            }
            env.step(&a)?;
        }
        set_statistics(&mut f, &spec, &warm)?;
        f
    };
    let student = Student {
        bfm: Bfm::new(&file, &Device::Cpu, true)?,
        fields: BfmFields::new(&spec, &file)?,
    };
    // The student acts through the lean engine; the candle model only learns.
    let mut actor = EnginePolicy::new(&file, &spec, n)?;
    let vars: Vec<Var> = student.bfm.vars().iter().map(|(_, v)| v.clone()).collect();
    let mut opt = Adam::new(vars, args.lr)?;
    let (mut iterations, mut env_steps) = (0u64, 0u64);
    if let Some(_m) = &resumed {
        let m = load_state(&state_path, &mut opt)?;
        if m.expert != experts_label || m.seed != args.seed {
            println!(
                "note: the run was started with --expert {} --seed {}; continuing with this command's",
                m.expert, m.seed
            );
        }
        iterations = m.iterations;
        env_steps = m.env_steps;
        rng.state = m.rng_state.parse().context("generator state")?;
        println!(
            "resumed from {} at iteration {iterations} ({env_steps} env steps); the sample buffer restarts empty",
            state_path.display()
        );
    }
    let trainable: usize = student.bfm.vars().iter().map(|(_, v)| v.elem_count()).sum();
    println!(
        "distilling {experts_label} into a compact BFM ({trainable} parameters), {n} envs x {} steps per iteration",
        args.horizon
    );

    let ema_path = args.out.join("bfm_ema.safetensors");
    let mut average = (args.ema)
        .map(|decay| {
            let names = student.bfm.vars().iter().map(|(n, _)| n.as_str());
            let resumed = resumed.as_ref().map(|m| m.iterations);
            let written_at = |f: &BfmFile| {
                DistillProvenance::from_metadata(&f.extra_metadata).map(|p| p.iterations)
            };
            WeightAverage::resume_or_start(decay, &ema_path, resumed, written_at, &file, names)
        })
        .transpose()?;
    let log_path = args.out.join("log.jsonl");
    let mut log = crate::train::open_log(&log_path, args.resume)?;
    let mut buffer = Buffer::new(&spec, action, args.buffer);
    let command = std::env::args().collect::<Vec<_>>().join(" ");
    while iterations < args.iterations {
        let beta = if args.expert_iterations == 0 {
            0.0
        } else {
            (1.0 - iterations as f64 / args.expert_iterations as f64).max(0.0)
        }
        .max(args.expert_floor);
        let expert_driven = |i: usize| ((i as f64 + 0.5) / n as f64) < beta;
        let t0 = Instant::now();
        let mut stats = DistillStats {
            iteration: iterations + 1,
            beta,
            ..Default::default()
        };
        let (mut rs, mut ns, mut re, mut ne, mut succ) = (0f64, 0u64, 0f64, 0u64, 0u64);
        for _ in 0..args.horizon {
            let mut obs = env.observe()?;
            mask_prompt(
                &mut obs[visible_field],
                prompt_count,
                args.visible_probability,
                &mut rng,
            );
            let rows = teacher_rows(&mut env)?;
            let labels = teachers.means(&spec.tensors(&obs)?, &rows)?;
            let own = actor.mean(&obs)?;
            let mut a = vec![0f32; n * action];
            for i in 0..n {
                let src = if expert_driven(i) { &labels } else { &own };
                for j in 0..action {
                    a[i * action + j] = src[i * action + j] + sigma * rng.normal();
                }
            }
            buffer.push(&obs, &labels);
            let out = env.step(&a)?;
            for i in 0..n {
                if expert_driven(i) {
                    re += out.rewards[i] as f64;
                    ne += 1;
                } else {
                    rs += out.rewards[i] as f64;
                    ns += 1;
                    if out.dones[i] {
                        stats.student_episodes += 1;
                        succ += out.successes[i] as u64;
                    }
                }
            }
        }
        env_steps += (n * args.horizon) as u64;
        stats.rollout_seconds = t0.elapsed().as_secs_f64();
        let t1 = Instant::now();
        let batches = ((n * args.horizon) as f64 * args.epochs / args.minibatch as f64)
            .ceil()
            .max(1.0) as usize;
        for _ in 0..batches {
            let idx: Vec<usize> = (0..args.minibatch)
                .map(|_| (rng.next_u64() % buffer.len as u64) as usize)
                .collect();
            let grads = if args.autograd {
                let (fields, labels) = buffer.batch(&idx)?;
                let loss = (student.mean(&fields)? - labels)?.sqr()?.mean_all()?;
                stats.loss = loss.to_scalar::<f32>()? as f64;
                loss.backward()?
            } else {
                let (fields, labels) = buffer.rows(&idx);
                let model = WeightGradModel::new(&file, student.bfm.vars(), &student.fields)?;
                let (loss, grads) = model.mse_gradients(&fields, &labels)?;
                stats.loss = loss;
                model.grad_store(grads)?
            };
            opt.step(&grads, args.max_grad_norm)?;
        }
        stats.learn_seconds = t1.elapsed().as_secs_f64();
        iterations += 1;
        stats.env_steps = env_steps;
        stats.buffer = buffer.len;
        stats.student_reward = (ns > 0).then(|| rs / ns as f64);
        stats.expert_reward = (ne > 0).then(|| re / ne as f64);
        stats.student_success =
            (stats.student_episodes > 0).then(|| succ as f64 / stats.student_episodes as f64);

        overwrite(&mut file.weights, student.bfm.vars())?;
        let mut out = BfmFile::new(config.clone(), file.weights.clone())?;
        out.extra_metadata = DistillProvenance {
            command: command.clone(),
            recipe: match teachers.len() {
                1 => format!("pretrain distill (DAgger of a {task:?} expert)"),
                k => format!("pretrain distill (DAgger of {k} {task:?} experts, one per clip)"),
            },
            experts: args.expert.clone(),
            seed: args.seed,
            iterations,
            env_steps,
        }
        .to_metadata();
        out.save(&bfm_path)?;
        actor.reload(&out)?;
        let averaged = match average.as_mut() {
            None => None,
            Some(a) => {
                a.update(&file.weights)?;
                let mut f = BfmFile::new(config.clone(), a.apply(&file.weights))?;
                f.extra_metadata = out.extra_metadata.clone();
                (f.extra_metadata).insert(EMA_KEY.to_string(), a.decay().to_string());
                f.save(&ema_path)?;
                Some(f)
            }
        };
        let meta = DistillMeta {
            iterations,
            env_steps,
            adam_t: opt.t,
            rng_state: rng.state.to_string(),
            expert: experts_label.clone(),
            seed: args.seed,
            randomization: randomization.clone(),
            clip_weights: args.clip_weights.clone(),
            path_starts: args.path_starts,
        };
        save_state(&state_path, &opt, &meta)?;
        writeln!(log, "{}", serde_json::to_string(&stats)?)?;
        println!(
            "iter {:4}  steps {:8}  beta {:.2}  loss {:.5}  reward student {:.3} expert {:.3}  episodes {:3}  success {:.2}  rollout {:.1}s learn {:.1}s",
            stats.iteration,
            env_steps,
            beta,
            stats.loss,
            stats.student_reward.unwrap_or(f64::NAN),
            stats.expert_reward.unwrap_or(f64::NAN),
            stats.student_episodes,
            stats.student_success.unwrap_or(f64::NAN),
            stats.rollout_seconds,
            stats.learn_seconds
        );
        if let Some(k) = keep.as_mut() {
            let t2 = Instant::now();
            // The average where there is one: it is what the run makes.
            let scored = averaged.as_ref().unwrap_or(&out);
            let score_clip = |clip: &crate::track_score::WholeClip, episodes| {
                crate::track_score::score_bfm(scored, clip, episodes, &character)
            };
            if let Some(score) = k.after_update(iterations, score_clip, |p| Ok(scored.save(p)?))? {
                let best = k.best().map_or(0, |b| b.update);
                println!(
                    "  whole clips ({:.0} s{}): {}; best: iteration {best}",
                    t2.elapsed().as_secs_f64(),
                    if averaged.is_some() {
                        ", the weight average"
                    } else {
                        ""
                    },
                    score.entries()
                );
            }
        }
    }
    Ok(())
}

/// The character the student is simulated on: its expert's (`--mjcf`, `--body-roles`, as its
/// checkpoint records them), which `given` (this run's flags) must not contradict.
fn expert_character(
    given: &CharacterArgs,
    record: &crate::run_record::RunRecord,
) -> Result<std::sync::Arc<crate::sim::CharacterModel>> {
    let recorded = CharacterArgs::recorded(record);
    if let (Some(g), Some(r)) = (&given.mjcf, &recorded.mjcf) {
        if g != r {
            bail!(
                "--mjcf {}: the expert was trained on {} (its checkpoint records it)",
                g.display(),
                r.display()
            );
        }
    }
    if !given.body_roles.is_empty() && given.body_roles != recorded.body_roles {
        bail!(
            "--body-roles {}: the expert was trained with {:?} (its checkpoint records it)",
            given.body_roles.join(","),
            recorded.body_roles.join(",")
        );
    }
    CharacterArgs {
        mjcf: given.mjcf.clone().or(recorded.mjcf),
        body_roles: recorded.body_roles,
    }
    .load()
}

fn read_state_meta(path: &Path) -> Result<DistillMeta> {
    let bytes =
        std::fs::read(path).with_context(|| format!("--resume needs {}", path.display()))?;
    let (_, header) = SafeTensors::read_metadata(&bytes)?;
    let Some(json) = header.metadata().as_ref().and_then(|m| m.get(STATE_KEY)) else {
        bail!(
            "{} is not a distillation state (no `{STATE_KEY}`)",
            path.display()
        );
    };
    Ok(serde_json::from_str(json)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn masking_keeps_one_visible_token_and_leaves_empty_prompts_empty() {
        let mut rng = SplitMix::new(7);
        let mut v = vec![1.0, 1.0, 1.0, 0.0, /* */ 0.0, 0.0, 0.0, 0.0];
        for _ in 0..200 {
            let mut w = v.clone();
            mask_prompt(&mut w, 4, 0.0, &mut rng);
            assert_eq!(w[..4].iter().sum::<f32>(), 1.0, "{w:?}");
            assert_eq!(w[3], 0.0);
            assert!(w[4..].iter().all(|x| *x == 0.0));
        }
        mask_prompt(&mut v, 4, 1.0, &mut rng);
        assert_eq!(v, vec![1.0, 1.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
    }

    #[test]
    fn column_statistics_skip_rows_and_give_constant_columns_unit_variance() {
        let values = [1.0, 5.0, 3.0, 5.0, 100.0, 0.0];
        let (m, v) = column_stats(&values, 2, |r| r < 2);
        assert_eq!(m, vec![2.0, 5.0]);
        // Column 0 varies (variance 1); column 1 is constant and gets unit variance.
        assert!((v[0] - 1.0).abs() < 1e-6 && v[1] == 1.0, "{v:?}");
        let (_, v) = column_stats(&[0.0, 0.04], 1, |_| true);
        assert!(
            (v[0] - 4e-4).abs() < 1e-9,
            "a small variance is kept: {v:?}"
        );
    }
}
