//! What a run records about itself, typed: the settings a training checkpoint holds (and a
//! `--resume` must match), the provenance of every task encoder a run writes, and that of a
//! distilled BFM. Each is read and written through serde; the keys are those earlier versions
//! wrote (every optional key absent where earlier versions left it out), so that their files,
//! the bundled models (`models/`) and checkpoints (`trainer/assets/`) included, still load and
//! resume. Keys this version does not know are kept (and compared) as they are.

use std::collections::{BTreeMap, HashMap};
use std::path::PathBuf;

use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};
use tasktokens_runtime::config::PoseInput;

use crate::checkpoint::CheckpointMeta;
use crate::sim::adaptive_starts::AdaptiveStartsConfig;
use crate::sim::vec_env::{SimRandomization, StartPose};

/// What `train` trains (`--method`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Method {
    /// Task Tokens: a task encoder whose token the frozen BFM reads (the paper's method).
    #[default]
    TaskTokens,
    /// The fine-tune baseline: the task encoder and every BFM weight are trained.
    #[value(alias = "finetune")]
    FineTune,
    /// The from-scratch baseline: an MLP policy on [self observation, task observation], no BFM.
    FromScratch,
}

impl Method {
    /// Its name on the command line and in the checkpoint (`mode`).
    pub fn name(self) -> &'static str {
        match self {
            Method::TaskTokens => "task-tokens",
            Method::FineTune => "fine-tune",
            Method::FromScratch => "from-scratch",
        }
    }
}

/// Where a new task encoder's output starts (`train --token-start`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum TokenStart {
    /// At the mean embedded prompt token of the task.
    Prompt,
    /// At the freshly initialised MLP's output.
    Random,
    /// At the prompt start, then fitted so that the BFM's actions under the token imitate its
    /// actions under the task's prompt ([`crate::ppo::imitate`]).
    Imitate,
}

impl TokenStart {
    /// The option's value on the command line (and in the records).
    pub fn name(self) -> &'static str {
        match self {
            TokenStart::Prompt => "prompt",
            TokenStart::Random => "random",
            TokenStart::Imitate => "imitate",
        }
    }
}

/// What the imitating start (`--token-start imitate`) did.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ImitateRecord {
    /// Rounds of imitation.
    pub rounds: usize,
    /// Passes over each round's samples.
    pub epochs: usize,
    /// Adam's learning rate.
    pub lr: f64,
    /// Environment steps spent (not counted in PPO's). Absent in records of runs before it
    /// was recorded, which then differ from a resumed run's and are refused by the comparison.
    #[serde(default)]
    pub env_steps: u64,
}

/// The task encoder's input normalisation a run trains with (`--encoder-norm running`).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct EncoderNormRecord {
    /// The clamp of the normalised input (0: none).
    pub clamp: f32,
}

/// Unknown keys, kept as they were read.
pub type OtherKeys = BTreeMap<String, serde_json::Value>;

