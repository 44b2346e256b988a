//! The simulator's vectorised environments seen through the runtime's observation code: the
//! fields a BFM policy and the critic consume (self observation, history tokens, terrain, task
//! encoder input), built by exactly the functions the runtime and the C ABI use.
//!
//! With [`SimTaskEnv::with_prompt`] and a BFM that has a `target_pose` token group, the task's
//! joint-conditioning prompt ([`VecEnv::prompt`]) is also observed: `target_pose`
//! (`count x input_size` per environment, built by the runtime's [`TargetPoseLayout`]) and
//! `target_pose_visible` (`count` per environment, 1.0 visible / 0.0 masked). Prompt targets with
//! the same time offset form one token; tasks without a prompt (Long Jump) give all-masked tokens.

use anyhow::{bail, Result};
use tasktokens_runtime::config::{BfmConfig, Skeleton, TokenKind};
use tasktokens_runtime::controller::{Prompt as RuntimePrompt, PromptTarget};
use tasktokens_runtime::observation::{
    self_observation, write_flat_terrain, BodyState, History, JointTarget, PoseTarget,
    TargetPoseLayout,
};

use crate::ppo::{ObsSpec, StepOutcome, VecEnv as PpoVecEnv};
use crate::sim::tasks::{Prompt, TaskKind};
use crate::sim::vec_env::{VecEnv, VecEnvConfig};
use crate::sim::CharacterModel;

/// The compact BFM configuration ([`BfmConfig::compact_smpl`]) on `character`'s skeleton: what
/// a random BFM (`--random-bfm`) and a distilled student are made of.
pub fn compact_config(character: &CharacterModel) -> BfmConfig {
    let skeleton = character.skeleton();
    let mut config = BfmConfig::compact_smpl();
    for t in &mut config.tokens {
        match t.kind {
            TokenKind::State => t.input_size = skeleton.self_obs_size(),
            TokenKind::History => t.input_size = skeleton.history_frame_size() + 1,
            TokenKind::TargetPose => t.input_size = skeleton.target_pose_size(),
            _ => {}
        }
    }
    config.action_size = character.num_dofs();
    config.skeleton = skeleton;
    config
}

/// Checks that a BFM's skeleton is the simulated character's: the same bodies in the same
/// order, with the same parents and joint degrees of freedom, and the same conditioning bodies
/// and head; the error names the first difference.
pub fn check_skeleton(bfm: &Skeleton, character: &CharacterModel) -> Result<()> {
    let sim = character.skeleton();
    let describe = |s: &Skeleton, i: usize| match s.bodies.get(i) {
        None => "no body".to_string(),
        Some(b) => format!(
            "{:?} (parent {}, {} dofs)",
            b.name,
            b.parent
                .and_then(|p| s.bodies.get(p))
                .map_or("none".to_string(), |p| format!("{:?}", p.name)),
            b.dofs
        ),
    };
    let n = bfm.bodies.len().max(sim.bodies.len());
    for i in 0..n {
        let (a, b) = (bfm.bodies.get(i), sim.bodies.get(i));
        if a != b {
            bail!(
                "the BFM's skeleton does not match the simulated character: body {i} is {} in the BFM and {} in the character's MJCF ({} bodies against {})",
                describe(bfm, i),
                describe(&sim, i),
                bfm.bodies.len(),
                sim.bodies.len()
            );
        }
    }
    if bfm.conditioning_bodies != sim.conditioning_bodies || bfm.head != sim.head {
        bail!(
            "the BFM's conditioning bodies {:?} (head {:?}) are not the simulated character's {:?} (head {:?}); name the character's with --body-roles",
            bfm.conditioning_bodies,
            bfm.head,
            sim.conditioning_bodies,
            sim.head
        );
    }
    Ok(())
}

