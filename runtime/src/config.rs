//! The self-description of a BFM: skeleton, token kinds in sequence order, network sizes.
//!
//! A [`BfmConfig`] is stored as JSON in the safetensors metadata of every BFM file (see
//! `docs/FORMAT.md`). Nothing about dimensions is hard-coded elsewhere in the runtime: the
//! MaskedMimic v1 configuration ([`BfmConfig::masked_mimic_v1`]) is one instance of it.

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// One rigid body of the skeleton.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BodySpec {
    /// Body name, unique within the skeleton (e.g. `"L_Ankle"`).
    pub name: String,
    /// Index of the parent body; `None` for the root, which must be body 0.
    pub parent: Option<usize>,
    /// Degrees of freedom of the joint to the parent (0 for the root).
    pub dofs: usize,
}

/// The character's bodies in observation order, and the bodies the target-pose token uses.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Skeleton {
    /// Bodies in depth-first order; every per-body array follows this order.
    pub bodies: Vec<BodySpec>,
    /// Names of the bodies that the joint-conditioning (target-pose) token describes, in token order.
    pub conditioning_bodies: Vec<String>,
    /// Name of the head body (used by the task-encoder input and fall detection).
    pub head: String,
}

/// The SMPL body names in the order of the MaskedMimic humanoid.
pub const SMPL_BODY_NAMES: [&str; 24] = [
    "Pelvis",
    "L_Hip",
    "L_Knee",
    "L_Ankle",
    "L_Toe",
    "R_Hip",
    "R_Knee",
    "R_Ankle",
    "R_Toe",
    "Torso",
    "Spine",
    "Chest",
    "Neck",
    "Head",
    "L_Thorax",
    "L_Shoulder",
    "L_Elbow",
    "L_Wrist",
    "L_Hand",
    "R_Thorax",
    "R_Shoulder",
    "R_Elbow",
    "R_Wrist",
    "R_Hand",
];

/// Parent of each SMPL body (index into [`SMPL_BODY_NAMES`]).
pub const SMPL_PARENTS: [Option<usize>; 24] = [
    None,
    Some(0),
    Some(1),
    Some(2),
    Some(3),
    Some(0),
    Some(5),
    Some(6),
    Some(7),
    Some(0),
    Some(9),
    Some(10),
    Some(11),
    Some(12),
    Some(11),
    Some(14),
    Some(15),
    Some(16),
    Some(17),
    Some(11),
    Some(19),
    Some(20),
    Some(21),
    Some(22),
];

impl Skeleton {
    /// The 24-body SMPL humanoid with 3 hinge DoFs per non-root joint (69 in all).
    pub fn smpl() -> Self {
        let bodies = SMPL_BODY_NAMES
            .iter()
            .zip(SMPL_PARENTS)
            .map(|(name, parent)| BodySpec {
                name: (*name).to_string(),
                parent,
                dofs: if parent.is_some() { 3 } else { 0 },
            })
            .collect();
        Skeleton {
            bodies,
            conditioning_bodies: ["L_Ankle", "R_Ankle", "Pelvis", "Head", "L_Hand", "R_Hand"]
                .iter()
                .map(|s| s.to_string())
                .collect(),
            head: "Head".to_string(),
        }
    }

    /// Number of bodies.
    pub fn num_bodies(&self) -> usize {
        self.bodies.len()
    }

    /// Total degrees of freedom (the action size of a PD-controlled character).
    pub fn num_dofs(&self) -> usize {
        self.bodies.iter().map(|b| b.dofs).sum()
    }

    /// Index of the body called `name`.
    pub fn body_index(&self, name: &str) -> Option<usize> {
        self.bodies.iter().position(|b| b.name == name)
    }

    /// Indices of the conditioning bodies, in token order.
    pub fn conditioning_indices(&self) -> Result<Vec<usize>> {
        self.conditioning_bodies
            .iter()
            .map(|n| {
                self.body_index(n).ok_or_else(|| {
                    Error::config(format!(
                        "conditioning body {n:?} is not a body of the skeleton"
                    ))
                })
            })
            .collect()
    }