/// The settings of a training run, in its checkpoint (`extra` of [`CheckpointMeta`]): a
/// `--resume` continues only a run of the same settings ([`RunRecord::differences`]). Optional
/// settings are recorded only away from their defaults, as earlier versions did, so that their
/// checkpoints stay resumable.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RunRecord {
    /// What is trained.
    #[serde(rename = "mode")]
    pub method: Method,
    /// The task's name, as given to `--task`.
    pub task: String,
    /// Content hash of the BFM (the random one for a from-scratch run).
    pub bfm_hash: String,
    /// Parallel environments.
    pub num_envs: usize,
    /// The task encoder's hidden widths (recorded for from-scratch runs too).
    pub encoder_widths: Vec<usize>,
    /// The MLP's hidden widths (from-scratch runs only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mlp_widths: Option<Vec<usize>>,
    /// `--text-embedding`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub text_embedding: Option<PathBuf>,
    /// `--mjcf` (absent for the shipped humanoid).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mjcf: Option<PathBuf>,
    /// `--body-roles`, comma separated (absent when not given).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub body_roles: Option<String>,
    /// `--bfm-lr`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub bfm_lr: Option<f64>,
    /// The simulator settings drawn per episode (absent when none are).
    #[serde(default, skip_serializing_if = "SimRandomization::is_off")]
    pub randomization: SimRandomization,
    /// The task encoder's running input normalisation (absent with `--encoder-norm fixed`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub encoder_norm: Option<EncoderNormRecord>,
    /// `--pose-input` (absent at its default).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pose_input: Option<PoseInput>,
    /// `--prompt task` (absent without the prompt).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub prompt: bool,
    /// `--motions` of a Track run (absent for the bundled clips).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub motions: Option<Vec<PathBuf>>,
    /// `--clip-weights` of a Track run (absent at the clips' default chances).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub clip_weights: Option<Vec<(String, f32)>>,
    /// `--reference-lead` of a Track run (absent at 1).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reference_lead: Option<usize>,
    /// `--max-drift` of a Track run (absent at 0.5 m).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_drift: Option<f32>,
    /// `--prompt-turn-rate` (degrees per second; absent for the authors' prompt).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub prompt_turn_rate: Option<f32>,
    /// The clips of a Track run by name (mirror images aside), each with its
    /// [`crate::motion::MotionClip::content_hash`] (absent in runs from before the record).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub clip_hashes: Option<BTreeMap<String, String>>,
    /// `--path-starts` of a Track run (absent at 0).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub path_starts: Option<f32>,
    /// `--adaptive-starts` of a Track run: its settings (absent without).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub adaptive_starts: Option<AdaptiveStartsConfig>,
    /// `--init-actor` of a from-scratch run.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub init_actor: Option<PathBuf>,
    /// `--token-start` (absent for `random`, as before the option existed).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub token_start: Option<TokenStart>,
    /// What the imitating start did.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub imitate: Option<ImitateRecord>,
    /// `--start-pose` (absent for `rest`, as before the option existed).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub start_pose: Option<StartPose>,
    /// Keys this version does not know.
    #[serde(flatten)]
    pub other: OtherKeys,
}

impl RunRecord {
    /// A record with the always-present settings, every optional one absent.
    pub fn new(
        method: Method,
        task: &str,
        bfm_hash: &str,
        num_envs: usize,
        encoder_widths: &[usize],
    ) -> Self {
        RunRecord {
            method,
            task: task.to_string(),
            bfm_hash: bfm_hash.to_string(),
            num_envs,
            encoder_widths: encoder_widths.to_vec(),
            mlp_widths: None,
            text_embedding: None,
            mjcf: None,
            body_roles: None,
            bfm_lr: None,
            randomization: SimRandomization::default(),
            encoder_norm: None,
            pose_input: None,
            prompt: false,
            motions: None,
            clip_weights: None,
            reference_lead: None,
            max_drift: None,
            prompt_turn_rate: None,
            adaptive_starts: None,
            path_starts: None,
            clip_hashes: None,
            init_actor: None,
            token_start: None,
            imitate: None,
            start_pose: None,
            other: OtherKeys::new(),
        }
    }

    /// The record of a training checkpoint.
    pub fn of_checkpoint(meta: &CheckpointMeta) -> Result<Self> {
        serde_json::from_value(meta.extra.clone())
            .context("the checkpoint's run record (`extra`) is not one this trainer reads")
    }

    /// The record as the checkpoint's `extra`.
    pub fn to_json(&self) -> Result<serde_json::Value> {
        Ok(serde_json::to_value(self)?)
    }

    /// The keys (as in the file) of the settings that differ between `self` and `other`, in
    /// alphabetical order.
    pub fn differences(&self, other: &RunRecord) -> Vec<String> {
        let mut keys = Vec::new();
        macro_rules! compare {
            ($($field:ident => $key:literal),* $(,)?) => {
                $(if self.$field != other.$field {
                    keys.push($key.to_string());
                })*
            };
        }
        compare!(
            method => "mode",
            task => "task",
            bfm_hash => "bfm_hash",
            num_envs => "num_envs",
            encoder_widths => "encoder_widths",
            mlp_widths => "mlp_widths",
            text_embedding => "text_embedding",
            mjcf => "mjcf",
            body_roles => "body_roles",
            bfm_lr => "bfm_lr",
            randomization => "randomization",
            encoder_norm => "encoder_norm",
            pose_input => "pose_input",
            prompt => "prompt",
            motions => "motions",
            clip_weights => "clip_weights",
            reference_lead => "reference_lead",
            max_drift => "max_drift",
            prompt_turn_rate => "prompt_turn_rate",
            adaptive_starts => "adaptive_starts",
            path_starts => "path_starts",
            init_actor => "init_actor",
            token_start => "token_start",
            imitate => "imitate",
            start_pose => "start_pose",
        );
        for k in self.other.keys().chain(other.other.keys()) {
            if self.other.get(k) != other.other.get(k) {
                keys.push(k.clone());
            }
        }
        keys.sort();
        keys.dedup();
        keys
    }