/// Name of the target-pose observation field (the BFM's token group name).
pub const TARGET_POSE: &str = "target_pose";
/// Name of the text-token field (the BFM's text input size per environment).
pub const TEXT: &str = "text";
/// Name of the text-token visibility field (1 value per environment: 1.0 when the task's
/// current prompt has a text, else 0.0).
pub const TEXT_VISIBLE: &str = "text_visible";
/// Reads a text embedding (e.g. a CLIP embedding of a task's text prompt) from a JSON file
/// holding one array of numbers.
pub fn read_text_embedding(path: &std::path::Path) -> Result<Vec<f32>> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| anyhow::anyhow!("reading the text embedding {}: {e}", path.display()))?;
    serde_json::from_str(&text).map_err(|e| {
        anyhow::anyhow!(
            "{}: expected a JSON array of numbers (the text embedding): {e}",
            path.display()
        )
    })
}

/// Name of the task observation field (the task encoder input without the world Pelvis and
/// Head coordinates: translation invariant, for policies that see no normalisation).
pub const TASK_OBS: &str = "task_obs";
/// Name of the target-pose visibility field (`count` values per environment, 1.0 / 0.0).
pub const TARGET_POSE_VISIBLE: &str = "target_pose_visible";
/// Field of the task's reference action (69), present where the task authors one (Goals with
/// the reference gait): the MLP expert adds it to its output.
pub const REFERENCE_ACTION: &str = "reference_action";

/// The target-pose token group observed from the task's prompt.
struct PromptFields {
    layout: TargetPoseLayout,
    count: usize,
    size: usize,
}

/// Groups a task's prompt targets into pose targets (one per distinct time offset, in order of
/// first appearance), with body roles resolved to skeleton indices: role `k` of
/// [`crate::sim::character::BodyRole::CONDITIONING`] is the skeleton's conditioning body `k`.
fn pose_targets(
    config: &BfmConfig,
    task: TaskKind,
    prompt: &Prompt,
    count: usize,
) -> Result<Vec<PromptTarget>> {
    let mut poses: Vec<PromptTarget> = Vec::new();
    for t in &prompt.targets {
        let Some(body) = config
            .skeleton
            .conditioning_bodies
            .get(t.body.index())
            .and_then(|name| config.skeleton.body_index(name))
        else {
            bail!(
                "task {task:?}: the prompt's {} body is not among the BFM's conditioning bodies {:?}",
                t.body.name(),
                config.skeleton.conditioning_bodies
            );
        };
        let k = match poses.iter().position(|p| p.time_offset == t.time_offset) {
            Some(k) => k,
            None => {
                poses.push(PromptTarget {
                    time_offset: t.time_offset,
                    bodies: Vec::new(),
                    root_heading: None,
                    root_velocity: None,
                });
                poses.len() - 1
            }
        };
        let pose = &mut poses[k];
        match pose.bodies.iter_mut().find(|b| b.body == body) {
            Some(b) => {
                b.position = t.position.or(b.position);
                b.rotation = t.rotation.or(b.rotation);
            }
            None => pose.bodies.push(JointTarget {
                body,
                position: t.position,
                rotation: t.rotation,
            }),
        }
        pose.root_heading = t.root_heading.or(pose.root_heading);
        pose.root_velocity = t.root_velocity.or(pose.root_velocity);
    }
    if poses.len() > count {
        bail!(
            "task {task:?}: the prompt has {} target poses (distinct time offsets) but the BFM has {count} target-pose tokens",
            poses.len()
        );
    }
    Ok(poses)
}

/// A task's prompt as the runtime takes it ([`Controller::set_prompt`]), for a BFM of `config`:
/// one target per distinct time offset, body roles resolved to skeleton indices. The text
/// prompt is not carried (the runtime takes an embedding, not a name).
///
/// [`Controller::set_prompt`]: tasktokens_runtime::controller::Controller::set_prompt
pub fn runtime_prompt(
    config: &BfmConfig,
    task: TaskKind,
    prompt: &Prompt,
) -> Result<RuntimePrompt> {
    let count = config.token(TokenKind::TargetPose).map_or(0, |t| t.count);
    Ok(RuntimePrompt {
        targets: pose_targets(config, task, prompt, count)?,
        text: None,
    })
}

/// A simulator task as a PPO environment.
pub struct SimTaskEnv {
    env: VecEnv,
    config: BfmConfig,
    histories: Vec<History>,
    has_history: bool,
    terrain: usize,
    bodies: usize,
    task: TaskKind,
    prompt: Option<PromptFields>,
    text: Option<Vec<f32>>,
}

