//! Direction's joint-conditioning prompt in the BFM's own prompt language: the future pelvis
//! poses of a bundled gait clip (the walk, or the run above the walk's reach), time-warped to
//! the target speed and laid along the target direction from where the character's pelvis is
//! now. The authors' hand-made prompt (two pelvis targets at a fixed height) is unlike anything
//! a BFM distilled from motion-capture prompts saw; this one is a pelvis-only prompt of a clip,
//! which the motion student follows at 0.7-1.8 m/s (walk) and 1.9-4.1 m/s (run).
//!
//! The clip plays on its own clock (its phase advances with its warp), and every step the
//! prompt is anchored afresh at the pelvis, so a character that lags or drifts is never asked
//! to catch up: only the clip's motion over each look-ahead is carried over.

use std::sync::Arc;

use rapier3d::glamx::{Quat, Vec3};
use rapier3d::prelude::Pose;

use super::{heading_of, Prompt, PromptTarget, CONTROL_DT};
use crate::motion::{kinematics, MotionClip};
use crate::sim::character::BodyRole;
use crate::sim::CharacterModel;

/// Below this target speed (m/s) the prompt is empty: the BFM stands under an empty prompt.
const STOP_SPEED: f32 = 1e-3;

/// A looping gait clip, its mean ground speed and the time warps it may be played at.
#[derive(Clone, Debug)]
struct Gait {
    clip: Arc<MotionClip>,
    /// Mean root ground speed over a cycle, as recorded (m/s).
    speed: f32,
    /// The travel direction over a cycle, as a yaw in the clip's frame (rad).
    travel_yaw: f32,
    warps: [f32; 2],
}

impl Gait {
    fn new(clip: MotionClip, warps: [f32; 2]) -> Self {
        let d = clip.duration();
        let moved = clip.sample(d).0.translation - clip.sample(0.0).0.translation;
        Gait {
            speed: moved.truncate().length() / d,
            travel_yaw: moved.y.atan2(moved.x),
            clip: Arc::new(clip),
            warps,
        }
    }

    /// The clip's root at clip time `t` in its travel frame at clip time `t0` (the ground
    /// point under the root, x along the travel direction).
    fn relative(&self, t0: f32, t: f32) -> Pose {
        let r0 = self.clip.sample(t0).0.translation;
        let frame = Pose::from_parts(
            Vec3::new(r0.x, r0.y, 0.0),
            Quat::from_rotation_z(self.travel_yaw),
        );
        frame.inverse() * self.clip.sample(t).0
    }
}

/// The clip prompt of one Direction environment (see the module documentation).
#[derive(Clone, Debug)]
pub struct ClipPrompt {
    walk: Gait,
    run: Gait,
    /// Clip time (s), advanced by [`Self::advance`].
    time: f32,
    /// The walk's time whose pose is nearest the standing pose: where a walk starts from
    /// standing ([`Self::restart`]), as the student's clip switches from standing did.
    walk_start: f32,
    /// The near look-ahead steps (inclusive range) and the far one (s), as the Track prompts
    /// the student was distilled from.
    near_steps: [usize; 2],
    far_seconds: f32,
}

/// How far (clip seconds) [`ClipPrompt::follow`] looks either side of the clip's clock for the
/// character's phase.
const SYNC_WINDOW: f32 = 0.3;

/// Time warps of the walk and the run the student follows from a pelvis-only prompt
/// (`examples/track_eval --prompt pelvis --warp W`): the walk to 2x, the run down to 0.6x.
const WALK_WARPS: [f32; 2] = [0.75, 2.0];
const RUN_WARPS: [f32; 2] = [0.6, 1.3];

impl ClipPrompt {
    /// The prompt from the bundled walk and run clips, looking ahead as Track's prompts do.
    pub fn bundled() -> anyhow::Result<Self> {
        let track = super::TrackConfig::default();
        let walk = crate::motion::bundled("walk")?;
        let (_, stand) = crate::motion::bundled(crate::motion::standing::STAND)?.sample(0.0);
        let walk_start = (0..walk.num_frames())
            .map(|f| {
                let t = f as f32 * walk.frame_time;
                let (_, local) = walk.sample(t);
                let d: f32 = local
                    .iter()
                    .zip(&stand)
                    .map(|(a, b)| a.dot(*b).abs().min(1.0).acos())
                    .sum();
                (t, d)
            })
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .map_or(0.0, |(t, _)| t);
        Ok(ClipPrompt {
            walk: Gait::new(walk, WALK_WARPS),
            run: Gait::new(crate::motion::bundled("run")?, RUN_WARPS),
            time: walk_start,
            walk_start,
            near_steps: track.prompt_near_steps,
            far_seconds: track.prompt_far_seconds,
        })
    }

