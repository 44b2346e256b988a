//! The two self-describing safetensors file kinds (see `docs/FORMAT.md`): a BFM file and a
//! task-encoder file. Loading validates every tensor against the configuration in the metadata.

mod random;
pub mod schema;
mod standing;
mod weights;

pub(crate) use random::random_values;
pub use random::Init;
pub use standing::{StandingPose, META_STANDING_POSE};
pub use weights::{
    read_safetensors, write_atomically, StorageType, Weight, WeightData, Weights, FORMAT_VERSION,
    META_CONFIG, META_FORMAT, META_VERSION,
};

use std::collections::HashMap;
use std::path::Path;

use crate::config::{check_input, check_widths, BfmConfig, TaskEncoderConfig, TokenKind};
use crate::error::{Error, Result};
use weights::{check_metadata, read_file, to_safetensors};

/// Metadata value of `tasktokens.format` for a BFM file.
pub const KIND_BFM: &str = "bfm";
/// Metadata value of `tasktokens.format` for a task-encoder file.
pub const KIND_TASK_ENCODER: &str = "task_encoder";

fn metadata_for(
    kind: &str,
    config_json: String,
    extra: &HashMap<String, String>,
) -> HashMap<String, String> {
    let mut m = extra.clone();
    m.insert(META_FORMAT.into(), kind.into());
    m.insert(META_VERSION.into(), FORMAT_VERSION.into());
    m.insert(META_CONFIG.into(), config_json);
    m
}

/// A BFM file in memory: its configuration, validated weights and content hash.
#[derive(Clone, Debug)]
pub struct BfmFile {
    /// The model's self-description.
    pub config: BfmConfig,
    /// Every tensor, validated against `config`.
    pub weights: Weights,
    /// Metadata other than the format keys and the standing pose (provenance), kept on save.
    pub extra_metadata: HashMap<String, String>,
    standing_pose: Option<StandingPose>,
    hash: String,
}

impl BfmFile {
    /// Builds a BFM file from a configuration and weights, validating both.
    pub fn new(config: BfmConfig, weights: Weights) -> Result<Self> {
        config.validate()?;
        weights.validate(&schema::bfm_tensors(&config))?;
        let hash = weights.content_hash("tasktokens-bfm-v1", &config_json(&config)?.into_bytes());
        Ok(BfmFile {
            config,
            weights,
            extra_metadata: HashMap::new(),
            standing_pose: None,
            hash,
        })
    }

    /// Loads and validates a BFM file.
    pub fn load(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        Self::from_bytes(&read_file(path)?).map_err(|e| with_path(e, path))
    }

    /// Parses and validates a BFM file held in memory.
    pub fn from_bytes(bytes: &[u8]) -> Result<Self> {
        let (mut metadata, weights) = read_safetensors(bytes)?;
        let json = check_metadata(&metadata, KIND_BFM)?;
        let config: BfmConfig = serde_json::from_str(json).map_err(|e| {
            Error::metadata(format!(
                "`{META_CONFIG}` is not a valid BFM configuration: {e}"
            ))
        })?;
        for k in [META_FORMAT, META_VERSION, META_CONFIG] {
            metadata.remove(k);
        }
        let standing_pose = (metadata.remove(META_STANDING_POSE))
            .map(|json| StandingPose::from_json(&json, &config))
            .transpose()?;
        let mut file = Self::new(config, weights)?;
        file.extra_metadata = metadata;
        file.standing_pose = standing_pose;
        Ok(file)
    }

    /// Serialises to safetensors bytes.
    pub fn to_bytes(&self) -> Result<Vec<u8>> {
        let mut extra = self.extra_metadata.clone();
        match &self.standing_pose {
            Some(p) => extra.insert(META_STANDING_POSE.into(), p.to_json()?),
            None => extra.remove(META_STANDING_POSE),
        };
        to_safetensors(
            &self.weights,
            metadata_for(KIND_BFM, config_json(&self.config)?, &extra),
        )
    }

    /// The pose the model's characters start from, if the file names one (see
    /// [`StandingPose`]); without it, the character file's rest pose.
    pub fn standing_pose(&self) -> Option<&StandingPose> {
        self.standing_pose.as_ref()
    }

    /// Sets (or, with `None`, removes) the standing pose, validated against the configuration.
    /// The content hash does not change: task encoders stay compatible.
    pub fn set_standing_pose(&mut self, pose: Option<StandingPose>) -> Result<()> {
        if let Some(p) = &pose {
            p.validate(&self.config)?;
        }
        self.standing_pose = pose;
        Ok(())
    }

    /// Writes the file atomically (temporary name, then rename).
    pub fn save(&self, path: impl AsRef<Path>) -> Result<()> {
        write_atomically(path.as_ref(), &self.to_bytes()?)
    }

    /// The content hash (lowercase hex SHA-256) that task encoders record.
    pub fn content_hash(&self) -> &str {
        &self.hash
    }

    /// Rounds every weight to `storage` (e.g. f16 for a smaller file). The hash changes with it.
    pub fn with_storage(mut self, storage: StorageType) -> Result<Self> {
        self.weights.set_storage(storage);
        let extra = std::mem::take(&mut self.extra_metadata);
        let pose = self.standing_pose.take();
        let mut f = Self::new(self.config, self.weights)?;
        f.extra_metadata = extra;
        f.standing_pose = pose;
        Ok(f)
    }
}

