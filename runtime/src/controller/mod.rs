//! The Rust controller API: one frozen BFM, any number of task encoders, and per-character state
//! (active task, prompt, history, random stream). [`Controller::step`] runs a batch of characters.
//!
//! Steps run on the lean [`crate::engine`]: after warm-up (the first step at a given batch size
//! and set of tasks) a step performs no heap allocation.

use std::sync::Arc;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

use crate::config::TokenKind;
use crate::engine::{Engine, GroupInput, Kernel, StepInput, Workspace};
use crate::error::{Error, Result};
use crate::format::{BfmFile, TaskEncoderFile};
pub use crate::observation::HistoryMasking;
use crate::observation::{
    self_observation, task_encoder_input, write_flat_terrain, write_text_token, BodyState, History,
    JointTarget, PoseTarget, TargetPoseLayout,
};

mod snapshot;
mod staged;

pub use staged::check_body_states;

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

/// A BFM ready to run: the file and its packed inference engine, immutable and shareable between
/// controllers (one per thread) through an `Arc`.
pub struct LoadedBfm {
    file: BfmFile,
    engine: Engine,
    layout: Option<TargetPoseLayout>,
    head: usize,
}

impl LoadedBfm {
    /// Packs the model of a validated file.
    pub fn new(file: BfmFile) -> Result<Arc<Self>> {
        let engine = Engine::new(&file, &[])?;
        let layout = match file.config.token(TokenKind::TargetPose) {
            Some(_) => Some(TargetPoseLayout::new(&file.config.skeleton)?),
            None => None,
        };
        let head = file.config.skeleton.head_index()?;
        Ok(Arc::new(LoadedBfm {
            file,
            engine,
            layout,
            head,
        }))
    }

    /// The file the model was built from.
    pub fn file(&self) -> &BfmFile {
        &self.file
    }

    /// The matrix kernel every controller over this model runs.
    pub fn kernel(&self) -> Kernel {
        self.engine.kernel()
    }
}

/// A task encoder checked against the BFM it is used with; shareable through an `Arc`.
pub struct LoadedTaskEncoder {
    file: TaskEncoderFile,
    bfm_hash: String,
    hash: String,
}

impl LoadedTaskEncoder {
    /// Checks `file` against `bfm` (hash, token width, input size).
    pub fn new(bfm: &LoadedBfm, file: TaskEncoderFile) -> Result<Arc<Self>> {
        // The file itself guarantees `input_size` >= its current-pose values.
        file.check_compatible(&bfm.file)?;
        Ok(Arc::new(LoadedTaskEncoder {
            bfm_hash: bfm.file.content_hash().to_string(),
            hash: file.content_hash()?,
            file,
        }))
    }

    /// The encoder file's content hash ([`TaskEncoderFile::content_hash`]).
    pub fn content_hash(&self) -> &str {
        &self.hash
    }

    /// The file the encoder was built from.
    pub fn file(&self) -> &TaskEncoderFile {
        &self.file
    }

    /// Task name.
    pub fn task(&self) -> &str {
        &self.file.config.task
    }

    /// Size of the task observation (encoder input without its current-pose values).
    pub fn obs_size(&self) -> usize {
        self.file.config.input_size - self.file.config.pose_input.size()
    }

    /// Checks that `task_obs` has [`Self::obs_size`] values (nothing is allocated unless it
    /// fails).
    fn check_task_obs(&self, task_obs: &[f32]) -> Result<()> {
        if task_obs.len() == self.obs_size() {
            return Ok(());
        }
        Err(Error::argument(
            "task_obs",
            format!(
                "task `{}` takes {} values, found {}",
                self.task(),
                self.obs_size(),
                task_obs.len()
            ),
        ))
    }
}

/// One token group's flat inputs for a batch: `[B, count, size]` values and `[B, count]`
/// visibility (1 visible, 0 masked).
struct GroupBuffer {
    kind: TokenKind,
    count: usize,
    size: usize,
    maskable: bool,
    values: Vec<f32>,
    visible: Vec<u8>,
}