    /// Index of the head body.
    pub fn head_index(&self) -> Result<usize> {
        self.body_index(&self.head).ok_or_else(|| {
            Error::config(format!(
                "head body {:?} is not a body of the skeleton",
                self.head
            ))
        })
    }

    /// Size of the self observation: root height, non-root positions, all 6-D rotations,
    /// all linear and angular velocities (358 for 24 bodies).
    pub fn self_obs_size(&self) -> usize {
        let n = self.num_bodies();
        1 + 3 * (n - 1) + 6 * n + 3 * n + 3 * n
    }

    /// Features of one history frame before reshaping: positions and 6-D rotations of all bodies.
    pub fn history_frame_size(&self) -> usize {
        9 * self.num_bodies()
    }

    /// Size of one target-pose token: per conditioning body and the root pseudo-body two slots of
    /// 12 features + 1 mask bit, then `[time_offset, 1.0]` (184 for 6 conditioning bodies).
    pub fn target_pose_size(&self) -> usize {
        (self.conditioning_bodies.len() + 1) * 2 * 13 + 2
    }

    /// Checks names, parents (root first, parents before children) and the named bodies.
    pub fn validate(&self) -> Result<()> {
        if self.bodies.is_empty() {
            return Err(Error::config("skeleton has no bodies"));
        }
        for (i, b) in self.bodies.iter().enumerate() {
            match b.parent {
                None if i != 0 => {
                    return Err(Error::config(format!(
                        "body {i} ({:?}) has no parent; only body 0 may be the root",
                        b.name
                    )))
                }
                Some(_) if i == 0 => {
                    return Err(Error::config(format!(
                        "body 0 ({:?}) must be the root but has a parent",
                        b.name
                    )))
                }
                Some(p) if p >= i => {
                    return Err(Error::config(format!(
                        "body {i} ({:?}) has parent {p}, which does not come before it",
                        b.name
                    )))
                }
                _ => {}
            }
            if self.bodies[..i].iter().any(|o| o.name == b.name) {
                return Err(Error::config(format!(
                    "body name {:?} appears twice",
                    b.name
                )));
            }
        }
        self.conditioning_indices()?;
        self.head_index()?;
        Ok(())
    }
}

/// What a token's input is, which decides how the runtime builds it.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TokenKind {
    /// The self observation (always visible, one token, read out at position 0).
    State,
    /// Past poses from the history buffer.
    History,
    /// The Task Tokens slot, filled by a separate task-encoder file (never masked).
    Task,
    /// Joint-conditioning targets (future poses).
    TargetPose,
    /// An externally computed text embedding.
    Text,
    /// An object's bounding box.
    Object,
    /// Height samples around the root (always visible).
    Terrain,
}

impl TokenKind {
    /// Name used in file metadata and error messages.
    pub fn as_str(self) -> &'static str {
        match self {
            TokenKind::State => "state",
            TokenKind::History => "history",
            TokenKind::Task => "task",
            TokenKind::TargetPose => "target_pose",
            TokenKind::Text => "text",
            TokenKind::Object => "object",
            TokenKind::Terrain => "terrain",
        }
    }
}

/// One group of tokens sharing an input encoder, at its place in the sequence.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TokenSpec {
    /// What the input is.
    pub kind: TokenKind,
    /// Number of tokens of this kind (each row goes through the same encoder).
    pub count: usize,
    /// Input features per token (for `task`: the encoder file decides; stored as 0).
    pub input_size: usize,
    /// MLP output widths; the last equals `d_model` (empty for `task`).
    pub widths: Vec<usize>,
    /// Whether the input is normalised by running statistics before the MLP.
    pub normalized: bool,
    /// Whether individual tokens may be hidden by a key-padding mask.
    pub maskable: bool,
}

