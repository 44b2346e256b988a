//! Vectorised environments: N worlds, each with its task, stepped in parallel with rayon,
//! auto-reset, seeded per environment so that a seed gives bitwise the same trajectories
//! whatever the number of threads.

use std::sync::Arc;
use std::time::Instant;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use tasktokens_runtime::config::PoseInput;
use tasktokens_runtime::observation::{task_encoder_input, BodyState};

use super::adaptive_starts::{AdaptiveStarts, AdaptiveStartsConfig, StartWeights};
use super::character::BodyRole;
use super::character::{CharacterModel, SimConfig};
use super::tasks::{BatchDraws, Prompt, Segment, Task, TaskKind};
use super::world::World;

/// Settings of a [`VecEnv`].
#[derive(Clone, Debug)]
pub struct VecEnvConfig {
    /// Number of environments.
    pub num_envs: usize,
    /// The task every environment runs.
    pub task: TaskKind,
    /// Seed; environment `i` draws from stream `i` of a ChaCha8 generator seeded with it.
    pub seed: u64,
    /// Episode length in control steps (the authors: 999 for training, 299 for evaluation).
    pub max_episode_steps: usize,
    /// Whether a fall or a task's failure rule ends the episode (training). The paper's
    /// evaluation runs every episode to its step limit and scores what happened; the rules'
    /// firing is still reported ([`EpisodeEnd::rule_fired`]).
    pub early_termination: bool,
    /// The current-pose part of the task encoder's input.
    pub pose_input: PoseInput,
    /// Simulation settings.
    pub sim: SimConfig,
    /// The simulated character (default: the shipped humanoid; `--mjcf` gives another).
    pub character: Arc<CharacterModel>,
    /// Simulator settings drawn anew for every episode (none by default).
    pub randomization: SimRandomization,
    /// The pose a reset puts the character in (tasks that start from a clip's pose, Track,
    /// set their own).
    pub start_pose: StartPose,
    /// Direction's prompt turn rate ([`super::tasks::DirectionConfig::prompt_turn_rate`],
    /// rad/s; `None`: the authors' prompt); the other tasks ignore it.
    pub prompt_turn_rate: Option<f32>,
    /// Start episodes more often just before where they fail ([`AdaptiveStarts`]; tasks with
    /// a start timeline, Track); `None` starts them as the task does.
    pub adaptive_starts: Option<AdaptiveStartsConfig>,
}

/// The pose a reset puts the character in, at the episode's start position and heading.
#[derive(
    Clone,
    Copy,
    Debug,
    Default,
    PartialEq,
    Eq,
    serde::Serialize,
    serde::Deserialize,
    clap::ValueEnum,
)]
#[serde(rename_all = "snake_case")]
pub enum StartPose {
    /// The character file's rest pose (the SMPL humanoid's T-pose), as it is built.
    #[default]
    Rest,
    /// The standing clip's pose ([`crate::motion::standing`]): arms lowered to the sides, feet
    /// on the ground, at rest. A BFM distilled from motion capture has seen this pose and
    /// never the T-pose.
    Stand,
}

impl StartPose {
    /// Puts `world`'s character in this pose, at rest, and makes it what later resets restore
    /// ([`World::reset`]); the rest pose is how a world is built, so it changes nothing.
    pub fn apply(self, world: &mut World) {
        if self == StartPose::Stand {
            let model = world.model.clone();
            let (root, local) = crate::motion::standing::standing_clip(&model).sample(0.0);
            let poses = crate::motion::kinematics::body_poses(&model, root, &local);
            world.set_kinematic_state(&poses, None);
            world.save_snapshot();
        }
    }
}

/// Simulator settings drawn uniformly for every episode of every environment, from a stream of
/// their own (the tasks' draws are the same with or without), so that a policy cannot rely on
/// one simulator's compliance: each range is `[low, high]`, `None` keeps `sim`'s value.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SimRandomization {
    /// Scale of every PD gain.
    pub gain_scale: Option<[f32; 2]>,
    /// Ground friction coefficient.
    pub ground_friction: Option<[f32; 2]>,
    /// Solver iterations per physics step (the internal PGS iterations scale with them, 3 per 4).
    pub solver_iterations: Option<[usize; 2]>,
}

impl SimRandomization {
    /// Whether anything is drawn.
    pub fn is_on(&self) -> bool {
        self != &SimRandomization::default()
    }

    /// Whether nothing is drawn.
    pub fn is_off(&self) -> bool {
        !self.is_on()
    }