    /// `--body-roles` as recorded, split.
    pub fn body_roles(&self) -> Vec<String> {
        self.body_roles
            .as_deref()
            .map(|s| s.split(',').map(str::to_string).collect())
            .unwrap_or_default()
    }
}

/// The provenance a task encoder file holds (`provenance` of its configuration), written by
/// `train` with every encoder. Every key is optional: encoders converted from a ProtoMotions
/// checkpoint or written by earlier versions hold others, which are kept.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct EncoderProvenance {
    /// The command line of the run.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub command: Option<String>,
    /// Whether the encoder was trained with the task's prompt fed to the BFM.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub prompt: Option<bool>,
    /// Where the token started.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub token_start: Option<TokenStart>,
    /// What the imitating start did.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub imitate: Option<ImitateRecord>,
    /// The pose the training episodes started in (absent for the rest pose).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub start_pose: Option<StartPose>,
    /// PPO updates done when the file was written.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub updates: Option<u64>,
    /// Environment steps done when the file was written.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub env_steps: Option<u64>,
    /// Keys this version does not write (`converted_from`, earlier versions' `imitate_rounds`).
    #[serde(flatten)]
    pub other: OtherKeys,
}

impl EncoderProvenance {
    /// Reads the provenance of an encoder's configuration.
    pub fn read(map: &serde_json::Map<String, serde_json::Value>) -> Result<Self> {
        serde_json::from_value(serde_json::Value::Object(map.clone()))
            .context("the task encoder's provenance")
    }

    /// The pose the encoder was trained from (the rest pose for encoders written before the
    /// key).
    pub fn trained_start_pose(&self) -> StartPose {
        self.start_pose.unwrap_or_default()
    }

    /// The provenance as the encoder configuration holds it.
    pub fn to_map(&self) -> serde_json::Map<String, serde_json::Value> {
        match serde_json::to_value(self) {
            Ok(serde_json::Value::Object(m)) => m,
            _ => unreachable!("a struct of plain values serialises to an object"),
        }
    }
}

/// Prefix of the provenance keys of a distilled BFM's metadata.
pub const BFM_PROVENANCE_PREFIX: &str = "tasktokens.provenance.";

/// The provenance `pretrain distill` writes into the distilled BFM's metadata
/// (`tasktokens.provenance.{key}`, string values).
#[derive(Clone, Debug, PartialEq)]
pub struct DistillProvenance {
    /// The command line of the run.
    pub command: String,
    /// What was distilled (`pretrain distill (DAgger of a Goals expert)`).
    pub recipe: String,
    /// The experts' checkpoints (one, or one per clip set).
    pub experts: Vec<PathBuf>,
    /// `--seed`.
    pub seed: u64,
    /// Iterations done.
    pub iterations: u64,
    /// Environment steps done.
    pub env_steps: u64,
}

impl DistillProvenance {
    /// The metadata entries.
    pub fn to_metadata(&self) -> HashMap<String, String> {
        debug_assert!(!self.experts.is_empty(), "a distillation has an expert");
        [
            ("command", self.command.clone()),
            ("recipe", self.recipe.clone()),
            (
                "expert",
                self.experts
                    .first()
                    .map_or(String::new(), |p| p.display().to_string()),
            ),
            ("seed", self.seed.to_string()),
            ("iterations", self.iterations.to_string()),
            ("env_steps", self.env_steps.to_string()),
        ]
        .into_iter()
        .chain((self.experts.len() > 1).then(|| {
            let all: Vec<String> = self
                .experts
                .iter()
                .map(|p| p.display().to_string())
                .collect();
            (
                "experts",
                serde_json::to_string(&all).expect("strings serialise"),
            )
        }))
        .map(|(k, v)| (format!("{BFM_PROVENANCE_PREFIX}{k}"), v))
        .collect()
    }