    /// The gait and warp that play `speed` (m/s): the walk while its warps reach, else the run
    /// (clamped to its warps); `None` for a stop.
    fn gait(&self, speed: f32) -> Option<(&Gait, f32)> {
        if speed < STOP_SPEED {
            return None;
        }
        let w = &self.walk;
        let g = if speed <= w.speed * w.warps[1] {
            w
        } else {
            &self.run
        };
        Some((g, (speed / g.speed).clamp(g.warps[0], g.warps[1])))
    }

    /// The speed the prompt shows for a target `speed` (m/s): the target within the gaits'
    /// reach, else the nearest end of it.
    pub fn shown_speed(&self, speed: f32) -> f32 {
        self.gait(speed).map_or(0.0, |(g, w)| g.speed * w)
    }

    /// One control step at a target `speed`: the clip's clock moves on by its warp; a stop
    /// sets it back to the walk's start from standing.
    pub fn advance(&mut self, speed: f32) {
        match self.gait(speed) {
            Some((_, w)) => self.time += CONTROL_DT * w,
            None => self.restart(),
        }
    }

    /// One control step at a target `speed` for a character whose bodies are at `poses`: the
    /// clip's clock moves on by its warp, then to the nearest time (within [`SYNC_WINDOW`] of
    /// clip time) whose joint rotations are nearest the character's, so that the prompt
    /// continues the character's own stride instead of a clock of its own; a stop sets it back
    /// to the walk's start from standing.
    pub fn follow(&mut self, model: &CharacterModel, poses: &[Pose], speed: f32) {
        let Some((g, w)) = self.gait(speed) else {
            self.restart();
            return;
        };
        let local = kinematics::local_rotations(model, poses);
        let centre = self.time + CONTROL_DT * w;
        let step = 0.5 * g.clip.frame_time;
        let n = (SYNC_WINDOW / step).round() as i32;
        let best = (-n..=n)
            .map(|k| {
                let t = centre + k as f32 * step;
                let (_, clip) = g.clip.sample(t);
                let d: f32 = local
                    .iter()
                    .zip(&clip)
                    .map(|(a, b)| a.dot(*b).abs().min(1.0).acos())
                    .sum();
                (t, d)
            })
            .min_by(|a, b| a.1.total_cmp(&b.1));
        self.time = best.map_or(centre, |(t, _)| t);
    }

    /// Starts the clip again from the walk's pose nearest standing (an episode's start).
    pub fn restart(&mut self) {
        self.time = self.walk_start;
    }