    /// Checks the ranges: low <= high, gains and friction positive, at least one iteration.
    pub fn validate(&self) -> Result<(), String> {
        for (name, r) in [
            ("gain scale", self.gain_scale),
            ("ground friction", self.ground_friction),
        ] {
            if let Some([lo, hi]) = r {
                if !(lo > 0.0 && lo <= hi && hi.is_finite()) {
                    return Err(format!(
                        "{name} range [{lo}, {hi}] must be positive and low <= high"
                    ));
                }
            }
        }
        if let Some([lo, hi]) = self.solver_iterations {
            if lo == 0 || lo > hi {
                return Err(format!(
                    "solver iterations range [{lo}, {hi}] must start at 1 or more with low <= high"
                ));
            }
        }
        Ok(())
    }

    /// Draws this episode's settings into `world`.
    fn apply(&self, world: &mut World, rng: &mut ChaCha8Rng) {
        if let Some([lo, hi]) = self.gain_scale {
            world.set_gain_scale(rng.random_range(lo..=hi));
        }
        if let Some([lo, hi]) = self.ground_friction {
            world.set_ground_friction(rng.random_range(lo..=hi));
        }
        if let Some([lo, hi]) = self.solver_iterations {
            let n = rng.random_range(lo..=hi);
            world.set_solver_iterations(n, (3 * n).div_ceil(4));
        }
    }
}

impl Default for VecEnvConfig {
    fn default() -> Self {
        VecEnvConfig {
            num_envs: 16,
            task: TaskKind::Direction,
            seed: 0,
            max_episode_steps: 1000,
            early_termination: true,
            pose_input: PoseInput::default(),
            sim: SimConfig::default(),
            character: CharacterModel::default_humanoid(),
            randomization: SimRandomization::default(),
            start_pose: StartPose::default(),
            prompt_turn_rate: None,
            adaptive_starts: None,
        }
    }
}

/// How an episode ended (reported on the step that ended it).
#[derive(Clone, Debug, PartialEq)]
pub struct EpisodeEnd {
    /// The strict per-episode verdict: the task's success test passed (every measured step of
    /// every target segment, for the tasks scored by segment) and no fall or task failure rule
    /// fired before it was settled. With early termination this is the verdict at the rule's
    /// step, without it the same rule applied to the whole episode.
    pub success: bool,
    /// The target segments the episode recorded (one per episode for the per-episode tasks),
    /// the paper's unit of success.
    pub segments: Vec<Segment>,
    /// Ended by a fall or the task's own termination (not by the step limit).
    pub terminated: bool,
    /// A fall or a task failure rule fired at some step (whether or not it ended the episode).
    pub rule_fired: bool,
    /// Sum of rewards over the episode.
    pub episode_return: f32,
    /// Length in control steps.
    pub length: usize,
    /// The task's own measurements of the episode ([`Task::metrics`]).
    pub metrics: Vec<(&'static str, f32)>,
}

struct Env {
    world: World,
    task: Box<dyn Task>,
    rng: ChaCha8Rng,
    /// The simulator settings' own stream ([`SimRandomization`]).
    sim_rng: ChaCha8Rng,
    steps: usize,
    episode_return: f32,
    reward: f32,
    /// The strict verdict, settled when a fall or failure rule first fired.
    settled: Option<bool>,
    end: Option<EpisodeEnd>,
    /// The task's start cell at the end of the last step, before any reset
    /// ([`super::tasks::Task::start_cell`]), where the batch adapts its starts.
    cell: Option<usize>,
}

impl Env {
    fn reset(&mut self, draws: &BatchDraws, cfg: &VecEnvConfig, starts: Option<&StartWeights>) {
        cfg.randomization.apply(&mut self.world, &mut self.sim_rng);
        self.task.set_batch_draws(draws);
        if let Some(w) = starts {
            self.task.set_start_weights(w);
        }
        self.task.reset(&mut self.world, &mut self.rng);
        self.world.clear_object_touches();
        self.steps = 0;
        self.episode_return = 0.0;
        self.settled = None;
    }