/// Transformer trunk sizes (post-norm encoder, no positional embedding).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TransformerSpec {
    /// Token width.
    pub d_model: usize,
    /// Attention heads (`d_model` must be divisible by it).
    pub heads: usize,
    /// Number of encoder layers.
    pub layers: usize,
    /// Hidden width of the feed-forward block.
    pub feed_forward: usize,
    /// LayerNorm epsilon.
    pub layer_norm_eps: f64,
}

/// Output activation applied to the decoder's action mean.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum OutputActivation {
    /// The raw decoder output (MaskedMimic v1).
    None,
    /// `tanh` of the decoder output (later releases).
    Tanh,
}

/// The largest sizes a model file may declare (`docs/FORMAT.md`, "Limits"). They are far above
/// every model of the MaskedMimic family (v1: 24 bodies, 31 tokens, d_model 512, 4 layers), and
/// they bound what a file can make the runtime allocate per character or loop over before its
/// tensors are checked, so that a hostile size is an error, never an abort or a hang.
pub mod limits {
    /// Bodies of a skeleton.
    pub const BODIES: usize = 256;
    /// Tokens of one group (`count`).
    pub const TOKENS_PER_GROUP: usize = 256;
    /// Tokens of all groups together.
    pub const TOKENS: usize = 1024;
    /// Transformer layers.
    pub const LAYERS: usize = 64;
    /// Any layer width, d_model and feed-forward width included.
    pub const WIDTH: usize = 65_536;
    /// Layers of one MLP (a token encoder, the prior, the latent embedding, the decoder).
    pub const MLP_LAYERS: usize = 16;
    /// Values of one token input or task-encoder input.
    pub const INPUT: usize = 1 << 20;
    /// Values of one action.
    pub const ACTION: usize = 4096;
    /// Frames of the history buffer (two minutes at 30 Hz).
    pub const HISTORY_FRAMES: usize = 3600;
    /// Range of `action_log_sigma` (sigma from about 2e-9 to 148).
    pub const LOG_SIGMA: (f32, f32) = (-20.0, 5.0);
    /// Largest control period in seconds.
    pub const CONTROL_DT: f32 = 1.0;
    /// Values the runtime keeps per character slot ([`super::BfmConfig::values_per_character`]:
    /// 16 MiB of `f32`; MaskedMimic v1 needs about 0.2 M).
    pub const VALUES_PER_CHARACTER: usize = 1 << 22;
    /// Largest prompt horizon in seconds (an hour).
    pub const PROMPT_HORIZON: f32 = 3600.0;
}

/// Checks `value <= max` for the size called `what`.
fn at_most(what: &str, value: usize, max: usize) -> Result<()> {
    if value > max {
        return Err(Error::config(format!(
            "{what} is {value}, above the limit {max} (docs/FORMAT.md, \"Limits\")"
        )));
    }
    Ok(())
}

/// Checks an MLP's widths against the limits.
pub(crate) fn check_widths(what: &str, widths: &[usize]) -> Result<()> {
    at_most(
        &format!("{what}: the number of layers"),
        widths.len(),
        limits::MLP_LAYERS,
    )?;
    for (i, &w) in widths.iter().enumerate() {
        at_most(&format!("{what}: width {i}"), w, limits::WIDTH)?;
    }
    Ok(())
}

/// Checks an input size against the limits.
pub(crate) fn check_input(what: &str, size: usize) -> Result<()> {
    at_most(what, size, limits::INPUT)
}