impl SimTaskEnv {
    /// The start statistics, where the environments adapt their starts
    /// ([`crate::sim::vec_env::VecEnvConfig::adaptive_starts`]).
    pub fn adaptive_starts(&self) -> Option<&crate::sim::adaptive_starts::AdaptiveStarts> {
        self.env.adaptive_starts()
    }

    /// Vectorised simulator environments observed as `config`'s model expects. Fails when the
    /// model's skeleton does not match the simulated character.
    pub fn new(cfg: VecEnvConfig, config: &BfmConfig) -> Result<Self> {
        let (kind, settings) = (cfg.task, cfg.clone());
        Self::with_tasks(cfg, config, &|_| kind.build_for(&settings))
    }

    /// As [`Self::new`], environment `i` running the task `make(i)` ([`VecEnv::with_tasks`]).
    pub fn with_tasks(
        cfg: VecEnvConfig,
        config: &BfmConfig,
        make: &dyn Fn(usize) -> Box<dyn crate::sim::tasks::Task>,
    ) -> Result<Self> {
        let task = cfg.task;
        check_skeleton(&config.skeleton, &cfg.character)?;
        if matches!(task, TaskKind::Track | TaskKind::GoalsGait) && !cfg.character.is_smpl() {
            bail!(
                "task {task:?} is written for the SMPL humanoid (its motion clips and reference gait name SMPL's 24 bodies with three hinges each); this character has {} bodies starting {:?}: pretrain it with the goals task",
                cfg.character.num_bodies(),
                cfg.character
                    .mjcf
                    .bodies
                    .iter()
                    .take(4)
                    .map(|b| b.name.as_str())
                    .collect::<Vec<_>>()
            );
        }
        if config.action_size != cfg.character.num_dofs() {
            bail!(
                "the BFM acts on {} values but the character has {} hinges",
                config.action_size,
                cfg.character.num_dofs()
            );
        }
        let mut env = VecEnv::with_tasks(cfg, make);
        env.reset_all();
        let bodies = config.skeleton.num_bodies();
        let n = env.num_envs();
        let has_history = config.token(TokenKind::History).is_some();
        let mut histories = Vec::with_capacity(n);
        for i in 0..n {
            let mut h = History::from_config(config)?;
            h.reset(&env.body_states()[i * bodies..(i + 1) * bodies])?;
            histories.push(h);
        }
        Ok(SimTaskEnv {
            task,
            prompt: None,
            text: None,
            terrain: config.token(TokenKind::Terrain).map_or(0, |t| t.input_size),
            env,
            config: config.clone(),
            histories,
            has_history,
            bodies,
        })
    }

    /// Also observes the task's joint-conditioning prompt as the `target_pose` and
    /// `target_pose_visible` fields (`on`), or not. Fails when asked for a prompt and the BFM has
    /// no target-pose token group.
    pub fn with_prompt(mut self, on: bool) -> Result<Self> {
        self.prompt = if on {
            let Some(t) = self.config.token(TokenKind::TargetPose) else {
                bail!("the BFM has no `target_pose` token group, so it cannot take a prompt");
            };
            let layout = TargetPoseLayout::new(&self.config.skeleton)?;
            if layout.token_size() != t.input_size {
                bail!(
                    "the BFM's target-pose tokens take {} values but its skeleton's layout writes {}",
                    t.input_size,
                    layout.token_size()
                );
            }
            Some(PromptFields {
                layout,
                count: t.count,
                size: t.input_size,
            })
        } else {
            None
        };
        Ok(self)
    }

    /// Also observes the text token (`on` with an embedding of the BFM's text input size, e.g.
    /// a CLIP embedding of the task's text prompt, Strike's "a person performs a kick"): the
    /// token is visible while the task's current prompt has a text. Fails when the BFM has no
    /// text token or the embedding has another size.
    pub fn with_text(mut self, embedding: Option<Vec<f32>>) -> Result<Self> {
        if let Some(e) = &embedding {
            let Some(t) = self.config.token(TokenKind::Text) else {
                bail!("the BFM has no `text` token group, so it cannot take a text embedding");
            };
            if e.len() != t.input_size {
                bail!(
                    "the text embedding has {} values but the BFM's text token takes {}",
                    e.len(),
                    t.input_size
                );
            }
            if e.iter().any(|v| !v.is_finite()) {
                bail!("the text embedding has non-finite values");
            }
        }
        self.text = embedding;
        Ok(self)
    }