    fn step(
        &mut self,
        action: &[f32],
        cfg: &VecEnvConfig,
        draws: &BatchDraws,
        starts: Option<&StartWeights>,
    ) {
        self.world.clear_object_touches();
        self.world.set_assist_velocity(self.task.assist_velocity());
        self.world.step_control(action);
        self.task.set_batch_draws(draws);
        let t = self.task.step(&self.world, &mut self.rng);
        self.cell = starts.and_then(|_| self.task.start_cell());
        self.steps += 1;
        self.reward = t.reward;
        self.episode_return += t.reward;
        let fell = self.task.uses_standard_fall() && self.world.has_fallen();
        let fired = fell || t.terminate;
        if fired && self.settled.is_none() {
            self.settled = Some(self.task.success() && !fell);
        }
        let terminated = fired && cfg.early_termination;
        self.end = if terminated || self.steps >= cfg.max_episode_steps {
            let success = self.settled.unwrap_or_else(|| self.task.success());
            let end = EpisodeEnd {
                success,
                segments: self.task.end_episode(),
                terminated,
                rule_fired: self.settled.is_some(),
                episode_return: self.episode_return,
                length: self.steps,
                metrics: self.task.metrics(),
            };
            self.reset(draws, cfg, starts);
            Some(end)
        } else {
            None
        };
    }
}

/// Stream `stream` of a ChaCha8 generator seeded with `seed`: environment `i` of `n` draws from
/// stream `i`, the batch-wide draws from stream `n`.
pub fn stream_rng(seed: u64, stream: usize) -> ChaCha8Rng {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(stream as u64);
    rng
}

/// Mixed into the seed of the simulator settings' streams ([`SimRandomization`]).
const SIM_RANDOMIZATION_SALT: u64 = 0x51A7_D0A1_2E5E_ED01;

/// N environments of one task, stepped together.
pub struct VecEnv {
    /// Settings.
    pub cfg: VecEnvConfig,
    envs: Vec<Env>,
    obs_size: usize,
    input_size: usize,
    obs: Vec<f32>,
    /// Reference actions, `num_envs x 69`, where the task authors them (else empty).
    references: Vec<f32>,
    states: Vec<BodyState>,
    rewards: Vec<f32>,
    dones: Vec<bool>,
    ends: Vec<Option<EpisodeEnd>>,
    /// The batch-wide draws ([`BatchDraws`]): stream `num_envs` of the seed.
    batch_rng: ChaCha8Rng,
    /// The start statistics, where the batch adapts its starts.
    starts: Option<AdaptiveStarts>,
}

impl VecEnv {
    /// Builds and resets `cfg.num_envs` environments of `cfg.character`.
    pub fn new(cfg: VecEnvConfig) -> Self {
        let kind = cfg.task;
        Self::with_tasks(cfg, &|_| kind.build())
    }

    /// Builds and resets the environments, environment `i` running the task `make(i)` (e.g. a
    /// task configured otherwise than its [`super::tasks::TaskKind`]'s defaults). Every task
    /// must have the same observation and reference-action sizes.
    pub fn with_tasks(cfg: VecEnvConfig, make: &dyn Fn(usize) -> Box<dyn Task>) -> Self {
        let model = cfg.character.clone();
        let envs: Vec<Env> = (0..cfg.num_envs)
            .map(|i| {
                let task = make(i);
                let mut world = World::new(model.clone(), cfg.sim.clone(), &task.scene());
                cfg.start_pose.apply(&mut world);
                Env {
                    world,
                    task,
                    rng: stream_rng(cfg.seed, i),
                    sim_rng: stream_rng(cfg.seed ^ SIM_RANDOMIZATION_SALT, i),
                    steps: 0,
                    episode_return: 0.0,
                    reward: 0.0,
                    settled: None,
                    end: None,
                    cell: None,
                }
            })
            .collect();
        let obs_size = envs.first().map_or(0, |e| e.task.obs_size());
        let n = cfg.num_envs;
        let nb = model.num_bodies();
        let reference = envs
            .first()
            .and_then(|e| e.task.reference_action().map(<[f32]>::len))
            .unwrap_or(0);
        let mut v = VecEnv {
            references: vec![0.0; n * reference],
            input_size: obs_size + cfg.pose_input.size(),
            obs_size,
            obs: vec![0.0; n * (obs_size + cfg.pose_input.size())],
            states: vec![BodyState::default(); n * nb],
            rewards: vec![0.0; n],
            dones: vec![false; n],
            ends: vec![None; n],
            batch_rng: stream_rng(cfg.seed, n),
            starts: None,
            envs,
            cfg,
        };
        if let Some(settings) = &v.cfg.adaptive_starts {
            let layout = v.envs.first().and_then(|e| e.task.start_layout());
            let layout = layout.unwrap_or_else(|| {
                panic!(
                    "adaptive starts: the {:?} task has no start timeline",
                    v.cfg.task
                )
            });
            assert!(
                v.envs
                    .iter()
                    .all(|e| e.task.start_layout().as_ref() == Some(&layout)),
                "adaptive starts: every environment's task must start on the same timeline"
            );
            v.starts = Some(AdaptiveStarts::new(settings.clone(), layout));
        }
        v.reset_all();
        v
    }