/// Everything needed to run a BFM, stored in its file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BfmConfig {
    /// The character.
    pub skeleton: Skeleton,
    /// Token groups in sequence order; the first must be the single `state` token.
    pub tokens: Vec<TokenSpec>,
    /// Transformer sizes.
    pub transformer: TransformerSpec,
    /// Prior head widths (applied at the state token); the last is the latent size.
    pub prior_widths: Vec<usize>,
    /// Latent embedding MLP widths (input: the latent).
    pub latent_embed_widths: Vec<usize>,
    /// Decoder hidden widths; the output layer (`action_size`) follows them.
    pub decoder_widths: Vec<usize>,
    /// Whether the raw terrain token input is part of the decoder input (v1: yes).
    pub decoder_uses_terrain: bool,
    /// Number of action values.
    pub action_size: usize,
    /// Activation on the action mean.
    pub output_activation: OutputActivation,
    /// Clamp applied to every normalised input, if any (v1: none; later releases: 5).
    pub obs_clamp: Option<f32>,
    /// Epsilon inside the running-statistics normalisation `(x - mean) / sqrt(var + eps)`.
    pub norm_eps: f32,
    /// Fixed log standard deviation of the action distribution, per dimension.
    pub action_log_sigma: f32,
    /// Frames in the history buffer (v1: 120) and the stride between history tokens (v1: 8).
    pub history_frames: usize,
    /// Stride between history tokens, in frames.
    pub history_stride: usize,
    /// Control time step in seconds (v1: 1/30).
    pub control_dt: f32,
    /// The longest time offset, in seconds, a prompt target may name (targets in the past or
    /// beyond it are refused). Default [`DEFAULT_PROMPT_HORIZON`]; written to a file only when
    /// it differs, so files made before the field keep their content hash.
    #[serde(
        default = "default_prompt_horizon",
        skip_serializing_if = "is_default_prompt_horizon"
    )]
    pub prompt_horizon: f32,
}

/// The default [`BfmConfig::prompt_horizon`]: 10 s. MaskedMimic v1 samples its far target
/// anywhere up to the end of the training clip, so the release states no horizon; the tasks'
/// prompts reach at most 2 s ahead.
pub const DEFAULT_PROMPT_HORIZON: f32 = 10.0;

fn default_prompt_horizon() -> f32 {
    DEFAULT_PROMPT_HORIZON
}

fn is_default_prompt_horizon(h: &f32) -> bool {
    *h == DEFAULT_PROMPT_HORIZON
}

impl BfmConfig {
    /// The MaskedMimic v1 configuration of the public release.
    pub fn masked_mimic_v1() -> Self {
        let skeleton = Skeleton::smpl();
        let pre = vec![256, 256, 512];
        let tok = |kind, count, input_size, maskable| TokenSpec {
            kind,
            count,
            input_size,
            widths: pre.clone(),
            normalized: true,
            maskable,
        };
        let tokens = vec![
            tok(TokenKind::State, 1, skeleton.self_obs_size(), false),
            tok(TokenKind::History, 15, 9 * 24 + 1, true),
            TokenSpec {
                kind: TokenKind::Task,
                count: 1,
                input_size: 0,
                widths: vec![],
                normalized: true,
                maskable: false,
            },
            tok(TokenKind::TargetPose, 11, skeleton.target_pose_size(), true),
            tok(TokenKind::Text, 1, 512, true),
            tok(TokenKind::Object, 1, 37, true),
            tok(TokenKind::Terrain, 1, 256, false),
        ];
        BfmConfig {
            skeleton,
            tokens,
            transformer: TransformerSpec {
                d_model: 512,
                heads: 4,
                layers: 4,
                feed_forward: 1024,
                layer_norm_eps: 1e-5,
            },
            prior_widths: vec![256, 128, 64],
            latent_embed_widths: vec![256, 128, 64],
            decoder_widths: vec![1024, 1024, 1024],
            decoder_uses_terrain: true,
            action_size: 69,
            output_activation: OutputActivation::None,
            obs_clamp: None,
            norm_eps: 1e-5,
            action_log_sigma: -2.9,
            history_frames: 120,
            history_stride: 8,
            control_dt: 1.0 / 30.0,
            prompt_horizon: DEFAULT_PROMPT_HORIZON,
        }
    }