    /// Whether the prompt fields are observed.
    pub fn has_prompt(&self) -> bool {
        self.prompt.is_some()
    }

    /// Writes environment `i`'s target-pose tokens and visibility.
    fn write_prompt(
        &self,
        p: &PromptFields,
        i: usize,
        bodies: &[BodyState],
        values: &mut [f32],
        visible: &mut [f32],
    ) -> Result<()> {
        values.fill(0.0);
        visible.fill(0.0);
        let Some(prompt) = self.env.prompt(i) else {
            return Ok(());
        };
        for (k, pose) in pose_targets(&self.config, self.task, &prompt, p.count)?
            .iter()
            .enumerate()
        {
            let target = PoseTarget {
                time_offset: pose.time_offset,
                bodies: &pose.bodies,
                root_heading: pose.root_heading,
                root_velocity: pose.root_velocity,
            };
            let v = p
                .layout
                .write(bodies, &target, &mut values[k * p.size..(k + 1) * p.size])
                .map_err(|e| anyhow::anyhow!("task {:?}: prompt target {k}: {e}", self.task))?;
            visible[k] = if v { 1.0 } else { 0.0 };
        }
        Ok(())
    }

    /// The underlying simulator environments.
    pub fn sim(&mut self) -> &mut VecEnv {
        &mut self.env
    }
}

impl PpoVecEnv for SimTaskEnv {
    fn num_envs(&self) -> usize {
        self.env.num_envs()
    }

    fn action_size(&self) -> usize {
        self.env.action_size()
    }

    fn obs_spec(&self) -> ObsSpec {
        let mut fields = vec![("self_obs".to_string(), self.config.self_obs_size())];
        if self.has_history {
            fields.push(("history".into(), self.histories[0].output_size()));
        }
        if self.terrain > 0 {
            fields.push(("terrain".into(), self.terrain));
        }
        if let Some(p) = &self.prompt {
            fields.push((TARGET_POSE.into(), p.count * p.size));
            fields.push((TARGET_POSE_VISIBLE.into(), p.count));
        }
        if let Some(e) = &self.text {
            fields.push((TEXT.into(), e.len()));
            fields.push((TEXT_VISIBLE.into(), 1));
        }
        fields.push((TASK_OBS.into(), self.env.obs_size()));
        fields.push(("task_input".into(), self.env.encoder_input_size()));
        if let Some(r) = self.env.reference_actions() {
            fields.push((REFERENCE_ACTION.into(), r.len() / self.num_envs()));
        }
        ObsSpec {
            fields,
            critic: vec!["self_obs".into(), "task_input".into()],
        }
    }