/// Preallocated flat inputs of one step, sized for `capacity` characters.
#[derive(Default)]
struct StepBuffers {
    capacity: usize,
    self_obs: Vec<f32>,
    groups: Vec<GroupBuffer>,
    tasks: Vec<Option<usize>>,
    task_inputs: Vec<f32>,
    task_stride: usize,
    /// Per character slot, the step number it was last seen in (duplicate detection).
    seen: Vec<u64>,
}

struct Character {
    task: Option<TaskId>,
    prompt: Prompt,
    history: History,
    history_masking: HistoryMasking,
    rng: ChaCha8Rng,
}

/// Per-thread controller state over a shared BFM: task encoders, character slots, and the
/// engine workspace with its scratch memory.
pub struct Controller {
    bfm: Arc<LoadedBfm>,
    engine: Engine,
    workspace: Option<Workspace>,
    buffers: StepBuffers,
    tasks: Vec<Arc<LoadedTaskEncoder>>,
    characters: Vec<Option<Character>>,
    max_characters: usize,
    steps: u64,
    means: Vec<f32>,
    staging: staged::Staging,
}

impl Controller {
    /// A controller for a BFM file with no limit on characters.
    pub fn new(file: BfmFile) -> Result<Self> {
        Ok(Self::with_shared(LoadedBfm::new(file)?, usize::MAX))
    }

    /// A controller over a shared BFM holding at most `max_characters` characters.
    pub fn with_shared(bfm: Arc<LoadedBfm>, max_characters: usize) -> Self {
        Controller {
            engine: bfm.engine.clone(),
            bfm,
            workspace: None,
            buffers: StepBuffers::default(),
            tasks: Vec::new(),
            characters: Vec::new(),
            max_characters,
            steps: 0,
            means: Vec::new(),
            staging: staged::Staging::default(),
        }
    }