    /// A compact configuration on the SMPL skeleton: every v1 token kind and input size, with a
    /// narrower, shallower network (d_model 128, 2 layers). Small enough to train on a CPU.
    pub fn compact_smpl() -> Self {
        let mut c = Self::masked_mimic_v1();
        for t in c.tokens.iter_mut().filter(|t| t.kind != TokenKind::Task) {
            t.widths = vec![128, 128];
        }
        c.transformer = TransformerSpec {
            d_model: 128,
            heads: 4,
            layers: 2,
            feed_forward: 256,
            layer_norm_eps: 1e-5,
        };
        c.prior_widths = vec![128, 32];
        c.latent_embed_widths = vec![64, 32];
        c.decoder_widths = vec![256, 256];
        c
    }

    /// The token group of `kind`, if the model has one.
    pub fn token(&self, kind: TokenKind) -> Option<&TokenSpec> {
        self.tokens.iter().find(|t| t.kind == kind)
    }

    /// Latent size (last prior width).
    pub fn latent_size(&self) -> usize {
        *self.prior_widths.last().unwrap_or(&0)
    }

    /// Self observation size.
    pub fn self_obs_size(&self) -> usize {
        self.skeleton.self_obs_size()
    }

    /// Decoder input size: normalised self observation, optional raw terrain, latent embedding.
    pub fn decoder_input_size(&self) -> usize {
        let terrain = if self.decoder_uses_terrain {
            self.token(TokenKind::Terrain).map_or(0, |t| t.input_size)
        } else {
            0
        };
        self.self_obs_size() + terrain + self.latent_embed_widths.last().copied().unwrap_or(0)
    }

    /// Number of history tokens, `history_frames / history_stride`.
    pub fn history_tokens(&self) -> usize {
        self.token(TokenKind::History).map_or(0, |t| t.count)
    }

    /// An upper bound of the `f32` values the runtime keeps for each character slot: its
    /// history, the step buffers of its token inputs and the engine's scratch rows (a group's
    /// token count multiplies memory without adding tensors to the file, so it is bounded here,
    /// against [`limits::VALUES_PER_CHARACTER`]). Saturates instead of overflowing.
    pub fn values_per_character(&self) -> usize {
        let d = self.transformer.d_model;
        let widest = |w: &[usize]| w.iter().copied().max().unwrap_or(0).max(d);
        let mut v = self
            .history_frames
            .saturating_mul(self.skeleton.num_bodies())
            .saturating_mul(crate::observation::history::HISTORY_VALUES_PER_BODY)
            .saturating_add(self.self_obs_size().saturating_mul(2));
        let mut tokens = 0usize;
        for t in &self.tokens {
            tokens = tokens.saturating_add(t.count);
            // Inputs (step buffer and engine copy), two MLP activation rows and the token.
            let per_token = t
                .input_size
                .saturating_mul(2)
                .saturating_add(widest(&t.widths).saturating_mul(3));
            v = v.saturating_add(t.count.saturating_mul(per_token));
        }
        // The transformer's rows: residual, q/k/v, attention, temporary, feed-forward.
        let trunk = d
            .saturating_mul(8)
            .saturating_add(self.transformer.feed_forward);
        v = v.saturating_add(tokens.saturating_mul(trunk));
        for w in [
            &self.prior_widths,
            &self.latent_embed_widths,
            &self.decoder_widths,
        ] {
            v = v.saturating_add(widest(w).saturating_mul(2));
        }
        v.saturating_add(self.decoder_input_size())
            .saturating_add(self.action_size.saturating_mul(3))
    }