    fn observe(&mut self) -> Result<Vec<Vec<f32>>> {
        let n = self.num_envs();
        let s = self.config.self_obs_size();
        let ground = self.env.ground_heights();
        let states = self.env.body_states();
        let mut self_obs = vec![0f32; n * s];
        let hsize = if self.has_history {
            self.histories[0].output_size()
        } else {
            0
        };
        let mut history = vec![0f32; n * hsize];
        let mut terrain = vec![0f32; n * self.terrain];
        let (pc, ps) = self.prompt.as_ref().map_or((0, 0), |p| (p.count, p.size));
        let mut target_pose = vec![0f32; n * pc * ps];
        let mut target_visible = vec![0f32; n * pc];
        for i in 0..n {
            let bodies = &states[i * self.bodies..(i + 1) * self.bodies];
            self_observation(
                &self.config.skeleton,
                bodies,
                ground[i],
                &mut self_obs[i * s..(i + 1) * s],
            )?;
            if self.has_history {
                self.histories[i].write_tokens(bodies, &mut history[i * hsize..(i + 1) * hsize])?;
            }
            if self.terrain > 0 {
                write_flat_terrain(
                    bodies,
                    ground[i],
                    &mut terrain[i * self.terrain..(i + 1) * self.terrain],
                )?;
            }
            if let Some(p) = &self.prompt {
                self.write_prompt(
                    p,
                    i,
                    bodies,
                    &mut target_pose[i * pc * ps..(i + 1) * pc * ps],
                    &mut target_visible[i * pc..(i + 1) * pc],
                )?;
            }
        }
        let mut out = vec![self_obs];
        if self.has_history {
            out.push(history);
        }
        if self.terrain > 0 {
            out.push(terrain);
        }
        if self.prompt.is_some() {
            out.push(target_pose);
            out.push(target_visible);
        }
        if let Some(e) = &self.text {
            let mut values = Vec::with_capacity(n * e.len());
            let mut visible = Vec::with_capacity(n);
            for i in 0..n {
                let on = self.env.prompt(i).is_some_and(|p| p.text.is_some());
                visible.push(if on { 1.0 } else { 0.0 });
                values.extend_from_slice(e);
            }
            out.push(values);
            out.push(visible);
        }
        let (obs, input) = (self.env.obs_size(), self.env.encoder_input_size());
        let inputs = self.env.encoder_inputs();
        out.push(
            inputs
                .chunks(input)
                .flat_map(|row| &row[..obs])
                .copied()
                .collect(),
        );
        out.push(inputs.to_vec());
        if let Some(r) = self.env.reference_actions() {
            out.push(r.to_vec());
        }
        Ok(out)
    }