    /// Reads the provenance from a BFM's metadata (`None` where a key is missing or malformed:
    /// a converted or random BFM).
    pub fn from_metadata(m: &HashMap<String, String>) -> Option<Self> {
        let get = |k: &str| m.get(&format!("{BFM_PROVENANCE_PREFIX}{k}"));
        Some(DistillProvenance {
            command: get("command")?.clone(),
            recipe: get("recipe")?.clone(),
            // `experts` (a JSON list) where there were several, else the one `expert`.
            experts: match get("experts") {
                Some(json) => serde_json::from_str(json).ok()?,
                None => vec![PathBuf::from(get("expert")?)],
            },
            seed: get("seed")?.parse().ok()?,
            iterations: get("iterations")?.parse().ok()?,
            env_steps: get("env_steps")?.parse().ok()?,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every checkpoint and encoder bundled with the repository reads as typed records and
    /// writes back to the same JSON (so that resuming them compares equal).
    #[test]
    fn bundled_records_read_and_round_trip() {
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
        let meta =
            crate::checkpoint::read_meta(&root.join("trainer/assets/experts/track.safetensors"))
                .unwrap();
        let r = RunRecord::of_checkpoint(&meta).unwrap();
        assert_eq!(r.method, Method::FromScratch);
        assert_eq!(r.task, "track");
        assert_eq!(r.mlp_widths.as_deref(), Some(&[256, 256][..]));
        assert!(r.other.is_empty(), "{:?}", r.other);
        assert_eq!(r.to_json().unwrap(), meta.extra);
        assert!(r.differences(&r.clone()).is_empty());
        for task in ["direction", "steering", "reach", "strike", "long_jump"] {
            let p = root.join(format!("models/{task}.safetensors"));
            let enc = tasktokens_runtime::TaskEncoderFile::load(&p).unwrap();
            let prov = EncoderProvenance::read(&enc.config.provenance).unwrap();
            assert_eq!(prov.prompt, Some(false), "{task}");
            assert!(
                prov.token_start.is_some() && prov.updates.is_some(),
                "{task}"
            );
            assert_eq!(prov.to_map(), enc.config.provenance, "{task}");
        }
        for name in [
            "track_student1",
            "track_student2",
            "track_student3",
            "track_student4",
        ] {
            let p = root.join(format!("trainer/assets/students/{name}.safetensors"));
            let bfm = tasktokens_runtime::BfmFile::load(&p).unwrap();
            let prov = DistillProvenance::from_metadata(&bfm.extra_metadata).unwrap();
            assert_eq!(prov.seed, 3, "{name}");
            assert_eq!(prov.to_metadata().len(), 6);
        }
        // Distilled from the all-clip expert and two specialists.
        let p = root.join("trainer/assets/students/track_student5.safetensors");
        let bfm = tasktokens_runtime::BfmFile::load(&p).unwrap();
        let prov = DistillProvenance::from_metadata(&bfm.extra_metadata).unwrap();
        assert_eq!(prov.experts.len(), 3, "{:?}", prov.experts);
        assert_eq!(prov.to_metadata(), bfm.extra_metadata);
    }

    #[test]
    fn provenance_of_several_experts_round_trips_and_one_keeps_the_old_keys() {
        let mut prov = DistillProvenance {
            command: "tasktokens pretrain distill".into(),
            recipe: "r".into(),
            experts: vec![
                "runs/a,b/checkpoint.safetensors".into(),
                "kick.safetensors".into(),
            ],
            seed: 3,
            iterations: 7,
            env_steps: 896,
        };
        let m = prov.to_metadata();
        assert_eq!(m.len(), 7);
        assert_eq!(DistillProvenance::from_metadata(&m).as_ref(), Some(&prov));
        prov.experts.truncate(1);
        let m = prov.to_metadata();
        assert_eq!(m.len(), 6, "one expert writes no `experts` key: {m:?}");
        assert_eq!(DistillProvenance::from_metadata(&m), Some(prov));
    }

    #[test]
    fn differences_name_the_typed_fields_and_unknown_keys() {
        let a = RunRecord::new(Method::TaskTokens, "reach", "h", 64, &[256, 256]);
        let mut b = a.clone();
        b.method = Method::FineTune;
        b.prompt = true;
        b.token_start = Some(TokenStart::Prompt);
        b.other.insert("future".into(), 1.into());
        assert_eq!(
            a.differences(&b),
            ["future", "mode", "prompt", "token_start"]
        );
        let json = b.to_json().unwrap();
        assert_eq!(json["mode"], "fine-tune");
        assert_eq!(json["prompt"], true);
        assert_eq!(json["future"], 1);
        // Optional settings at their defaults are absent, as earlier versions wrote them.
        let plain = a.to_json().unwrap();
        let keys: Vec<&String> = plain.as_object().unwrap().keys().collect();
        assert_eq!(
            keys,
            ["bfm_hash", "encoder_widths", "mode", "num_envs", "task"]
        );
    }
}