    /// Checks every size against [`limits`] (before anything is computed from them).
    fn check_limits(&self) -> Result<()> {
        use limits::*;
        at_most(
            "skeleton: the number of bodies",
            self.skeleton.num_bodies(),
            BODIES,
        )?;
        let mut total = 0usize;
        for spec in &self.tokens {
            let k = spec.kind.as_str();
            at_most(&format!("token `{k}`: count"), spec.count, TOKENS_PER_GROUP)?;
            check_input(&format!("token `{k}`: input size"), spec.input_size)?;
            check_widths(&format!("token `{k}`"), &spec.widths)?;
            total += spec.count;
        }
        at_most("the number of tokens of all groups", total, TOKENS)?;
        let t = &self.transformer;
        at_most("transformer.layers", t.layers, LAYERS)?;
        at_most("transformer.d_model", t.d_model, WIDTH)?;
        at_most("transformer.feed_forward", t.feed_forward, WIDTH)?;
        check_widths("prior", &self.prior_widths)?;
        check_widths("latent_embed", &self.latent_embed_widths)?;
        check_widths("decoder", &self.decoder_widths)?;
        at_most("action_size", self.action_size, ACTION)?;
        at_most("history_frames", self.history_frames, HISTORY_FRAMES)?;
        at_most("history_stride", self.history_stride, HISTORY_FRAMES)?;
        at_most(
            "the values the runtime keeps per character",
            self.values_per_character(),
            VALUES_PER_CHARACTER,
        )?;
        let (lo, hi) = LOG_SIGMA;
        if !(self.action_log_sigma >= lo && self.action_log_sigma <= hi) {
            return Err(Error::config(format!(
                "action_log_sigma is {}, outside [{lo}, {hi}] (docs/FORMAT.md, \"Limits\")",
                self.action_log_sigma
            )));
        }
        if !(self.control_dt > 0.0 && self.control_dt <= CONTROL_DT) {
            return Err(Error::config(format!(
                "control_dt is {}, it must be in (0, {CONTROL_DT}] seconds",
                self.control_dt
            )));
        }
        if !(self.prompt_horizon > 0.0 && self.prompt_horizon <= PROMPT_HORIZON) {
            return Err(Error::config(format!(
                "prompt_horizon is {}, it must be in (0, {PROMPT_HORIZON}] seconds",
                self.prompt_horizon
            )));
        }
        Ok(())
    }

    /// Checks that the configuration is internally consistent and within [`limits`].
    pub fn validate(&self) -> Result<()> {
        self.check_limits()?;
        self.skeleton.validate()?;
        let t = &self.transformer;
        if t.d_model == 0 || t.heads == 0 || !t.d_model.is_multiple_of(t.heads) {
            return Err(Error::config(format!(
                "transformer d_model {} is not divisible by heads {}",
                t.d_model, t.heads
            )));
        }
        if t.layers == 0 || t.feed_forward == 0 {
            return Err(Error::config(
                "transformer needs at least one layer and a feed-forward width",
            ));
        }
        match self.tokens.first() {
            Some(s) if s.kind == TokenKind::State && s.count == 1 => {}
            _ => {
                return Err(Error::config(
                    "the first token group must be one `state` token",
                ))
            }
        }
        for (i, spec) in self.tokens.iter().enumerate() {
            let k = spec.kind.as_str();
            if self.tokens[..i].iter().any(|o| o.kind == spec.kind) {
                return Err(Error::config(format!("token kind `{k}` appears twice")));
            }
            if spec.count == 0 {
                return Err(Error::config(format!("token `{k}` has count 0")));
            }
            if spec.kind == TokenKind::Task {
                if spec.count != 1 || spec.maskable {
                    return Err(Error::config(
                        "the `task` token must be a single unmaskable token",
                    ));
                }
                continue;
            }
            if spec.input_size == 0 {
                return Err(Error::config(format!("token `{k}` has input size 0")));
            }
            if spec.widths.last() != Some(&t.d_model) {
                return Err(Error::config(format!(
                    "token `{k}` encoder must end at d_model {} but its widths are {:?}",
                    t.d_model, spec.widths
                )));
            }
            if matches!(spec.kind, TokenKind::State | TokenKind::Terrain) && spec.maskable {
                return Err(Error::config(format!("token `{k}` can never be masked")));
            }
            let expected = match spec.kind {
                TokenKind::State => Some(self.self_obs_size()),
                TokenKind::TargetPose => Some(self.skeleton.target_pose_size()),
                TokenKind::History => {
                    let stride = self.history_stride.max(1);
                    if self.history_stride == 0 || self.history_frames / stride != spec.count {
                        return Err(Error::config(format!(
                            "history: {} frames at stride {} do not give the token count {}",
                            self.history_frames, self.history_stride, spec.count
                        )));
                    }
                    Some(self.skeleton.history_frame_size() + 1)
                }
                _ => None,
            };
            if let Some(e) = expected {
                if spec.input_size != e {
                    return Err(Error::config(format!(
                        "token `{k}` input size {} does not match the skeleton ({e})",
                        spec.input_size
                    )));
                }
            }
        }
        if self.prior_widths.is_empty() || self.latent_embed_widths.is_empty() {
            return Err(Error::config(
                "prior and latent-embedding widths must not be empty",
            ));
        }
        if self.action_size == 0 {
            return Err(Error::config("action size is 0"));
        }
        if self.norm_eps.is_nan() || self.norm_eps <= 0.0 || !self.action_log_sigma.is_finite() {
            return Err(Error::config(
                "norm_eps must be > 0 and action_log_sigma finite",
            ));
        }
        if let Some(c) = self.obs_clamp {
            if c.is_nan() || c <= 0.0 {
                return Err(Error::config(format!(
                    "obs_clamp must be positive, got {c}"
                )));
            }
        }
        Ok(())
    }
}