/// A task-encoder file in memory.
#[derive(Clone, Debug)]
pub struct TaskEncoderFile {
    /// Task name, sizes and the BFM it belongs to.
    pub config: TaskEncoderConfig,
    /// `norm.*` and `mlp.{i}.*` tensors, validated against `config`.
    pub weights: Weights,
}

impl TaskEncoderFile {
    /// Builds a task-encoder file, validating the weights against the configuration.
    pub fn new(config: TaskEncoderConfig, weights: Weights) -> Result<Self> {
        let task = config.task.clone();
        let bad = |p: String| Error::Incompatible {
            task: task.clone(),
            problem: p,
        };
        if config.input_size == 0 {
            return Err(bad("input size is 0".into()));
        }
        if config.widths.is_empty() {
            return Err(bad("no MLP widths".into()));
        }
        if config.norm_eps.is_nan() || config.norm_eps <= 0.0 {
            return Err(bad(format!(
                "norm_eps must be > 0, got {}",
                config.norm_eps
            )));
        }
        check_input("task encoder: input size", config.input_size)?;
        if config.input_size < config.pose_input.size() {
            return Err(bad(format!(
                "input size {} is smaller than its {} current-pose values ({})",
                config.input_size,
                config.pose_input.size(),
                config.pose_input.name()
            )));
        }
        check_widths("task encoder", &config.widths)?;
        if let Some(c) = config.obs_clamp {
            if c.is_nan() || c <= 0.0 {
                return Err(Error::config(format!(
                    "task encoder: obs_clamp must be positive, got {c}"
                )));
            }
        }
        let hex = |b: u8| b.is_ascii_digit() || (b'a'..=b'f').contains(&b);
        if config.bfm_hash.len() != 64 || !config.bfm_hash.bytes().all(hex) {
            return Err(Error::config(format!(
                "task encoder: bfm_hash must be 64 lowercase hex digits (a SHA-256), got {:?}",
                config.bfm_hash.chars().take(80).collect::<String>()
            )));
        }
        weights.validate(&schema::encoder_tensors(&config))?;
        Ok(TaskEncoderFile { config, weights })
    }

    /// Loads and validates a task-encoder file.
    pub fn load(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        Self::from_bytes(&read_file(path)?).map_err(|e| with_path(e, path))
    }

    /// Parses and validates a task-encoder file held in memory.
    pub fn from_bytes(bytes: &[u8]) -> Result<Self> {
        let (metadata, weights) = read_safetensors(bytes)?;
        let json = check_metadata(&metadata, KIND_TASK_ENCODER)?;
        let config: TaskEncoderConfig = serde_json::from_str(json).map_err(|e| {
            Error::metadata(format!(
                "`{META_CONFIG}` is not a valid task-encoder configuration: {e}"
            ))
        })?;
        Self::new(config, weights)
    }

    /// Serialises to safetensors bytes.
    pub fn to_bytes(&self) -> Result<Vec<u8>> {
        let json =
            serde_json::to_string(&self.config).map_err(|e| Error::metadata(e.to_string()))?;
        to_safetensors(
            &self.weights,
            metadata_for(KIND_TASK_ENCODER, json, &HashMap::new()),
        )
    }

    /// Writes the file atomically (temporary name, then rename).
    pub fn save(&self, path: impl AsRef<Path>) -> Result<()> {
        write_atomically(path.as_ref(), &self.to_bytes()?)
    }

    /// The encoder's content hash (lowercase hex SHA-256 over its configuration and tensors,
    /// computed as the BFM's is, with its own domain tag; see docs/FORMAT.md). A saved
    /// character state names its task by it.
    pub fn content_hash(&self) -> Result<String> {
        let json =
            serde_json::to_string(&self.config).map_err(|e| Error::metadata(e.to_string()))?;
        Ok(self
            .weights
            .content_hash("tasktokens-task-encoder-v1", json.as_bytes()))
    }

    /// Checks that this encoder was trained for `bfm` and produces its token width.
    pub fn check_compatible(&self, bfm: &BfmFile) -> Result<()> {
        let bad = |p: String| Error::Incompatible {
            task: self.config.task.clone(),
            problem: p,
        };
        if bfm.config.token(TokenKind::Task).is_none() {
            return Err(bad("the BFM has no task-token slot".into()));
        }
        let d = bfm.config.transformer.d_model;
        if self.config.widths.last() != Some(&d) {
            return Err(bad(format!(
                "encoder output width {:?} does not match the BFM's d_model {d}",
                self.config.widths.last()
            )));
        }
        if self.config.bfm_hash != bfm.content_hash() {
            return Err(bad(format!(
                "trained for BFM {} but this BFM is {}",
                short(&self.config.bfm_hash),
                short(bfm.content_hash())
            )));
        }
        Ok(())
    }
}

/// The first 12 characters of a hash, for messages (whatever the string holds).
fn short(h: &str) -> String {
    h.chars().take(12).collect()
}

fn config_json(c: &BfmConfig) -> Result<String> {
    serde_json::to_string(c).map_err(|e| Error::metadata(e.to_string()))
}

fn with_path(e: Error, path: &Path) -> Error {
    match e {
        Error::Io { .. } => e,
        Error::Safetensors(m) => Error::Safetensors(format!("{}: {m}", path.display())),
        Error::Metadata(m) => Error::Metadata(format!("{}: {m}", path.display())),
        other => other,
    }
}