    /// The prompt for a character whose pelvis is at `pelvis` (world), walking at `speed` along
    /// the yaw `direction(t)` for each look-ahead `t` (s): the clip's pelvis at each look-ahead,
    /// placed from the ground point under the pelvis, with the root's heading and velocity.
    pub fn prompt(&self, pelvis: Vec3, speed: f32, direction: impl Fn(f32) -> f32) -> Prompt {
        let Some((g, w)) = self.gait(speed) else {
            return Prompt {
                targets: Vec::new(),
                text: None,
            };
        };
        let offsets = (self.near_steps[0]..=self.near_steps[1])
            .map(|s| s as f32 * CONTROL_DT)
            .chain(std::iter::once(self.far_seconds));
        let targets = offsets
            .map(|t| {
                let place = Pose::from_parts(
                    Vec3::new(pelvis.x, pelvis.y, 0.0),
                    Quat::from_rotation_z(direction(t)),
                );
                let at = |s: f32| place * g.relative(self.time, self.time + s * w);
                let (now, next) = (at(t), at(t + CONTROL_DT));
                let v = (next.translation - now.translation) / CONTROL_DT;
                PromptTarget {
                    time_offset: t,
                    body: BodyRole::Root,
                    position: Some(now.translation.to_array()),
                    rotation: Some(now.rotation.to_array()),
                    root_heading: Some(heading_of(now.rotation)),
                    root_velocity: Some([v.x, v.y]),
                }
            })
            .collect();
        Prompt {
            targets,
            text: None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The yaw (rad) a pose faces.
    fn facing(p: &Pose) -> f32 {
        crate::motion::clip::yaw(p.rotation)
    }

    /// Each speed is shown by the gait that reaches it, at the warp that plays it; beyond the
    /// run's reach, at its fastest.
    #[test]
    fn the_walk_then_the_run_play_the_target_speed() {
        let p = ClipPrompt::bundled().unwrap();
        assert!((0.8..1.0).contains(&p.walk.speed), "{}", p.walk.speed);
        assert!((3.0..3.3).contains(&p.run.speed), "{}", p.run.speed);
        for v in [1.2, 1.5, 2.5, 3.5] {
            assert!((p.shown_speed(v) - v).abs() < 1e-4, "{v}");
        }
        assert!(std::ptr::eq(p.gait(1.5).unwrap().0, &p.walk));
        assert!(std::ptr::eq(p.gait(2.0).unwrap().0, &p.run));
        assert!((p.shown_speed(6.0) - p.run.speed * RUN_WARPS[1]).abs() < 1e-4);
        assert_eq!(p.shown_speed(0.0), 0.0);
        assert!(p.prompt(Vec3::ZERO, 0.0, |_| 0.0).targets.is_empty());
    }

    /// Where the character follows the walk as recorded, the clip prompt is Track's
    /// pelvis-only prompt: the same poses at the same look-aheads, the root's heading and
    /// velocity too.
    #[test]
    fn on_the_reference_it_is_tracks_pelvis_prompt() {
        use super::super::test_util::world_for;
        use super::super::{Task, Track, TrackConfig};
        let mut cfg = TrackConfig::with_clips(&["walk"]).unwrap();
        cfg.prompt_set = Some(1);
        let mut track = Track::new(cfg);
        let (world, _) = world_for(&mut track);
        let want = track.prompt(&world).unwrap();
        let mut p = ClipPrompt::bundled().unwrap();
        p.time = track.time();
        let place = track.placement();
        let root = place * p.walk.clip.sample(p.time).0;
        let travel = crate::motion::clip::yaw(place.rotation) + p.walk.travel_yaw;
        let speed = p.walk.speed;
        let got = p.prompt(root.translation, speed, |_| travel);
        assert_eq!(got.targets.len(), want.targets.len());
        for (g, w) in got.targets.iter().zip(&want.targets) {
            assert_eq!((g.time_offset, g.body), (w.time_offset, w.body));
            let d = Vec3::from_array(g.position.unwrap()) - Vec3::from_array(w.position.unwrap());
            assert!(d.length() < 1e-3, "{} s: {d:?}", g.time_offset);
            let (a, b) = (
                Quat::from_array(g.rotation.unwrap()),
                Quat::from_array(w.rotation.unwrap()),
            );
            assert!(a.dot(b).abs() > 0.9999, "{} s: {a:?} {b:?}", g.time_offset);
            let dv = Vec3::new(
                g.root_velocity.unwrap()[0] - w.root_velocity.unwrap()[0],
                g.root_velocity.unwrap()[1] - w.root_velocity.unwrap()[1],
                0.0,
            );
            assert!(dv.length() < 1e-2, "{} s: {dv:?}", g.time_offset);
            let dh = g.root_heading.unwrap() - w.root_heading.unwrap();
            assert!(dh.sin().abs() < 1e-3, "{} s: {dh}", g.time_offset);
        }
    }

    /// The far pose lies about a second's travel at the target speed along the asked direction
    /// from the pelvis, at a standing pelvis height, and the root velocity points that way.
    #[test]
    fn the_prompt_leads_along_the_direction_at_the_speed() {
        let mut p = ClipPrompt::bundled().unwrap();
        let pelvis = Vec3::new(3.0, -2.0, 0.9);
        let dir = 0.7f32;
        for _ in 0..17 {
            p.advance(1.4);
        }
        let prompt = p.prompt(pelvis, 1.4, |_| dir);
        let far = prompt.targets.last().unwrap();
        assert_eq!(far.time_offset, 1.0);
        let [x, y, z] = far.position.unwrap();
        let d = Vec3::new(x - pelvis.x, y - pelvis.y, 0.0);
        // Within a stride's swing of a second at 1.4 m/s, along the direction.
        assert!((d.length() - 1.4).abs() < 0.25, "{d:?}");
        assert!((d.y.atan2(d.x) - dir).abs() < 0.25, "{d:?}");
        assert!((0.8..1.0).contains(&z), "{z}");
        let [vx, vy] = far.root_velocity.unwrap();
        assert!((vy.atan2(vx) - dir).abs() < 0.4, "{vx} {vy}");
        // The near poses come first, one per step, closer than the far one.
        let near = &prompt.targets[0];
        assert!((near.time_offset - 4.0 * CONTROL_DT).abs() < 1e-6);
        let [nx, ny, _] = near.position.unwrap();
        assert!(Vec3::new(nx - pelvis.x, ny - pelvis.y, 0.0).length() < d.length());
        // The pelvis faces the way it travels, within the clip's sway.
        let pose = Pose::from_parts(Vec3::ZERO, Quat::from_array(far.rotation.unwrap()));
        assert!((facing(&pose) - dir).abs() < 0.5, "{}", facing(&pose));
    }
}
