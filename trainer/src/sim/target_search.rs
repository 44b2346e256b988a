//! A sampling search for PD targets that keep the simulated character on a motion clip.
//!
//! Driving the PD to the reference's own joint angles (or to those a few steps ahead) loses a
//! fast motion such as a kick within a few steps: the joints lag, and no fixed lead makes up
//! for it (`examples/reference_pd_drift`). This search finds targets that anticipate, in the
//! manner of SAMCON (Liu et al. 2010, "Sampling-based contact-rich motion control"): from the
//! clip's exact first state, each control step keeps a beam of the best simulated states; each
//! spawns samples whose targets are the reference's ([`super::tasks::Track`]'s reference action)
//! plus an offset drawn around its parent's; each sample holds its offset for a window of steps
//! and is scored by Track's reward over that window; the first step of the best samples forms
//! the next beam. The result is one open-loop sequence of targets along the best path, and the
//! largest body drift from the reference at each of its steps.
//!
//! [`MotionClip::pd_targets`] stores such a sequence per frame, and [`MotionClip::pd_path`] the
//! states it passes through; Track then builds its reference action, the base a tracking
//! policy's residual is added to, from the targets, and can start episodes on the path
//! ([`TrackConfig::path_starts`]).

use std::sync::Arc;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use rapier3d::glamx::Quat;
use rayon::prelude::*;
use tasktokens_runtime::observation::BodyState;

use super::character::{CharacterModel, SimConfig};
use super::tasks::{place_states, Task, Track, TrackConfig, CONTROL_DT};
use super::world::{World, WorldState};
use crate::motion::clip::MotionClip;
use crate::motion::kinematics;

/// Settings of [`search_targets`].
#[derive(Clone, Debug, PartialEq)]
pub struct TargetSearchConfig {
    /// States kept after each control step.
    pub beam: usize,
    /// Samples drawn from each kept state per step.
    pub samples: usize,
    /// Standard deviation of a sample's fresh offset (action units: angle / pi).
    pub sigma: f32,
    /// Share of its parent's offset a sample keeps (the offsets' correlation in time).
    pub keep: f32,
    /// Control steps a sample holds its offset for its score (the first one is kept).
    pub window: usize,
    /// Control steps ahead of the reference the base targets look (Track's `reference_lead`).
    pub lead: usize,
    /// Weight of the window's largest body drift (m) subtracted from its summed reward in a
    /// sample's score.
    pub drift_weight: f32,
    /// Seed of the offsets.
    pub seed: u64,
    /// Offset the clip's own targets ([`MotionClip::pd_targets`], e.g. an earlier search's,
    /// smoothed) instead of the reference's pose `lead` steps ahead: a refinement of them.
    pub refine: bool,
}

impl Default for TargetSearchConfig {
    fn default() -> Self {
        TargetSearchConfig {
            beam: 16,
            samples: 32,
            sigma: 0.1,
            keep: 0.7,
            window: 6,
            lead: 3,
            drift_weight: 10.0,
            seed: 0,
            refine: false,
        }
    }
}

/// What [`search_targets`] found along its best path.
#[derive(Clone, Debug, PartialEq)]
pub struct TargetSearch {
    /// Per control step from the clip's start, the action (69 values, angle / pi) driven.
    pub actions: Vec<Vec<f32>>,
    /// Per control step, the largest distance of a body from its reference after it (m).
    pub drift: Vec<f32>,
    /// The character's body states at the start, then after each control step, in the clip's
    /// frame.
    pub path: Vec<Vec<BodyState>>,
}

impl TargetSearch {
    /// How many steps from the start stay within `max_drift` (m) of the reference (a drift
    /// that is not a number ends them too).
    pub fn steps_within(&self, max_drift: f32) -> usize {
        self.drift
            .iter()
            .position(|&d| d.is_nan() || d > max_drift)
            .unwrap_or(self.drift.len())
    }

    /// The largest drift over the first `steps` steps (m).
    pub fn worst_drift(&self, steps: usize) -> f32 {
        self.drift.iter().take(steps).fold(0.0, |a, &d| a.max(d))
    }
}

