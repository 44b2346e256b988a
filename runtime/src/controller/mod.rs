//! The Rust controller API: one frozen BFM, any number of task encoders, and per-character state
//! (active task, prompt, history, random stream). [`Controller::step`] runs a batch of characters.
//!
//! This path runs the differentiable candle model; it is exact but allocates per step.

use candle_core::{Device, Tensor};
use std::sync::Arc;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

use crate::config::TokenKind;
use crate::error::{Error, Result};
use crate::format::{BfmFile, TaskEncoderFile};
use crate::model::{Bfm, BfmInputs, TaskEncoder};
mod snapshot;

use crate::observation::{
    self_observation, task_encoder_input, write_flat_terrain, write_text_token, BodyState, History,
    JointTarget, PoseTarget, TargetPoseLayout,
};

/// Identifies a task encoder loaded into a [`Controller`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct TaskId(pub usize);

/// Identifies a character of a [`Controller`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct CharacterId(pub usize);

/// One future pose of a joint-conditioning prompt (owned form of [`PoseTarget`]).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct PromptTarget {
    /// Seconds from now until the pose should be reached.
    pub time_offset: f32,
    /// Per-body targets (conditioning bodies only).
    pub bodies: Vec<JointTarget>,
    /// Target root yaw (rad), if constrained.
    pub root_heading: Option<f32>,
    /// Target root world xy velocity (m/s), if constrained.
    pub root_velocity: Option<[f32; 2]>,
}

impl PromptTarget {
    fn as_pose_target(&self) -> PoseTarget<'_> {
        PoseTarget {
            time_offset: self.time_offset,
            bodies: &self.bodies,
            root_heading: self.root_heading,
            root_velocity: self.root_velocity,
        }
    }
}

/// A character's prior prompt: joint-conditioning targets and an optional text embedding.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Prompt {
    /// Up to as many targets as the model has target-pose tokens; the rest are masked.
    pub targets: Vec<PromptTarget>,
    /// A text embedding of the model's text input size.
    pub text: Option<Vec<f32>>,
}

/// What the engine supplies for one character at one control step.
#[derive(Clone, Copy, Debug)]
pub struct CharacterInput<'a> {
    /// The character.
    pub id: CharacterId,
    /// World states of all bodies, in skeleton order.
    pub bodies: &'a [BodyState],
    /// Ground height under the root.
    pub ground_height: f32,
    /// The active task's observation (task encoder input without the 6 root/head values); empty
    /// when no task is active.
    pub task_obs: &'a [f32],
}

/// One token group's flat inputs for a batch: `[B, count, size]` values and `[B, count]`
/// visibility (1 visible, 0 masked).
struct GroupBuffer {
    kind: TokenKind,
    count: usize,
    size: usize,
    values: Vec<f32>,
    visible: Vec<f32>,
}

/// The flat inputs of one step: self observations, token groups, and per task the rows using it
/// with their encoder inputs.
struct StepBuffers {
    batch: usize,
    self_obs: Vec<f32>,
    groups: Vec<GroupBuffer>,
    task_rows: Vec<Vec<(usize, Vec<f32>)>>,
}

/// A BFM ready to run: the file and its model, immutable and shareable between controllers
/// (one per thread) through an `Arc`.
pub struct LoadedBfm {
    file: BfmFile,
    model: Bfm,
    layout: Option<TargetPoseLayout>,
    head: usize,
}

impl LoadedBfm {
    /// Builds the model of a validated file (CPU).
    pub fn new(file: BfmFile) -> Result<Arc<Self>> {
        let model = Bfm::new(&file, &Device::Cpu, false)?;
        let layout = match file.config.token(TokenKind::TargetPose) {
            Some(_) => Some(TargetPoseLayout::new(&file.config.skeleton)?),
            None => None,
        };
        let head = file.config.skeleton.head_index()?;
        Ok(Arc::new(LoadedBfm {
            file,
            model,
            layout,
            head,
        }))
    }

    /// The file the model was built from.
    pub fn file(&self) -> &BfmFile {
        &self.file
    }
}