    fn step(&mut self, actions: &[f32]) -> Result<StepOutcome> {
        let b = self.bodies;
        // The observed pose becomes the newest history frame, then the world moves on.
        for (i, h) in self.histories.iter_mut().enumerate() {
            h.push(&self.env.body_states()[i * b..(i + 1) * b])?;
        }
        self.env.step(actions);
        let dones = self.env.dones().to_vec();
        for (i, d) in dones.iter().enumerate() {
            if *d {
                self.histories[i].reset(&self.env.body_states()[i * b..(i + 1) * b])?;
            }
        }
        Ok(StepOutcome {
            rewards: self.env.rewards().to_vec(),
            successes: self
                .env
                .episode_ends()
                .iter()
                .map(|e| e.as_ref().is_some_and(|e| e.success))
                .collect(),
            truncated: self
                .env
                .episode_ends()
                .iter()
                .map(|e| e.as_ref().is_some_and(|e| !e.terminated))
                .collect(),
            dones,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::character::BodyRole;
    use crate::sim::tasks::PromptTarget;

    fn target(time_offset: f32, body: BodyRole) -> PromptTarget {
        PromptTarget {
            time_offset,
            body,
            position: Some([1.0, 0.0, 0.9]),
            rotation: None,
            root_heading: None,
            root_velocity: None,
        }
    }

    #[test]
    fn prompt_targets_group_by_time_and_too_many_is_an_error_naming_the_task() {
        let config = BfmConfig::compact_smpl();
        let mut p = Prompt {
            targets: vec![target(0.1, BodyRole::Root), target(1.0, BodyRole::Head)],
            text: None,
        };
        p.targets.push(PromptTarget {
            rotation: Some([0.0, 0.0, 0.0, 1.0]),
            root_heading: Some(0.5),
            ..target(0.1, BodyRole::Head)
        });
        let poses = pose_targets(&config, TaskKind::Steering, &p, 11).unwrap();
        assert_eq!(poses.len(), 2);
        assert_eq!(poses[0].bodies.len(), 2);
        assert_eq!(poses[0].root_heading, Some(0.5));
        assert_eq!(
            poses[1].bodies[0].body,
            config.skeleton.body_index("Head").unwrap()
        );

        let many = Prompt {
            targets: (0..12)
                .map(|k| target(k as f32 * 0.1, BodyRole::Root))
                .collect(),
            text: None,
        };
        let e = pose_targets(&config, TaskKind::Reach, &many, 11)
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("Reach") && e.contains("12"), "{e}");
        // A skeleton without a right hand among its conditioning bodies: named.
        let hand = Prompt {
            targets: vec![target(0.1, BodyRole::RightHand)],
            text: None,
        };
        let mut short = config.clone();
        short.skeleton.conditioning_bodies.truncate(4);
        let e = pose_targets(&short, TaskKind::Reach, &hand, 11)
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("right_hand"), "{e}");
    }

    #[test]
    fn text_embedding_is_observed_while_the_prompt_has_a_text_and_checked() {
        let config = BfmConfig::compact_smpl();
        let cfg = || VecEnvConfig {
            num_envs: 3,
            task: TaskKind::Strike,
            ..VecEnvConfig::default()
        };
        let size = config.token(TokenKind::Text).unwrap().input_size;
        let mut env = SimTaskEnv::new(cfg(), &config)
            .unwrap()
            .with_text(Some(vec![0.25; size]))
            .unwrap();
        let spec = env.obs_spec();
        let obs = env.observe().unwrap();
        let t = spec.index(TEXT).unwrap();
        let v = spec.index(TEXT_VISIBLE).unwrap();
        assert_eq!(obs[t].len(), 3 * size);
        assert!(obs[t].iter().all(|x| *x == 0.25));
        for (i, vis) in obs[v].iter().enumerate() {
            let has_text = env.env.prompt(i).is_some_and(|p| p.text.is_some());
            assert_eq!(*vis, if has_text { 1.0 } else { 0.0 });
        }
        let e = SimTaskEnv::new(cfg(), &config)
            .unwrap()
            .with_text(Some(vec![0.0; 3]))
            .err()
            .unwrap()
            .to_string();
        assert!(
            e.contains("3 values") && e.contains(&size.to_string()),
            "{e}"
        );
    }

    #[test]
    fn a_task_with_a_reference_action_gets_its_field_and_others_do_not() {
        let config = BfmConfig::compact_smpl();
        let cfg = |task| VecEnvConfig {
            num_envs: 8,
            task,
            ..VecEnvConfig::default()
        };
        let plain = SimTaskEnv::new(cfg(TaskKind::Goals), &config).unwrap();
        assert!(plain.obs_spec().index(REFERENCE_ACTION).is_none());
        let mut env = SimTaskEnv::new(cfg(TaskKind::GoalsGait), &config).unwrap();
        let spec = env.obs_spec();
        let r = spec
            .index(REFERENCE_ACTION)
            .expect("goals_gait authors a reference");
        assert_eq!(spec.fields[r].1, 69);
        let obs = env.observe().unwrap();
        assert_eq!(obs.len(), spec.fields.len());
        // Every episode starts with the gait at rest: the rest pose.
        assert!(obs[r].iter().all(|v| *v == 0.0));
        for _ in 0..10 {
            env.step(&vec![0.0; 8 * 69]).unwrap();
        }
        let obs = env.observe().unwrap();
        assert_eq!(obs[r].as_slice(), env.env.reference_actions().unwrap());
        // The environments with walking goals have started to move their legs.
        let moving = obs[r]
            .chunks(69)
            .filter(|row| row.iter().any(|v| *v != 0.0));
        assert!(moving.count() > 0);
    }

    /// A BFM whose skeleton is not the simulated character's is refused before anything is
    /// simulated, naming the first body that differs and how.
    #[test]
    fn a_bfm_of_another_skeleton_is_refused_naming_the_body() {
        let mut config = BfmConfig::compact_smpl();
        config.skeleton.bodies[6].dofs = 1;
        let e = SimTaskEnv::new(VecEnvConfig::default(), &config)
            .err()
            .unwrap()
            .to_string();
        assert!(
            e.contains("body 6 is \"R_Knee\" (parent \"R_Hip\", 1 dofs) in the BFM and \"R_Knee\" (parent \"R_Hip\", 3 dofs)"),
            "{e}"
        );
        let mut config = BfmConfig::compact_smpl();
        config.skeleton.bodies.pop();
        let e = SimTaskEnv::new(VecEnvConfig::default(), &config)
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("body 23 is no body in the BFM"), "{e}");
        assert!(e.contains("23 bodies against 24"), "{e}");
    }
}