/// The character's current pose as the task encoder sees it, after the task observation (the
/// authors' `current_pose_obs_type`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PoseInput {
    /// World xyz of the root, then of the head (6 values; the authors' `root_head_coords`, the
    /// paper's setting, and every encoder written before the option existed).
    #[default]
    RootHeadCoords,
    /// World z of the root, then of the head (2 values; the authors' `root_head_heights`).
    RootHeadHeights,
    /// The root's height, then the head minus the root in the root's heading frame (4 values:
    /// translation- and yaw-invariant, so the input stays bounded however far the character
    /// walks).
    HeadingCoords,
}

impl PoseInput {
    /// Every option.
    pub const ALL: [PoseInput; 3] = [
        PoseInput::RootHeadCoords,
        PoseInput::RootHeadHeights,
        PoseInput::HeadingCoords,
    ];

    /// Values it appends to the task observation.
    pub fn size(self) -> usize {
        match self {
            PoseInput::RootHeadCoords => 6,
            PoseInput::RootHeadHeights => 2,
            PoseInput::HeadingCoords => 4,
        }
    }

    /// Its name in files and on command lines.
    pub fn name(self) -> &'static str {
        match self {
            PoseInput::RootHeadCoords => "root_head_coords",
            PoseInput::RootHeadHeights => "root_head_heights",
            PoseInput::HeadingCoords => "heading_coords",
        }
    }

    /// The option called `name`.
    pub fn parse(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|p| p.name() == name)
    }
}

/// Configuration of a task encoder (one Task Tokens file).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TaskEncoderConfig {
    /// Task name (e.g. `"direction"`).
    pub task: String,
    /// Input size: the task observation plus the current-pose part ([`PoseInput::size`]).
    pub input_size: usize,
    /// What the current-pose part of the input holds.
    #[serde(default)]
    pub pose_input: PoseInput,
    /// MLP output widths; the last equals the BFM's `d_model`.
    pub widths: Vec<usize>,
    /// Clamp applied after normalisation, if any.
    pub obs_clamp: Option<f32>,
    /// Normalisation epsilon.
    pub norm_eps: f32,
    /// Content hash of the BFM this encoder was trained for (hex SHA-256), see `Bfm::content_hash`.
    pub bfm_hash: String,
    /// Free-form provenance (training command, seed, steps).
    #[serde(default)]
    pub provenance: serde_json::Map<String, serde_json::Value>,
}