/// A task encoder ready to run, checked against the BFM it was built for; shareable through an
/// `Arc`.
pub struct LoadedTaskEncoder {
    file: TaskEncoderFile,
    model: TaskEncoder,
    bfm_hash: String,
}

impl LoadedTaskEncoder {
    /// Checks `file` against `bfm` (hash, token width, input size) and builds its model.
    pub fn new(bfm: &LoadedBfm, file: TaskEncoderFile) -> Result<Arc<Self>> {
        file.check_compatible(&bfm.file)?;
        if file.config.input_size < 6 {
            return Err(Error::Incompatible {
                task: file.config.task.clone(),
                problem: format!(
                    "input size {} is below the 6 root/head values every task input ends with",
                    file.config.input_size
                ),
            });
        }
        let model = TaskEncoder::new(&file, &Device::Cpu, false)?;
        Ok(Arc::new(LoadedTaskEncoder {
            bfm_hash: bfm.file.content_hash().to_string(),
            file,
            model,
        }))
    }

    /// The file the encoder was built from.
    pub fn file(&self) -> &TaskEncoderFile {
        &self.file
    }

    /// Task name.
    pub fn task(&self) -> &str {
        &self.file.config.task
    }

    /// Size of the task observation (encoder input without the 6 root/head values).
    pub fn obs_size(&self) -> usize {
        self.file.config.input_size - 6
    }
}

struct Character {
    task: Option<TaskId>,
    prompt: Prompt,
    history: History,
    rng: ChaCha8Rng,
}

/// Per-thread controller state over a shared BFM: task encoders and character slots.
pub struct Controller {
    bfm: Arc<LoadedBfm>,
    device: Device,
    tasks: Vec<Arc<LoadedTaskEncoder>>,
    characters: Vec<Option<Character>>,
    max_characters: usize,
}

impl Controller {
    /// A controller for a BFM file with no limit on characters (runs on the CPU).
    pub fn new(file: BfmFile) -> Result<Self> {
        Ok(Self::with_shared(LoadedBfm::new(file)?, usize::MAX))
    }

    /// A controller over a shared BFM holding at most `max_characters` characters.
    pub fn with_shared(bfm: Arc<LoadedBfm>, max_characters: usize) -> Self {
        Controller {
            bfm,
            device: Device::Cpu,
            tasks: Vec::new(),
            characters: Vec::new(),
            max_characters,
        }
    }

    /// The shared BFM.
    pub fn shared_bfm(&self) -> &Arc<LoadedBfm> {
        &self.bfm
    }

    /// The loaded BFM file.
    pub fn bfm(&self) -> &BfmFile {
        &self.bfm.file
    }

    /// Adds a task encoder, checking that it was trained for this BFM.
    pub fn add_task(&mut self, encoder: &TaskEncoderFile) -> Result<TaskId> {
        let loaded = LoadedTaskEncoder::new(&self.bfm, encoder.clone())?;
        self.add_shared_task(loaded)
    }

    /// Adds an already loaded (shared) task encoder; adding the same one twice returns its id.
    pub fn add_shared_task(&mut self, encoder: Arc<LoadedTaskEncoder>) -> Result<TaskId> {
        if encoder.bfm_hash != self.bfm.file.content_hash() {
            return Err(Error::Incompatible {
                task: encoder.task().to_string(),
                problem: "loaded for another BFM".into(),
            });
        }
        if let Some(i) = self.tasks.iter().position(|t| Arc::ptr_eq(t, &encoder)) {
            return Ok(TaskId(i));
        }
        self.tasks.push(encoder);
        Ok(TaskId(self.tasks.len() - 1))
    }

    /// The task named `name`, if loaded.
    pub fn task_by_name(&self, name: &str) -> Option<TaskId> {
        self.tasks.iter().position(|t| t.task() == name).map(TaskId)
    }

    /// Size of the task observation a character with `task` must supply.
    pub fn task_obs_size(&self, task: TaskId) -> Result<usize> {
        Ok(self.task(task)?.obs_size())
    }