/// One kept state of the beam.
#[derive(Clone)]
struct Candidate {
    state: WorldState,
    task: Track,
    offset: Vec<f32>,
    actions: Vec<Vec<f32>>,
    drift: Vec<f32>,
    path: Vec<Vec<BodyState>>,
    score: f32,
}

/// Track as the search runs it: `clip` alone from its first frame, as recorded (no time warp,
/// no switches), the base targets `lead` steps ahead, no drift limit.
fn search_track(clip: Arc<MotionClip>, lead: usize) -> TrackConfig {
    TrackConfig {
        clips: vec![clip],
        reference_lead: lead,
        max_drift: f32::INFINITY,
        random_start: false,
        ..TrackConfig::with_clips(&[]).expect("no clips to load")
    }
}

/// The reference action plus `offset`, clamped to the action range.
fn offset_action(task: &Track, offset: &[f32]) -> Vec<f32> {
    let base = task
        .reference_action()
        .expect("Track has a reference action");
    base.iter()
        .zip(offset)
        .map(|(b, o)| (b + o).clamp(-1.0, 1.0))
        .collect()
}

/// Searches targets for `clip` from its first frame until clip time `until` (s) or its end,
/// with the character `model` under `sim` (see the module docs); targets the clip has already
/// are ignored unless `cfg.refine` asks to offset them. Deterministic for a given
/// configuration, whatever rayon's thread count.
///
/// # Panics
/// When `beam`, `samples` or `window` is 0, or `cfg.refine` is set for a clip without targets.
pub fn search_targets(
    model: &Arc<CharacterModel>,
    sim: &SimConfig,
    clip: Arc<MotionClip>,
    until: f32,
    cfg: &TargetSearchConfig,
) -> TargetSearch {
    assert!(
        cfg.beam > 0 && cfg.samples > 0 && cfg.window > 0,
        "target search: beam, samples and window must be positive"
    );
    let until = if clip.looping {
        until
    } else {
        until.min(clip.duration())
    };
    assert!(
        !cfg.refine || clip.pd_targets.is_some(),
        "target search: refining needs a clip with targets"
    );
    // The search offsets the reference's own pose ahead, not targets the clip already has
    // (unless it refines them).
    let clip = if clip.pd_targets.is_some() && !cfg.refine {
        Arc::new(MotionClip {
            pd_targets: None,
            ..(*clip).clone()
        })
    } else {
        clip
    };
    let track_cfg = search_track(clip, cfg.lead);
    let new_world = || World::new(model.clone(), sim.clone(), &[]);
    let mut world = new_world();
    let mut task = Track::new(track_cfg);
    world.reset([0.0, 0.0], 0.0);
    // Track draws a heading and a time warp at a reset; with a warp of 1 only the heading is
    // random, and the simulated ground has none.
    task.reset(&mut world, &mut ChaCha8Rng::seed_from_u64(cfg.seed));
    let placement = task.placement();
    let dofs = model.num_dofs();
    let mut beam = vec![Candidate {
        state: world.save_state(),
        task,
        offset: vec![0.0; dofs],
        actions: Vec::new(),
        drift: Vec::new(),
        path: vec![world.body_states().to_vec()],
        score: 0.0,
    }];
    let steps = (until / CONTROL_DT).round() as usize;
    for step in 0..steps {
        let jobs: Vec<(usize, usize)> = (0..beam.len())
            .flat_map(|m| (0..cfg.samples).map(move |j| (m, j)))
            .collect();
        let mut children: Vec<Candidate> = jobs
            .par_iter()
            .map_init(new_world, |w, &(m, j)| {
                let parent = &beam[m];
                let mut rng = ChaCha8Rng::seed_from_u64(
                    cfg.seed ^ ((step as u64) << 40) ^ ((m as u64) << 20) ^ j as u64,
                );
                // The first sample of each parent keeps its offset unchanged.
                let offset: Vec<f32> = parent
                    .offset
                    .iter()
                    .map(|o| {
                        if j == 0 {
                            *o
                        } else {
                            let n: f32 = StandardNormal.sample(&mut rng);
                            cfg.keep * o + cfg.sigma * n
                        }
                    })
                    .collect();
                // Track's step draws only clip switches, which this configuration never makes.
                let mut unused = ChaCha8Rng::seed_from_u64(0);
                let action = offset_action(&parent.task, &offset);
                w.restore_state(&parent.state);
                w.step_control(&action);
                let mut task = parent.task.clone();
                let mut score = task.step(w, &mut unused).reward;
                let drift = task.max_drift(w);
                let state = w.save_state();
                let mut path = parent.path.clone();
                path.push(w.body_states().to_vec());
                let mut ahead = task.clone();
                let mut worst = drift;
                for _ in 1..cfg.window {
                    w.step_control(&offset_action(&ahead, &offset));
                    score += ahead.step(w, &mut unused).reward;
                    worst = worst.max(ahead.max_drift(w));
                }
                score -= cfg.drift_weight * worst;
                // A sample that blew up ranks last.
                let score = if score.is_nan() {
                    f32::NEG_INFINITY
                } else {
                    score
                };
                let mut actions = parent.actions.clone();
                actions.push(action);
                let mut drifts = parent.drift.clone();
                drifts.push(drift);
                Candidate {
                    state,
                    task,
                    offset,
                    actions,
                    drift: drifts,
                    path,
                    score,
                }
            })
            .collect();
        // A stable sort: equal scores keep the jobs' order (determinism).
        children.sort_by(|a, b| b.score.total_cmp(&a.score));
        children.truncate(cfg.beam);
        beam = children;
    }
    let best = beam.swap_remove(0);
    let to_clip = placement.inverse();
    let path = best
        .path
        .iter()
        .map(|frame| place_states(to_clip, 1.0, frame))
        .collect();
    TargetSearch {
        actions: best.actions,
        drift: best.drift,
        path,
    }
}