    /// Resets every environment (new episodes) and refreshes the buffers.
    pub fn reset_all(&mut self) {
        let draws = self.draw();
        let cfg = &self.cfg;
        let starts = self.starts.as_ref().map(AdaptiveStarts::weights);
        self.envs
            .par_iter_mut()
            .for_each(|e| e.reset(&draws, cfg, starts));
        self.rewards.fill(0.0);
        self.dones.fill(false);
        self.ends.fill(None);
        self.gather();
    }

    /// Applies one action per environment (`num_envs x 69`, row-major) and advances one control
    /// step. Environments whose episode ended are reset at once: their observations and body
    /// states are the new episode's, and [`Self::episode_ends`] reports how the old one ended.
    pub fn step(&mut self, actions: &[f32]) {
        let dofs = actions.len() / self.envs.len().max(1);
        assert_eq!(
            dofs * self.envs.len(),
            actions.len(),
            "actions must be num_envs x dofs"
        );
        let draws = self.draw();
        let cfg = &self.cfg;
        let starts = self.starts.as_ref().map(AdaptiveStarts::weights);
        self.envs
            .par_iter_mut()
            .zip(actions.par_chunks(dofs))
            .for_each(|(e, a)| e.step(a, cfg, &draws, starts));
        for (i, e) in self.envs.iter_mut().enumerate() {
            self.rewards[i] = e.reward;
            self.dones[i] = e.end.is_some();
            self.ends[i] = e.end.take();
            // In the environments' order, after the parallel step: the same for any threads.
            if let (Some(s), Some(cell)) = (&mut self.starts, e.cell) {
                let failed = self.ends[i]
                    .as_ref()
                    .is_some_and(|end| end.terminated && !end.success);
                s.record(cell, failed);
            }
        }
        if let Some(s) = &mut self.starts {
            s.end_step(self.envs.len());
        }
        self.gather();
    }

    /// This step's batch-wide draws.
    fn draw(&mut self) -> BatchDraws {
        BatchDraws {
            coins: [self.batch_rng.random(), self.batch_rng.random()],
        }
    }

    fn gather(&mut self) {
        let input = self.input_size;
        let nb = self.states.len() / self.envs.len().max(1);
        let mut task_obs = vec![0.0; self.obs_size];
        for (i, e) in self.envs.iter().enumerate() {
            // The runtime's own composition, so that a game's encoder input is the trainer's.
            e.task.observe(&e.world, &mut task_obs);
            task_encoder_input(
                &task_obs,
                e.world.body_states(),
                e.world.model.body_of(BodyRole::Head),
                self.cfg.pose_input,
                &mut self.obs[i * input..(i + 1) * input],
            )
            .expect("the simulator's states are finite and its buffers sized");
            self.states[i * nb..(i + 1) * nb].copy_from_slice(e.world.body_states());
            if let Some(r) = e.task.reference_action() {
                self.references[i * r.len()..(i + 1) * r.len()].copy_from_slice(r);
            }
        }
    }

    /// The task's reference actions, `num_envs x 69` row-major, where it authors them
    /// ([`super::tasks::Task::reference_action`]).
    pub fn reference_actions(&self) -> Option<&[f32]> {
        (!self.references.is_empty()).then_some(self.references.as_slice())
    }

    /// The start statistics, where the batch adapts its starts
    /// ([`VecEnvConfig::adaptive_starts`]).
    pub fn adaptive_starts(&self) -> Option<&AdaptiveStarts> {
        self.starts.as_ref()
    }

    /// Number of environments.
    pub fn num_envs(&self) -> usize {
        self.envs.len()
    }

    /// Action size per environment (69).
    pub fn action_size(&self) -> usize {
        self.envs.first().map_or(0, |e| e.world.model.num_dofs())
    }

    /// Task observation size per environment (without the 6 Pelvis/Head coordinates).
    pub fn obs_size(&self) -> usize {
        self.obs_size
    }

    /// Task encoder input size per environment (task observation + the current-pose values).
    pub fn encoder_input_size(&self) -> usize {
        self.input_size
    }

    /// Task encoder inputs, `num_envs x encoder_input_size`, row-major.
    pub fn encoder_inputs(&self) -> &[f32] {
        &self.obs
    }