    fn task(&self, id: TaskId) -> Result<&Arc<LoadedTaskEncoder>> {
        self.tasks.get(id.0).ok_or_else(|| {
            Error::argument(
                "task",
                format!("no task {} (loaded: {})", id.0, self.tasks.len()),
            )
        })
    }

    /// Adds a character standing in `pose` (its history is filled with it); `seed` drives its
    /// sampled actions.
    pub fn add_character(&mut self, pose: &[BodyState], seed: u64) -> Result<CharacterId> {
        let mut history = History::from_config(&self.bfm.file.config)?;
        history.reset(pose)?;
        let c = Character {
            task: None,
            prompt: Prompt::default(),
            history,
            rng: ChaCha8Rng::seed_from_u64(seed),
        };
        let slot = match self.characters.iter().position(Option::is_none) {
            Some(i) => {
                self.characters[i] = Some(c);
                i
            }
            None if self.characters.len() < self.max_characters => {
                self.characters.push(Some(c));
                self.characters.len() - 1
            }
            None => {
                return Err(Error::argument(
                    "character",
                    format!(
                        "the controller is full ({} characters)",
                        self.max_characters
                    ),
                ))
            }
        };
        Ok(CharacterId(slot))
    }

    /// Removes a character; its id may be reused.
    pub fn remove_character(&mut self, id: CharacterId) -> Result<()> {
        self.character_mut(id)?;
        self.characters[id.0] = None;
        Ok(())
    }

    /// Restarts a character's history from `pose` (e.g. after a teleport or respawn).
    pub fn reset_character(&mut self, id: CharacterId, pose: &[BodyState]) -> Result<()> {
        self.character_mut(id)?.history.reset(pose)
    }

    /// Sets (or clears) the character's task; it takes effect on the next step.
    pub fn set_task(&mut self, id: CharacterId, task: Option<TaskId>) -> Result<()> {
        if let Some(t) = task {
            self.task(t)?;
        }
        self.character_mut(id)?.task = task;
        Ok(())
    }

    /// The character's active task.
    pub fn active_task(&self, id: CharacterId) -> Result<Option<TaskId>> {
        Ok(self.character(id)?.task)
    }

    /// Sets the character's prior prompt (checked against the model's token counts and sizes).
    pub fn set_prompt(&mut self, id: CharacterId, prompt: Prompt) -> Result<()> {
        let c = &self.bfm.file.config;
        let max = c.token(TokenKind::TargetPose).map_or(0, |t| t.count);
        if prompt.targets.len() > max {
            return Err(Error::argument(
                "prompt.targets",
                format!(
                    "{} targets given, the model has {max} target-pose tokens",
                    prompt.targets.len()
                ),
            ));
        }
        if let Some(text) = &prompt.text {
            let size = c
                .token(TokenKind::Text)
                .ok_or_else(|| Error::argument("prompt.text", "the model has no text token"))?
                .input_size;
            if text.len() != size {
                return Err(Error::argument(
                    "prompt.text",
                    format!("expected {size} values, found {}", text.len()),
                ));
            }
        }
        self.character_mut(id)?.prompt = prompt;
        Ok(())
    }

    fn character(&self, id: CharacterId) -> Result<&Character> {
        self.characters
            .get(id.0)
            .and_then(Option::as_ref)
            .ok_or_else(|| Error::argument("character", format!("no character {}", id.0)))
    }

    fn character_mut(&mut self, id: CharacterId) -> Result<&mut Character> {
        self.characters
            .get_mut(id.0)
            .and_then(Option::as_mut)
            .ok_or_else(|| Error::argument("character", format!("no character {}", id.0)))
    }