    /// Makes sure the workspace and the step buffers hold every character slot and task (called
    /// when characters or tasks are added, so that `step` never allocates). Memory that cannot
    /// be had is an error, and the controller is left as it was.
    fn ensure_capacity(&mut self) -> Result<()> {
        use crate::memory::filled;
        let slots = self.characters.len().max(1);
        let fits = self
            .workspace
            .as_ref()
            .is_some_and(|s| s.max_characters() >= slots);
        if fits && self.buffers.capacity >= slots {
            self.buffers.seen.resize(self.characters.len(), 0);
            return Ok(());
        }
        let cap = slots.next_power_of_two().min(self.max_characters.max(1));
        let c = &self.bfm.file.config;
        let workspace = Workspace::try_new(&self.engine, cap)?;
        let stride = self
            .tasks
            .iter()
            .map(|t| t.file.config.input_size)
            .max()
            .unwrap_or(0);
        let mut groups = Vec::new();
        for t in c.tokens.iter().filter(|t| {
            !matches!(
                t.kind,
                TokenKind::State | TokenKind::Task | TokenKind::Object
            )
        }) {
            groups.push(GroupBuffer {
                kind: t.kind,
                count: t.count,
                size: t.input_size,
                maskable: t.maskable,
                values: filled(cap * t.count * t.input_size, 0.0, "token input buffers")?,
                visible: filled(cap * t.count, 0, "token masks")?,
            });
        }
        let mut seen = filled(self.characters.len(), 0, "character slots")?;
        let old = &self.buffers.seen;
        seen[..old.len().min(self.characters.len())]
            .copy_from_slice(&old[..old.len().min(self.characters.len())]);
        let buffers = StepBuffers {
            capacity: cap,
            self_obs: filled(cap * c.self_obs_size(), 0.0, "self observation buffer")?,
            groups,
            tasks: filled(cap, None, "task slots")?,
            task_inputs: filled(cap * stride, 0.0, "task input buffer")?,
            task_stride: stride,
            seen,
        };
        let means = filled(cap * c.action_size, 0.0, "action buffer")?;
        self.staging.reserve(cap, c.action_size)?;
        // Everything is reserved: commit.
        self.workspace = Some(workspace);
        self.buffers = buffers;
        self.means = means;
        Ok(())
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
        let index = self.engine.add_task(&self.bfm.file, &encoder.file)?;
        debug_assert_eq!(index, self.tasks.len());
        self.tasks.push(encoder);
        // The workspace's scratch depends on the encoders: rebuild it (the old one stays until the
        // new one is had, and the task is undone if it cannot be).
        let old = self.workspace.take();
        if let Err(e) = self.ensure_capacity() {
            self.workspace = old;
            self.tasks.pop();
            self.engine.pop_task();
            return Err(e);
        }
        let most = self.max_task_obs_size();
        self.staging.reserve_task_obs(most);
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

    /// The normalised input task `task`'s encoder reads for this task observation and these
    /// body states: what a step feeds it (for checking a caller's observations against the
    /// trainer's).
    pub fn encoder_input(
        &self,
        task: TaskId,
        task_obs: &[f32],
        bodies: &[BodyState],
    ) -> Result<Vec<f32>> {
        let enc = self.task(task)?;
        enc.check_task_obs(task_obs)?;
        let c = &enc.file.config;
        let mut raw = vec![0.0; c.input_size];
        task_encoder_input(task_obs, bodies, self.bfm.head, c.pose_input, &mut raw)?;
        let mut out = vec![0.0; c.input_size];
        self.engine.normalize_task_input(task.0, &raw, &mut out)?;
        Ok(out)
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
            history_masking: HistoryMasking::default(),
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
        let (n, obs) = (
            self.bfm.file.config.skeleton.num_bodies(),
            self.max_task_obs_size(),
        );
        self.staging.reset(CharacterId(slot), n, obs);
        if let Err(e) = self.ensure_capacity() {
            self.characters[slot] = None;
            while self.characters.last().is_some_and(Option::is_none) {
                self.characters.pop();
            }
            return Err(e);
        }
        Ok(CharacterId(slot))
    }

    /// Removes a character; its id may be reused.
    pub fn remove_character(&mut self, id: CharacterId) -> Result<()> {
        self.character_mut(id)?;
        self.characters[id.0] = None;
        self.staging.reset(id, 0, 0);
        Ok(())
    }

    /// Restarts a character's history from `pose` (e.g. after a teleport or respawn). Under
    /// [`HistoryMasking::MaskInvalid`] its history tokens are hidden again until new frames
    /// exist, as for a newly added character.
    pub fn reset_character(&mut self, id: CharacterId, pose: &[BodyState]) -> Result<()> {
        self.character_mut(id)?.history.reset(pose)
    }

    /// Chooses which of the character's history tokens the model sees (default
    /// [`HistoryMasking::ShowAll`], as Task Tokens' environments); it takes effect on the next
    /// step.
    pub fn set_history_masking(&mut self, id: CharacterId, masking: HistoryMasking) -> Result<()> {
        self.character_mut(id)?.history_masking = masking;
        Ok(())
    }

    /// The character's history masking.
    pub fn history_masking(&self, id: CharacterId) -> Result<HistoryMasking> {
        Ok(self.character(id)?.history_masking)
    }

    /// One flag per history token (1 visible) as the character's next step will use them.
    pub fn history_visibility(&self, id: CharacterId, out: &mut [u8]) -> Result<()> {
        let ch = self.character(id)?;
        ch.history.write_visibility(ch.history_masking, out)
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
        let horizon = c.prompt_horizon;
        if let Some((k, t)) = prompt
            .targets
            .iter()
            .enumerate()
            .find(|(_, t)| !(t.time_offset >= 0.0 && t.time_offset <= horizon))
        {
            return Err(Error::argument(
                format!("prompt.targets[{k}].time_offset"),
                format!(
                    "{} s is outside the model's prompt horizon [0, {horizon}] s",
                    t.time_offset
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
            if let Some(k) = text.iter().position(|v| !v.is_finite()) {
                return Err(Error::argument(
                    "prompt.text",
                    format!("value {k} is {}, not a finite number", text[k]),
                ));
            }
        }
        if let Some(layout) = &self.bfm.layout {
            // Every check of the token writer (conditioning bodies, duplicates, finite values,
            // normalisable rotations) runs now, on a neutral pose, so that no later step can fail
            // on this prompt. Restoring a saved character runs the same checks.
            let neutral = BodyState {
                rotation: [0.0, 0.0, 0.0, 1.0],
                ..BodyState::default()
            };
            let pose = vec![neutral; c.skeleton.num_bodies()];
            let mut token = vec![0.0; layout.token_size()];
            for (k, t) in prompt.targets.iter().enumerate() {
                layout
                    .write(&pose, &t.as_pose_target(), &mut token)
                    .map_err(|e| Error::argument(format!("prompt.targets[{k}]"), e.to_string()))?;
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
    /// frame. Nothing changes when an error is returned. A character's actions are bitwise the
    /// same whatever the batch size and the other characters in the batch.
    pub fn step(
        &mut self,
        inputs: &[CharacterInput<'_>],
        means: &mut [f32],
        sampled: Option<&mut [f32]>,
    ) -> Result<()> {
        let b = inputs.len();
        let a = self.bfm.file.config.action_size;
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
        self.steps += 1;
        for inp in inputs {
            self.character(inp.id)?;
            let seen = &mut self.buffers.seen[inp.id.0];
            if *seen == self.steps {
                return Err(Error::argument(
                    "inputs",
                    format!("character {} appears twice", inp.id.0),
                ));
            }
            *seen = self.steps;
        }
        if b > self.buffers.capacity {
            return Err(Error::argument(
                "inputs",
                format!(
                    "{b} characters, more than the controller holds ({})",
                    self.buffers.capacity
                ),
            ));
        }
        self.build_inputs(inputs)?;
        self.run_engine(b)?;
        let mu = &self.means[..b * a];
        if let Some(i) = mu.iter().position(|v| !v.is_finite()) {
            return Err(Error::NonFiniteOutput {
                what: format!("action (degree of freedom {})", i % a),
            }
            .in_character(inputs[i / a].id.0));
        }
        // Everything that can fail has been checked: commit the step.
        means.copy_from_slice(mu);
        let sigma = self.bfm.file.config.action_log_sigma.exp();
        let mut sampled = sampled;
        for (row, inp) in inputs.iter().enumerate() {
            let ch = self.characters[inp.id.0].as_mut().expect("checked above");
            ch.history.push(inp.bodies)?;
            if let Some(s) = sampled.as_deref_mut() {
                for j in 0..a {
                    let n: f32 = StandardNormal.sample(&mut ch.rng);
                    s[row * a + j] = means[row * a + j] + sigma * n;
                }
            }
        }
        Ok(())
    }

    /// Builds the flat token inputs of a batch into the preallocated buffers (validating them);
    /// an error names the character whose input or state caused it.
    fn build_inputs(&mut self, inputs: &[CharacterInput<'_>]) -> Result<()> {
        for (row, inp) in inputs.iter().enumerate() {
            self.build_row(row, inp)
                .map_err(|e| e.in_character(inp.id.0))?;
        }
        Ok(())
    }

    /// Builds row `row` of the step buffers from one character's input and state.
    fn build_row(&mut self, row: usize, inp: &CharacterInput<'_>) -> Result<()> {
        let c = &self.bfm.file.config;
        let s_size = c.self_obs_size();
        let buf = &mut self.buffers;
        let ch = self.characters[inp.id.0].as_ref().expect("checked by step");
        self_observation(
            &c.skeleton,
            inp.bodies,
            inp.ground_height,
            &mut buf.self_obs[row * s_size..(row + 1) * s_size],
        )?;
        for g in buf.groups.iter_mut() {
            let (count, size) = (g.count, g.size);
            let vals = &mut g.values[row * count * size..(row + 1) * count * size];
            let vis = &mut g.visible[row * count..(row + 1) * count];
            vis.fill(0);
            match g.kind {
                TokenKind::History => {
                    ch.history.write_tokens(inp.bodies, vals)?;
                    ch.history.write_visibility(ch.history_masking, vis)?;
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
                        vis[k] = visible as u8;
                    }
                }
                TokenKind::Text => {
                    if let Some(text) = &ch.prompt.text {
                        write_text_token(text, vals)?;
                        vis[0] = 1;
                    }
                }
                TokenKind::Terrain => {
                    write_flat_terrain(inp.bodies, inp.ground_height, vals)?;
                    vis.fill(1);
                }
                _ => unreachable!("only these groups are buffered"),
            }
        }
        buf.tasks[row] = None;
        match ch.task {
            Some(t) => {
                let task = &self.tasks[t.0];
                task.check_task_obs(inp.task_obs)?;
                let pose = task.file.config.pose_input;
                let x =
                    &mut buf.task_inputs[row * buf.task_stride..][..task.obs_size() + pose.size()];
                task_encoder_input(inp.task_obs, inp.bodies, self.bfm.head, pose, x)?;
                buf.tasks[row] = Some(t.0);
            }
            None if !inp.task_obs.is_empty() => {
                return Err(Error::argument(
                    "task_obs",
                    format!(
                        "no active task, but {} task values were given",
                        inp.task_obs.len()
                    ),
                ))
            }
            None => {}
        }
        Ok(())
    }

    /// Runs the engine on the first `b` rows of the built inputs into `self.means`.
    fn run_engine(&mut self, b: usize) -> Result<()> {
        let buf = &self.buffers;
        // At most one buffered group per token kind: a fixed-size array keeps this allocation-free.
        let mut list = [GroupInput {
            kind: TokenKind::Terrain,
            values: &[],
            visible: None,
        }; 8];
        let n = buf.groups.len();
        for (slot, g) in list.iter_mut().zip(&buf.groups) {
            *slot = GroupInput {
                kind: g.kind,
                values: &g.values[..b * g.count * g.size],
                visible: g.maskable.then(|| &g.visible[..b * g.count]),
            };
        }
        let input = StepInput {
            batch: b,
            self_obs: &buf.self_obs[..b * self.bfm.file.config.self_obs_size()],
            groups: &list[..n],
            tasks: &buf.tasks[..b],
            task_inputs: &buf.task_inputs[..b * buf.task_stride],
            task_input_stride: buf.task_stride,
        };
        let a = self.bfm.file.config.action_size;
        let workspace = self
            .workspace
            .as_mut()
            .expect("ensure_capacity creates the workspace");
        workspace.step(&self.engine, &input, &mut self.means[..b * a])
    }
}

/// PD target angles (rad) from actions: `pi * clamp(a, -1, 1)` per degree of freedom. A
/// non-finite action is refused (nothing is written): a NaN would reach the physics engine.
pub fn pd_targets(actions: &[f32], out: &mut [f32]) -> Result<()> {
    if actions.len() != out.len() {
        return Err(Error::argument(
            "out",
            format!("expected {} values, found {}", actions.len(), out.len()),
        ));
    }
    if let Some(i) = actions.iter().position(|a| !a.is_finite()) {
        return Err(Error::argument(
            "actions",
            format!("actions[{i}] is {}, not a finite number", actions[i]),
        ));
    }
    for (o, a) in out.iter_mut().zip(actions) {
        *o = std::f32::consts::PI * a.clamp(-1.0, 1.0);
    }
    Ok(())
}