    /// Body states, `num_envs x 24`, for the runtime's self observation.
    pub fn body_states(&self) -> &[BodyState] {
        &self.states
    }

    /// Ground height under each root (flat ground: zeros).
    pub fn ground_heights(&self) -> Vec<f32> {
        self.envs.iter().map(|e| e.world.ground_height()).collect()
    }

    /// Rewards of the last step.
    pub fn rewards(&self) -> &[f32] {
        &self.rewards
    }

    /// Whether each environment's episode ended at the last step (it has been reset since).
    pub fn dones(&self) -> &[bool] {
        &self.dones
    }

    /// How each episode that ended at the last step ended.
    pub fn episode_ends(&self) -> &[Option<EpisodeEnd>] {
        &self.ends
    }

    /// Control steps into the current episode of each environment.
    pub fn episode_steps(&self) -> Vec<usize> {
        self.envs.iter().map(|e| e.steps).collect()
    }

    /// The joint-conditioning prompt of environment `i` for its current state.
    pub fn prompt(&self, i: usize) -> Option<Prompt> {
        let e = &self.envs[i];
        e.task.prompt(&e.world)
    }

    /// Sets the ground friction of every world (e.g. out-of-distribution evaluation).
    pub fn set_ground_friction(&mut self, friction: f32) {
        for e in &mut self.envs {
            e.world.set_ground_friction(friction);
        }
    }

    /// The clip environment `i`'s task follows now ([`super::tasks::Task::reference_clip`]).
    pub fn reference_clip(&self, i: usize) -> Option<&str> {
        self.envs[i].task.reference_clip()
    }

    /// Sets gravity of every world (m/s^2, z up).
    pub fn set_gravity(&mut self, gravity: [f32; 3]) {
        for e in &mut self.envs {
            e.world.set_gravity(gravity);
        }
    }