    /// One control step for a batch of characters: writes `inputs.len() x action_size` action
    /// means into `means`, and, if given, actions sampled from `Normal(mean, sigma)` with each
    /// character's own random stream into `sampled`. Each character's history advances by one
    /// frame. Nothing changes when an error is returned.
    pub fn step(
        &mut self,
        inputs: &[CharacterInput<'_>],
        means: &mut [f32],
        sampled: Option<&mut [f32]>,
    ) -> Result<()> {
        let c = self.bfm.file.config.clone();
        let b = inputs.len();
        let a = c.action_size;
        if means.len() != b * a {
            return Err(Error::argument(
                "means",
                format!("expected {} values, found {}", b * a, means.len()),
            ));
        }
        if let Some(s) = &sampled {
            if s.len() != b * a {
                return Err(Error::argument(
                    "sampled",
                    format!("expected {} values, found {}", b * a, s.len()),
                ));
            }
        }
        if b == 0 {
            return Ok(());
        }
        for (i, inp) in inputs.iter().enumerate() {
            self.character(inp.id)?;
            if inputs[..i].iter().any(|o| o.id == inp.id) {
                return Err(Error::argument(
                    "inputs",
                    format!("character {} appears twice", inp.id.0),
                ));
            }
        }
        let buffers = self.build_inputs(inputs)?;
        let mu = self.forward_candle(buffers)?;
        if let Some(i) = mu.iter().position(|v| !v.is_finite()) {
            return Err(Error::argument(
                "inputs",
                format!("the model produced a non-finite action for row {}", i / a),
            ));
        }
        // Everything that can fail has been checked: commit the step.
        means.copy_from_slice(&mu);
        let sigma = c.action_log_sigma.exp();
        let mut sampled = sampled;
        for (row, inp) in inputs.iter().enumerate() {
            let ch = self.characters[inp.id.0].as_mut().expect("checked above");
            ch.history.push(inp.bodies)?;
            if let Some(s) = sampled.as_deref_mut() {
                for j in 0..a {
                    let n: f32 = StandardNormal.sample(&mut ch.rng);
                    s[row * a + j] = mu[row * a + j] + sigma * n;
                }
            }
        }
        Ok(())
    }

    /// Builds the flat token inputs of a batch from the characters' state (validating them).
    fn build_inputs(&self, inputs: &[CharacterInput<'_>]) -> Result<StepBuffers> {
        let c = &self.bfm.file.config;
        let b = inputs.len();
        let s_size = c.self_obs_size();
        let mut self_obs = vec![0f32; b * s_size];
        let mut groups: Vec<GroupBuffer> = c
            .tokens
            .iter()
            .filter(|t| {
                !matches!(
                    t.kind,
                    TokenKind::State | TokenKind::Task | TokenKind::Object
                )
            })
            .map(|t| GroupBuffer {
                kind: t.kind,
                count: t.count,
                size: t.input_size,
                values: vec![0f32; b * t.count * t.input_size],
                visible: vec![0f32; b * t.count],
            })
            .collect();
        let mut task_rows: Vec<Vec<(usize, Vec<f32>)>> =
            (0..self.tasks.len()).map(|_| Vec::new()).collect();
        for (row, inp) in inputs.iter().enumerate() {
            let ch = self.character(inp.id)?;
            self_observation(
                &c.skeleton,
                inp.bodies,
                inp.ground_height,
                &mut self_obs[row * s_size..(row + 1) * s_size],
            )?;
            for g in groups.iter_mut() {
                let (count, size) = (g.count, g.size);
                let vals = &mut g.values[row * count * size..(row + 1) * count * size];
                let vis = &mut g.visible[row * count..(row + 1) * count];
                match g.kind {
                    TokenKind::History => {
                        ch.history.write_tokens(inp.bodies, vals)?;
                        vis.fill(1.0);
                    }
                    TokenKind::TargetPose => {
                        let layout = self
                            .bfm
                            .layout
                            .as_ref()
                            .expect("layout exists with a target-pose token");
                        for (k, t) in ch.prompt.targets.iter().enumerate() {
                            let visible = layout.write(
                                inp.bodies,
                                &t.as_pose_target(),
                                &mut vals[k * size..(k + 1) * size],
                            )?;
                            vis[k] = if visible { 1.0 } else { 0.0 };
                        }
                    }
                    TokenKind::Text => {
                        if let Some(text) = &ch.prompt.text {
                            write_text_token(text, vals)?;
                            vis[0] = 1.0;
                        }
                    }
                    TokenKind::Terrain => {
                        write_flat_terrain(inp.bodies, inp.ground_height, vals)?;
                        vis.fill(1.0);
                    }
                    _ => unreachable!("filtered above"),
                }
            }
            match ch.task {
                Some(t) => {
                    let task = &self.tasks[t.0];
                    if inp.task_obs.len() != task.obs_size() {
                        return Err(Error::argument(
                            "task_obs",
                            format!(
                                "character {}: task `{}` takes {} values, found {}",
                                inp.id.0,
                                task.task(),
                                task.obs_size(),
                                inp.task_obs.len()
                            ),
                        ));
                    }
                    let mut x = vec![0f32; task.obs_size() + 6];
                    task_encoder_input(inp.task_obs, inp.bodies, self.bfm.head, &mut x)?;
                    task_rows[t.0].push((row, x));
                }
                None if !inp.task_obs.is_empty() => {
                    return Err(Error::argument(
                        "task_obs",
                        format!(
                            "character {} has no active task but {} task values were given",
                            inp.id.0,
                            inp.task_obs.len()
                        ),
                    ))
                }
                None => {}
            }
        }
        Ok(StepBuffers {
            batch: b,
            self_obs,
            groups,
            task_rows,
        })
    }

    /// Runs the candle model on built inputs: `[B, action_size]` action means.
    fn forward_candle(&self, buffers: StepBuffers) -> Result<Vec<f32>> {
        let c = &self.bfm.file.config;
        let StepBuffers {
            batch: b,
            self_obs,
            groups,
            task_rows,
        } = buffers;
        let s_size = c.self_obs_size();
        let mut inputs_b = BfmInputs::new(Tensor::from_vec(self_obs, (b, s_size), &self.device)?);
        for GroupBuffer {
            kind,
            count,
            size,
            values: vals,
            visible: vis,
        } in groups
        {
            let spec = c.token(kind).expect("group from config");
            let visible = spec
                .maskable
                .then(|| Tensor::from_vec(vis, (b, count), &self.device))
                .transpose()?;
            inputs_b = inputs_b.with(
                kind,
                Tensor::from_vec(vals, (b, count, size), &self.device)?,
                visible,
            );
        }
        if c.token(TokenKind::Task).is_some() && task_rows.iter().any(|r| !r.is_empty()) {
            let d = c.transformer.d_model;
            let mut token = vec![0f32; b * d];
            let mut vis = vec![0f32; b];
            for (t, rows) in task_rows.iter().enumerate().filter(|(_, r)| !r.is_empty()) {
                let enc = &self.tasks[t].model;
                let n = enc.config().input_size;
                let flat: Vec<f32> = rows.iter().flat_map(|(_, x)| x.iter().copied()).collect();
                let out: Vec<f32> = enc
                    .forward(&Tensor::from_vec(flat, (rows.len(), n), &self.device)?)?
                    .flatten_all()?
                    .to_vec1()?;
                for (k, (row, _)) in rows.iter().enumerate() {
                    token[row * d..(row + 1) * d].copy_from_slice(&out[k * d..(k + 1) * d]);
                    vis[*row] = 1.0;
                }
            }
            let visible = vis
                .contains(&0.0)
                .then(|| Tensor::from_vec(vis, (b, 1), &self.device))
                .transpose()?;
            inputs_b = inputs_b.with(
                TokenKind::Task,
                Tensor::from_vec(token, (b, 1, d), &self.device)?,
                visible,
            );
        }
        Ok(self
            .bfm
            .model
            .forward(&inputs_b)?
            .mu
            .flatten_all()?
            .to_vec1()?)
    }
}

/// PD target angles (rad) from actions: `pi * clamp(a, -1, 1)` per degree of freedom.
pub fn pd_targets(actions: &[f32], out: &mut [f32]) -> Result<()> {
    if actions.len() != out.len() {
        return Err(Error::argument(
            "out",
            format!("expected {} values, found {}", actions.len(), out.len()),
        ));
    }
    for (o, a) in out.iter_mut().zip(actions) {
        *o = std::f32::consts::PI * a.clamp(-1.0, 1.0);
    }
    Ok(())
}