/// `clip` with [`MotionClip::pd_targets`] from `search`: per frame, the searched action of the
/// control steps around the frame's time (slerped between them, as local rotations), for the
/// frames up to the last step whose drift stayed within `max_drift` (m); beyond it, what Track
/// would drive there: `clip`'s own targets where it has them (those a refinement started
/// from), else the reference's pose `lead` control steps ahead. The
/// path's states over the same span become [`MotionClip::pd_path`] (none when the search's
/// path is empty).
pub fn with_targets(
    model: &CharacterModel,
    clip: &MotionClip,
    search: &TargetSearch,
    lead: usize,
    max_drift: f32,
) -> MotionClip {
    let kept = search.steps_within(max_drift);
    let locals = |action: &[f32]| -> Vec<Quat> {
        model
            .joints
            .iter()
            .enumerate()
            .map(|(k, j)| {
                // The rotations the simulator drives to for these actions (clamped as it does).
                let q = j.angles_from_action(action);
                kinematics::local_from_joint_rotation(model, k, j.rotation_from_angles(q))
            })
            .collect()
    };
    let mut targets = Vec::with_capacity(clip.local_rotation.len());
    for f in 0..clip.num_frames() {
        let t = f as f32 * clip.frame_time;
        let x = t / CONTROL_DT;
        let i = x.floor() as usize;
        if i < kept {
            let s = x - i as f32;
            let next = (i + 1).min(kept - 1);
            let (a, b) = (locals(&search.actions[i]), locals(&search.actions[next]));
            targets.extend(a.iter().zip(&b).map(|(a, b)| a.slerp(*b, s).normalize()));
        } else if let Some(own) = clip.targets(f) {
            targets.extend_from_slice(own);
        } else {
            let (_, local) = clip.sample(t + lead as f32 * CONTROL_DT);
            targets.extend(local);
        }
    }
    let mut path = Vec::new();
    if !search.path.is_empty() {
        for f in 0..clip.num_frames() {
            let x = f as f32 * clip.frame_time / CONTROL_DT;
            let i = x.floor() as usize;
            if x > kept as f32 || i >= search.path.len() {
                break;
            }
            let j = (i + 1).min(kept).min(search.path.len() - 1);
            let s = x - i as f32;
            let (a, b) = (&search.path[i], &search.path[j]);
            path.extend(
                a.iter()
                    .zip(b)
                    .map(|(a, b)| crate::motion::clip::lerp_state(a, b, s)),
            );
        }
    }
    MotionClip {
        pd_targets: Some(targets),
        pd_path: (!path.is_empty()).then_some(path),
        ..clip.clone()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::motion::bundled;
    use rapier3d::glamx::Vec3;

    fn small() -> TargetSearchConfig {
        TargetSearchConfig {
            beam: 4,
            samples: 8,
            window: 3,
            ..TargetSearchConfig::default()
        }
    }

    fn on_threads<T: Send>(threads: usize, f: impl FnOnce() -> T + Send) -> T {
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .expect("thread pool")
            .install(f)
    }

    /// On the kick's run-up the searched targets stay nearer the reference than the
    /// reference's own pose ahead does, the same whatever the thread count, and their replay
    /// (one world stepped straight through) drifts as the search said.
    #[test]
    fn searched_targets_follow_the_kick_closer_than_the_reference_pose() {
        let model = CharacterModel::default_humanoid();
        let sim = SimConfig::default();
        let clip = Arc::new(bundled("kick").unwrap());
        let until = 0.6;
        let one = on_threads(1, || {
            search_targets(&model, &sim, clip.clone(), until, &small())
        });
        let two = on_threads(2, || {
            search_targets(&model, &sim, clip.clone(), until, &small())
        });
        assert_eq!(one, two, "the thread count changed the search");
        let plain = TargetSearchConfig {
            beam: 1,
            samples: 1,
            window: 1,
            ..small()
        };
        let reference = search_targets(&model, &sim, clip.clone(), until, &plain);
        let steps = one.actions.len();
        assert_eq!(steps, 18);
        let (found, base) = (one.worst_drift(steps), reference.worst_drift(steps));
        assert!(
            found < 0.8 * base,
            "searched drift {found:.3} m against the reference pose's {base:.3} m"
        );
        // Replayed straight through from the same start.
        let mut world = World::new(model.clone(), sim.clone(), &[]);
        let mut task = Track::new(search_track(clip.clone(), 3));
        world.reset([0.0, 0.0], 0.0);
        task.reset(&mut world, &mut ChaCha8Rng::seed_from_u64(0));
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        assert_eq!(one.path.len(), steps + 1);
        let p = task.placement();
        let start = &one.path[0][0];
        assert!(
            (p * Vec3::from_array(start.position)
                - Vec3::from_array(world.body_states()[0].position))
            .length()
                < 1e-5
        );
        for ((action, drift), states) in one.actions.iter().zip(&one.drift).zip(&one.path[1..]) {
            world.step_control(action);
            task.step(&world, &mut rng);
            assert!((task.max_drift(&world) - drift).abs() < 1e-4);
            let here = Vec3::from_array(world.body_states()[3].position);
            assert!((p * Vec3::from_array(states[3].position) - here).length() < 1e-4);
        }
    }

    /// The clip's targets drive Track's reference action: the searched actions at the frames'
    /// times, and the reference's pose ahead after the steps kept.
    #[test]
    fn a_clip_with_targets_gives_track_its_reference_action() {
        let model = CharacterModel::default_humanoid();
        let clip = MotionClip {
            pd_targets: None,
            ..bundled("kick").unwrap()
        };
        let dofs = model.num_dofs();
        // A made-up search: 10 steps of one fixed action, the 6th step over the drift limit.
        let action: Vec<f32> = (0..dofs).map(|d| 0.05 * ((d % 5) as f32 - 2.0)).collect();
        let search = TargetSearch {
            actions: vec![action.clone(); 10],
            drift: (0..10).map(|k| if k < 5 { 0.1 } else { 0.6 }).collect(),
            path: Vec::new(),
        };
        let with = with_targets(&model, &clip, &search, 3, 0.5);
        with.validate(Some(&model)).unwrap();
        let mut task = Track::new(search_track(Arc::new(with.clone()), 3));
        let mut world = World::new(model.clone(), SimConfig::default(), &[]);
        world.reset([0.0, 0.0], 0.0);
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        task.reset(&mut world, &mut rng);
        let got = task.reference_action().unwrap();
        let err = got
            .iter()
            .zip(&action)
            .fold(0f32, |m, (a, b)| m.max((a - b).abs()));
        assert!(err < 1e-4, "reference action off the targets by {err}");
        // Past the kept steps the frames hold the reference's pose 3 steps on.
        let late = with.num_frames() - 5;
        let t = late as f32 * clip.frame_time;
        let (_, ahead) = clip.sample(t + 3.0 * CONTROL_DT);
        for (a, b) in with.targets(late).unwrap().iter().zip(&ahead) {
            assert!(a.angle_between(*b) < 2e-3, "{}", a.angle_between(*b));
        }
    }

    /// A refinement starts from the clip's own targets: with no offsets drawn it drives them,
    /// where a fresh search drives the reference's pose ahead.
    #[test]
    fn a_refinement_offsets_the_clips_own_targets() {
        let model = CharacterModel::default_humanoid();
        let clip = bundled("kick").unwrap();
        let action: Vec<f32> = (0..model.num_dofs())
            .map(|d| 0.05 * ((d % 5) as f32 - 2.0))
            .collect();
        let search = TargetSearch {
            actions: vec![action.clone(); 10],
            drift: vec![0.1; 10],
            path: Vec::new(),
        };
        let with = Arc::new(with_targets(&model, &clip, &search, 3, 0.5));
        let plain = |refine| TargetSearchConfig {
            beam: 1,
            samples: 1,
            window: 1,
            refine,
            ..small()
        };
        let sim = SimConfig::default();
        let off = |a: &[f32]| {
            a.iter()
                .zip(&action)
                .fold(0f32, |m, (x, y)| m.max((x - y).abs()))
        };
        let refined = search_targets(&model, &sim, with.clone(), 0.2, &plain(true));
        for a in &refined.actions {
            assert!(off(a) < 1e-4, "off the clip's targets by {}", off(a));
        }
        let fresh = search_targets(&model, &sim, with.clone(), 0.2, &plain(false));
        assert!(off(&fresh.actions[0]) > 0.01);
        // Past the steps kept, a clip keeps the targets it had: the refined one those it
        // started from, and those the bundled kick's own (not the reference's pose ahead).
        let out = with_targets(&model, &with, &refined, 3, 0.5);
        let late = out.num_frames() - 5;
        assert_eq!(out.targets(late), with.targets(late));
        assert_eq!(out.targets(late), clip.targets(late));
    }
}

#[cfg(test)]
mod path_start_tests {
    use super::*;
    use crate::motion::bundled;

    /// With `path_starts` 1 an episode starts in the clip's path state (placed where the clip
    /// is, at the drawn time), with 0 in the reference's; a clip without a path ignores it.
    #[test]
    fn track_starts_on_the_searched_path_when_asked() {
        let model = CharacterModel::default_humanoid();
        let mut walk = bundled("walk").unwrap();
        // A path 10 cm above the reference, over the first 20 frames.
        let lifted = |f: usize| {
            walk.body_states(&model, f).into_iter().map(|mut s| {
                s.position[2] += 0.1;
                s
            })
        };
        walk.pd_path = Some((0..20).flat_map(lifted).collect());
        let walk = Arc::new(walk);
        let root_height = |share: f32, clip: Arc<MotionClip>| {
            let mut task = Track::new(TrackConfig {
                path_starts: share,
                ..search_track(clip, 1)
            });
            let mut world = World::new(model.clone(), SimConfig::default(), &[]);
            world.reset([0.0, 0.0], 0.0);
            task.reset(&mut world, &mut ChaCha8Rng::seed_from_u64(4));
            world.body_states()[0].position[2]
        };
        let reference = root_height(0.0, walk.clone());
        let on_path = root_height(1.0, walk.clone());
        assert!(
            (on_path - reference - 0.1).abs() < 1e-4,
            "{on_path} vs {reference}"
        );
        let plain = Arc::new(bundled("walk").unwrap());
        assert_eq!(root_height(1.0, plain.clone()), root_height(0.0, plain));
    }
}