    /// The world of environment `i` (read only).
    pub fn world(&self, i: usize) -> &World {
        &self.envs[i].world
    }
}

/// Control steps per second of `n` bare worlds stepped in parallel on the current rayon pool.
pub fn throughput(
    model: &Arc<CharacterModel>,
    cfg: &SimConfig,
    n: usize,
    random: bool,
    control_steps: usize,
) -> f64 {
    let mut worlds: Vec<(World, ChaCha8Rng, Vec<f32>)> = (0..n)
        .map(|i| {
            (
                World::new(model.clone(), cfg.clone(), &[]),
                ChaCha8Rng::seed_from_u64(i as u64),
                vec![0.0f32; model.num_dofs()],
            )
        })
        .collect();
    let per_world = control_steps.div_ceil(n);
    let start = Instant::now();
    for _ in 0..per_world {
        worlds.par_iter_mut().for_each(|(w, rng, action)| {
            if random {
                for a in action.iter_mut() {
                    *a = rng.random_range(-0.5..0.5);
                }
            }
            w.step_control(action);
            if w.has_fallen() {
                w.reset([0.0, 0.0], 0.0);
            }
        });
    }
    (per_world * n) as f64 / start.elapsed().as_secs_f64()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::tasks::test_util::shift_character;

    /// `StartPose::Stand` starts every episode, the first and later ones, in the standing
    /// clip's pose (hands below the pelvis's height, feet on the ground), where `Rest` starts
    /// in the T-pose (hands level with the shoulders); both at the episode's own heading.
    #[test]
    fn the_stand_start_pose_lowers_the_arms_at_every_reset() {
        let model = CharacterModel::default_humanoid();
        let body = |name: &str| model.mjcf.body_index(name).unwrap();
        let (hand, pelvis) = (body("L_Hand"), body("Pelvis"));
        for pose in [StartPose::Rest, StartPose::Stand] {
            let mut env = VecEnv::new(VecEnvConfig {
                num_envs: 2,
                seed: 9,
                start_pose: pose,
                ..VecEnvConfig::default()
            });
            for round in 0..2 {
                for e in &env.envs {
                    let states = e.world.body_states();
                    let (h, p) = (states[hand].position[2], states[pelvis].position[2]);
                    let lowest = states
                        .iter()
                        .map(|s| s.position[2])
                        .fold(f32::MAX, f32::min);
                    match pose {
                        StartPose::Stand => {
                            assert!(h < p - 0.1, "round {round}: hand {h}, pelvis {p}");
                            assert!(lowest > 0.0 && lowest < 0.15, "lowest body {lowest}");
                        }
                        StartPose::Rest => assert!(h > p + 0.2, "hand {h}, pelvis {p}"),
                    }
                }
                env.reset_all();
            }
        }
    }

    /// A Long Jump character pushed out of its corridor: with early termination (training) the
    /// episode ends there, terminated; without (the paper's evaluation) it runs to its step
    /// limit, and the rule's firing is still reported and fails the strict verdict.
    #[test]
    fn a_failure_rule_ends_the_episode_only_with_early_termination() {
        for early in [true, false] {
            let mut env = VecEnv::new(VecEnvConfig {
                num_envs: 1,
                task: TaskKind::LongJump,
                max_episode_steps: 5,
                early_termination: early,
                ..VecEnvConfig::default()
            });
            shift_character(&mut env.envs[0].world, [0.0, 0.8, 0.0], [0.0; 3]);
            let actions = vec![0.0; env.action_size()];
            let mut end = None;
            let mut steps = 0;
            while end.is_none() {
                env.step(&actions);
                steps += 1;
                end = env.episode_ends()[0].clone();
            }
            let end = end.unwrap();
            assert_eq!(
                (end.terminated, end.length, steps),
                if early { (true, 1, 1) } else { (false, 5, 5) }
            );
            assert!(end.rule_fired && !end.success);
            assert_eq!(end.segments.len(), 1);
        }
    }

    /// Randomised simulator settings: every episode draws its own within the ranges, from a
    /// stream of their own (the same seed gives the same draws; the tasks' draws and the first
    /// observations are those of an unrandomised run), and the physics follows them.
    #[test]
    fn simulator_settings_are_drawn_per_episode_from_their_own_stream() {
        let make = |randomization: SimRandomization| {
            VecEnv::new(VecEnvConfig {
                num_envs: 6,
                task: TaskKind::Direction,
                seed: 5,
                randomization,
                ..VecEnvConfig::default()
            })
        };
        let r = SimRandomization {
            gain_scale: Some([0.5, 1.5]),
            ground_friction: Some([0.4, 1.2]),
            solver_iterations: Some([2, 12]),
        };
        assert!(r.validate().is_ok() && r.is_on());
        let (mut a, b, mut plain) = (make(r.clone()), make(r.clone()), make(Default::default()));
        let settings = |v: &VecEnv| -> Vec<(f32, f32, usize, usize)> {
            v.envs
                .iter()
                .map(|e| {
                    let c = &e.world.cfg;
                    (
                        c.gain_scale,
                        c.ground_friction,
                        c.solver_iterations,
                        c.pgs_iterations,
                    )
                })
                .collect()
        };
        let drawn = settings(&a);
        assert_eq!(drawn, settings(&b), "the same seed draws the same settings");
        for &(g, f, s, p) in &drawn {
            assert!(
                (0.5..=1.5).contains(&g) && (0.4..=1.2).contains(&f),
                "{drawn:?}"
            );
            assert!(
                (2..=12).contains(&s) && p == (3 * s).div_ceil(4),
                "{drawn:?}"
            );
        }
        assert!(drawn.windows(2).any(|w| w[0] != w[1]), "{drawn:?}");
        // The ground itself has the drawn friction, episode after episode, whatever the start
        // pose (its snapshot is taken before the first draw with `Stand`).
        for start_pose in [StartPose::Rest, StartPose::Stand] {
            let mut v = VecEnv::new(VecEnvConfig {
                num_envs: 3,
                task: TaskKind::Direction,
                seed: 5,
                randomization: r.clone(),
                start_pose,
                ..VecEnvConfig::default()
            });
            let mut seen = Vec::new();
            for _ in 0..3 {
                for e in &v.envs {
                    assert_eq!(e.world.ground_friction(), e.world.cfg.ground_friction);
                    seen.push(e.world.ground_friction());
                }
                v.reset_all();
            }
            seen.dedup();
            assert!(seen.len() > 3, "{start_pose:?}: {seen:?}");
        }
        assert!(settings(&plain).iter().all(|&s| s == (1.0, 1.0, 4, 3)));
        assert_eq!(
            a.encoder_inputs(),
            plain.encoder_inputs(),
            "the tasks' draws"
        );
        let actions = vec![0.3f32; 6 * a.action_size()];
        for _ in 0..10 {
            a.step(&actions);
            plain.step(&actions);
        }
        assert_ne!(
            a.body_states(),
            plain.body_states(),
            "the physics follows the settings"
        );
        let bad = SimRandomization {
            solver_iterations: Some([0, 3]),
            ..Default::default()
        };
        assert!(bad.validate().unwrap_err().contains("solver iterations"));
    }
}
