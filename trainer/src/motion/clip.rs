//! A motion clip retargeted to a character: per frame the root's world pose and every joint's
//! local rotation ([`super::kinematics`]), at a fixed frame time, stored as safetensors.
//!
//! File layout (`*.motion.safetensors`): tensors `root_position` `[T, 3]`, `root_rotation`
//! `[T, 4]` (x, y, z, w) and `local_rotation` `[T, J, 4]`, all f32; metadata `format`
//! (`tasktokens-motion`), `version` (`1`), `name`, `source` (provenance), `frame_time` (s),
//! `loop` (`wrap` or `none`) and `bodies` (the skeleton's body names, a JSON list). An optional
//! `pd_target` `[T, J, 4]` holds searched PD targets ([`MotionClip::pd_targets`]), and an
//! optional `pd_path` `[P, B, 13]` (P <= T; position, rotation x y z w, linear and angular
//! velocity) the path they were found on ([`MotionClip::pd_path`]).

use std::collections::HashMap;
use std::path::Path;

use anyhow::{bail, ensure, Context, Result};
use rapier3d::glamx::{Quat, Vec3};
use rapier3d::prelude::Pose;
use safetensors::tensor::{Dtype, TensorView};
use tasktokens_runtime::format::write_atomically;
use tasktokens_runtime::observation::BodyState;

use super::kinematics;
use crate::sim::CharacterModel;

/// The `format` metadata value of a motion file.
pub const MOTION_FORMAT: &str = "tasktokens-motion";
/// The `version` metadata value this build writes and reads.
pub const MOTION_VERSION: &str = "1";

/// A retargeted motion clip.
#[derive(Clone, Debug, PartialEq)]
pub struct MotionClip {
    /// Short name (e.g. `walk`).
    pub name: String,
    /// Where the motion came from (file, collection, licence).
    pub source: String,
    /// Seconds between frames.
    pub frame_time: f32,
    /// Whether the clip is a cycle: its last frame leads back into its first.
    pub looping: bool,
    /// The skeleton's body names, in body order.
    pub bodies: Vec<String>,
    /// The root body's world position per frame (z up, m).
    pub root_position: Vec<Vec3>,
    /// The root body's world rotation per frame.
    pub root_rotation: Vec<Quat>,
    /// Per frame, one local rotation per joint (`frames x (bodies - 1)`, frame-major).
    pub local_rotation: Vec<Quat>,
    /// Per frame, PD targets that keep the simulated character on the clip, as local rotations
    /// laid out as [`Self::local_rotation`]: the target of the control step that starts at the
    /// frame's time, found by [`crate::sim::target_search`]. Where present, Track drives its
    /// reference action from them instead of from the reference's pose ahead.
    pub pd_targets: Option<Vec<Quat>>,
    /// The simulated character's body states along the path the targets were found on (per
    /// frame from the first, `path frames x bodies`, frame-major; in the clip's frame, linear
    /// velocities at each body's centre of mass as the simulator reports them). It covers the
    /// frames the search kept, which may be fewer than the clip's. Track can start episodes on
    /// it ([`crate::sim::tasks::TrackConfig::path_starts`]).
    pub pd_path: Option<Vec<BodyState>>,
}

impl MotionClip {
    /// A SHA-256 hex digest of what a tracker learns from the clip: its name, frame time,
    /// looping, bodies and every pose, target and path value (not its `source` text). Run
    /// records keep it, so that a resume or a distillation on another version of a clip of
    /// the same name is caught.
    pub fn content_hash(&self) -> String {
        use sha2::{Digest, Sha256};
        let mut h = Sha256::new();
        h.update(self.name.as_bytes());
        h.update([0u8, self.looping as u8]);
        h.update(self.frame_time.to_le_bytes());
        for b in &self.bodies {
            h.update(b.as_bytes());
            h.update([0u8]);
        }
        let mut floats = |v: &[f32]| {
            for x in v {
                h.update(x.to_le_bytes());
            }
        };
        for p in &self.root_position {
            floats(&p.to_array());
        }
        for q in self.root_rotation.iter().chain(&self.local_rotation) {
            floats(&q.to_array());
        }
        // Optional parts, each behind a marker, so that a clip with and one without differ.
        if let Some(targets) = &self.pd_targets {
            floats(&[1.0]);
            for q in targets {
                floats(&q.to_array());
            }
        }
        if let Some(path) = &self.pd_path {
            floats(&[2.0]);
            for s in path {
                floats(&s.position);
                floats(&s.rotation);
                floats(&s.linear_velocity);
                floats(&s.angular_velocity);
            }
        }
        h.finalize().iter().map(|b| format!("{b:02x}")).collect()
    }

    /// Number of frames.
    pub fn num_frames(&self) -> usize {
        self.root_position.len()
    }

    /// Number of joints (bodies - 1).
    pub fn num_joints(&self) -> usize {
        self.bodies.len().saturating_sub(1)
    }

    /// Length in seconds: `(frames - 1) * frame_time`.
    pub fn duration(&self) -> f32 {
        self.num_frames().saturating_sub(1) as f32 * self.frame_time
    }

    /// The local rotations of frame `f`.
    pub fn local(&self, f: usize) -> &[Quat] {
        let j = self.num_joints();
        &self.local_rotation[f * j..(f + 1) * j]
    }

    /// The PD targets of frame `f`, if the clip has them.
    pub fn targets(&self, f: usize) -> Option<&[Quat]> {
        let j = self.num_joints();
        self.pd_targets.as_ref().map(|t| &t[f * j..(f + 1) * j])
    }

    /// The clip with each joint's PD target averaged over the `frames` frames centred on each
    /// frame (an odd number; an even one counts one more; quaternions sign-aligned to the
    /// centre one, summed and normalised): searched targets without their frame-to-frame
    /// jitter. The window wraps round a looping clip, whose last frame is its first, and
    /// shrinks at the ends of one that does not loop. The searched path is dropped (it was
    /// found under the old targets). Unchanged without targets or for `frames` <= 1.
    pub fn with_smoothed_targets(&self, frames: usize) -> MotionClip {
        let (Some(targets), true) = (&self.pd_targets, frames > 1) else {
            return self.clone();
        };
        let (n, j) = (self.num_frames(), self.num_joints());
        // A looping clip's frames repeat every n - 1 (the last is the first again).
        let period = if self.looping {
            n.saturating_sub(1).max(1)
        } else {
            n
        };
        let half = (frames / 2).min(period) as i64;
        let mut out = Vec::with_capacity(targets.len());
        for f in 0..n {
            let window = (f as i64 - half..=f as i64 + half).filter_map(|g| {
                if self.looping {
                    Some(g.rem_euclid(period as i64) as usize)
                } else {
                    (0..n as i64).contains(&g).then_some(g as usize)
                }
            });
            let frame = if self.looping { f % period } else { f };
            for k in 0..j {
                let centre = targets[frame * j + k];
                let sum = window
                    .clone()
                    .fold(Quat::from_xyzw(0.0, 0.0, 0.0, 0.0), |acc, g| {
                        let q = targets[g * j + k];
                        acc + if q.dot(centre) < 0.0 { -q } else { q }
                    });
                out.push(sum.normalize());
            }
        }
        MotionClip {
            pd_targets: Some(out),
            pd_path: None,
            ..self.clone()
        }
    }

    /// The PD targets at time `t` (s), slerped between the two nearest frames as
    /// [`Self::sample`] does (a looping clip wraps round); `None` without targets.
    pub fn sample_targets(&self, t: f32) -> Option<Vec<Quat>> {
        self.pd_targets.as_ref()?;
        let (i, s, _) = self.frame_split(t);
        let (a, b) = (self.targets(i)?, self.targets(i + 1)?);
        Some(
            a.iter()
                .zip(b)
                .map(|(a, b)| a.slerp(*b, s).normalize())
                .collect(),
        )
    }

    /// Frames of the searched path ([`Self::pd_path`]); 0 without one.
    pub fn path_frames(&self) -> usize {
        self.pd_path
            .as_ref()
            .map_or(0, |p| p.len() / self.bodies.len().max(1))
    }

    /// The time (s) the searched path covers: from 0 to its last frame.
    pub fn path_duration(&self) -> f32 {
        self.path_frames().saturating_sub(1) as f32 * self.frame_time
    }

    /// The searched path's body states at time `t` (s) within [`Self::path_duration`],
    /// interpolated between its two nearest frames (positions and velocities linearly,
    /// rotations by slerp); `None` without a path or outside it.
    pub fn sample_path(&self, t: f32) -> Option<Vec<BodyState>> {
        let path = self.pd_path.as_ref()?;
        let frames = self.path_frames();
        if frames < 2 || !(0.0..=self.path_duration()).contains(&t) {
            return None;
        }
        let x = t / self.frame_time;
        let i = (x.floor() as usize).min(frames - 2);
        let s = x - i as f32;
        let b = self.bodies.len();
        let (a, c) = (&path[i * b..(i + 1) * b], &path[(i + 1) * b..(i + 2) * b]);
        Some(a.iter().zip(c).map(|(a, c)| lerp_state(a, c, s)).collect())
    }

    /// The frame before time `t` (s) and how far towards the next one `t` is, within one cycle
    /// of a looping clip (clamped to the clip otherwise), with how many cycles `t` is away.
    fn frame_split(&self, t: f32) -> (usize, f32, i64) {
        let last = self.num_frames() - 1;
        let duration = self.duration();
        let (cycles, t) = if self.looping {
            let n = (t / duration).floor();
            (n as i64, t - n * duration)
        } else {
            (0, t.clamp(0.0, duration))
        };
        let x = (t / self.frame_time).clamp(0.0, last as f32);
        let i = (x.floor() as usize).min(last.saturating_sub(1));
        (i, x - i as f32, cycles)
    }

    /// The root's world pose at frame `f`.
    pub fn root(&self, f: usize) -> Pose {
        Pose::from_parts(self.root_position[f], self.root_rotation[f])
    }

    /// Checks sizes, finiteness and unit quaternions, and that the clip was made for `model`'s
    /// skeleton when one is given.
    pub fn validate(&self, model: Option<&CharacterModel>) -> Result<()> {
        let t = self.num_frames();
        ensure!(
            t >= 2,
            "motion `{}`: {t} frames; at least 2 needed",
            self.name
        );
        ensure!(
            self.frame_time.is_finite() && self.frame_time > 0.0,
            "motion `{}`: frame_time {} must be positive",
            self.name,
            self.frame_time
        );
        ensure!(
            self.root_rotation.len() == t && self.local_rotation.len() == t * self.num_joints(),
            "motion `{}`: {} root rotations and {} local rotations for {t} frames of {} joints",
            self.name,
            self.root_rotation.len(),
            self.local_rotation.len(),
            self.num_joints()
        );
        for (f, p) in self.root_position.iter().enumerate() {
            ensure!(
                p.is_finite(),
                "motion `{}`: root position of frame {f} is not finite",
                self.name
            );
        }
        if let Some(targets) = &self.pd_targets {
            ensure!(
                targets.len() == self.local_rotation.len(),
                "motion `{}`: {} PD targets for {t} frames of {} joints",
                self.name,
                targets.len(),
                self.num_joints()
            );
        }
        let unit = |q: &Quat| q.is_finite() && (q.length() - 1.0).abs() < 1e-3;
        if let Some(path) = &self.pd_path {
            let b = self.bodies.len();
            ensure!(
                b > 0 && path.len() % b == 0 && path.len() / b <= t,
                "motion `{}`: {} path states are not whole frames of {b} bodies within {t} frames",
                self.name,
                path.len()
            );
            for (i, st) in path.iter().enumerate() {
                let (frame, body) = (i / b, &self.bodies[i % b]);
                // Within 1 km of the origin, moving under 1 km/s, turning under 1,000 rad/s.
                let bounded = |v: &[f32; 3], limit: f32| v.iter().all(|x| x.abs() < limit);
                ensure!(
                    bounded(&st.position, 1e3),
                    "motion `{}`: path frame {frame}, {body}: position {:?} is not finite or beyond 1 km",
                    self.name,
                    st.position
                );
                ensure!(
                    bounded(&st.linear_velocity, 1e3) && bounded(&st.angular_velocity, 1e3),
                    "motion `{}`: path frame {frame}, {body}: velocities {:?} / {:?} are not finite or beyond 1,000",
                    self.name,
                    st.linear_velocity,
                    st.angular_velocity
                );
                ensure!(
                    unit(&Quat::from_array(st.rotation)),
                    "motion `{}`: path frame {frame}, {body}: rotation {:?} is not a unit quaternion",
                    self.name,
                    st.rotation
                );
            }
        }
        for (i, q) in self
            .root_rotation
            .iter()
            .chain(&self.local_rotation)
            .enumerate()
        {
            ensure!(
                unit(q),
                "motion `{}`: rotation {i} is not a unit quaternion ({q:?})",
                self.name
            );
        }
        let j = self.num_joints().max(1);
        for (i, q) in self.pd_targets.iter().flatten().enumerate() {
            ensure!(
                unit(q),
                "motion `{}`: the PD target of frame {}, joint {} is not a unit quaternion ({q:?})",
                self.name,
                i / j,
                i % j
            );
        }
        if let Some(m) = model {
            let names: Vec<&str> = m.mjcf.bodies.iter().map(|b| b.name.as_str()).collect();
            if names != self.bodies {
                let first = names
                    .iter()
                    .zip(&self.bodies)
                    .position(|(a, b)| a != b)
                    .unwrap_or(names.len().min(self.bodies.len()));
                bail!(
                    "motion `{}` was made for another skeleton: {} bodies against the character's {}, first difference at body {first} ({:?} vs {:?})",
                    self.name,
                    self.bodies.len(),
                    names.len(),
                    self.bodies.get(first),
                    names.get(first)
                );
            }
        }
        Ok(())
    }

    /// World poses of every body at frame `f`.
    pub fn body_poses(&self, model: &CharacterModel, f: usize) -> Vec<Pose> {
        kinematics::body_poses(model, self.root(f), self.local(f))
    }

    /// The body poses of the frames before and after frame `f` and the time between them, for
    /// central differences (one-sided at the ends of a clip that does not loop; across the seam
    /// of one that does, where the last frame is the first one of the next cycle, DeepMimic's
    /// convention, and the frame before the first is the last-but-one moved back by a cycle).
    /// Also returns the frame's index within the clip.
    pub fn neighbours(
        &self,
        model: &CharacterModel,
        f: usize,
    ) -> (usize, Vec<Pose>, Vec<Pose>, f32) {
        let t = self.num_frames();
        let (f, prev, next, steps) = if self.looping {
            let cycle = t - 1;
            let f = f % cycle;
            (f, (f + cycle - 1) % cycle, f + 1, 2.0)
        } else if f == 0 {
            (0, 0, 1, 1.0)
        } else if f + 1 >= t {
            (t - 1, t - 2, t - 1, 1.0)
        } else {
            (f, f - 1, f + 1, 2.0)
        };
        let mut a = self.body_poses(model, prev);
        let b = self.body_poses(model, next);
        if self.looping && f == 0 {
            let back = self.cycle_offset().inverse();
            for p in &mut a {
                *p = back * *p;
            }
        }
        (f, a, b, steps * self.frame_time)
    }

    /// Per body at frame `f`: the lowest point of its geoms and the velocity of that material
    /// point (central differences, [`Self::neighbours`]); None for a body without geoms. The
    /// horizontal part of the velocity of a foot's lowest point is its skating speed.
    pub fn lowest_point_velocities(
        &self,
        model: &CharacterModel,
        f: usize,
    ) -> Vec<Option<(Vec3, Vec3)>> {
        let (f, before, after, dt) = self.neighbours(model, f);
        let poses = self.body_poses(model, f);
        (0..poses.len())
            .map(|b| {
                kinematics::lowest_point_velocity(model, b, [before[b], poses[b], after[b]], dt)
            })
            .collect()
    }

    /// Body states at frame `f`, velocities by central differences ([`Self::neighbours`]).
    /// Linear velocities are those of the body frames' origins (the simulator reports its bodies'
    /// centre-of-mass velocities; [`crate::sim::World::set_kinematic_state`] converts).
    pub fn body_states(&self, model: &CharacterModel, f: usize) -> Vec<BodyState> {
        let (f, a, b, dt) = self.neighbours(model, f);
        let here = self.body_poses(model, f);
        here.iter()
            .zip(a.iter().zip(&b))
            .map(|(p, (pa, pb))| {
                let v = (pb.translation - pa.translation) / dt;
                let w = kinematics::angular_velocity(pa.rotation, pb.rotation, dt);
                BodyState {
                    position: p.translation.to_array(),
                    rotation: p.rotation.to_array(),
                    linear_velocity: v.to_array(),
                    angular_velocity: w.to_array(),
                }
            })
            .collect()
    }

    /// The root pose and every joint's local rotation at time `t` (s), interpolated between
    /// the two nearest frames (positions linearly, rotations by slerp). A looping clip continues
    /// past its end, each further cycle moved by [`Self::cycle_offset`]; one that does not loop
    /// holds its first frame before 0 and its last after its end.
    pub fn sample(&self, t: f32) -> (Pose, Vec<Quat>) {
        let (i, s, cycles) = self.frame_split(t);
        let root = Pose::from_parts(
            self.root_position[i].lerp(self.root_position[i + 1], s),
            self.root_rotation[i]
                .slerp(self.root_rotation[i + 1], s)
                .normalize(),
        );
        let local = self
            .local(i)
            .iter()
            .zip(self.local(i + 1))
            .map(|(a, b)| a.slerp(*b, s).normalize())
            .collect();
        let mut shift = Pose::IDENTITY;
        let step = if cycles >= 0 {
            self.cycle_offset()
        } else {
            self.cycle_offset().inverse()
        };
        for _ in 0..cycles.unsigned_abs() {
            shift = step * shift;
        }
        (shift * root, local)
    }

    /// The clip resampled at `rate` frames per second over its whole length (a looping clip
    /// keeps a whole number of frames per cycle, so its frame time is within a few percent of
    /// `1 / rate`).
    pub fn resampled(&self, rate: f32) -> MotionClip {
        let d = self.duration();
        let (frames, frame_time) = if self.looping {
            let n = (d * rate).round().max(1.0) as usize;
            (n + 1, d / n as f32)
        } else {
            ((d * rate).floor() as usize + 1, 1.0 / rate)
        };
        let mut out = MotionClip {
            frame_time,
            root_position: Vec::with_capacity(frames),
            root_rotation: Vec::with_capacity(frames),
            local_rotation: Vec::with_capacity(frames * self.num_joints()),
            pd_targets: self
                .pd_targets
                .as_ref()
                .map(|_| Vec::with_capacity(frames * self.num_joints())),
            pd_path: self.pd_path.as_ref().map(|_| Vec::new()),
            ..self.clone()
        };
        for f in 0..frames {
            // The last frame of a loop is the next cycle's first: sample it just before.
            let t = (f as f32 * frame_time).min(d);
            let (root, local) = if self.looping && f + 1 == frames {
                let (r, l) = self.sample(0.0);
                (self.cycle_offset() * r, l)
            } else {
                self.sample(t)
            };
            out.root_position.push(root.translation);
            out.root_rotation.push(root.rotation);
            out.local_rotation.extend(local);
            if let Some(targets) = &mut out.pd_targets {
                // A loop's last frame keeps the original's last targets (unlike its pose, they
                // need not equal the first frame's).
                let at = if self.looping && f + 1 == frames {
                    d
                } else {
                    t
                };
                targets.extend(self.sample_targets(at).expect("the clip has targets"));
            }
            if let (Some(path), Some(states)) = (&mut out.pd_path, self.sample_path(t)) {
                // The path's frames stop where the original's path does.
                if path.len() == f * self.bodies.len() {
                    path.extend(states);
                }
            }
        }
        out
    }

    /// The clip mirrored left to right (through the plane y = 0 of its own frame): every left
    /// body takes its right twin's motion and the other way round, positions and rotations
    /// reflected. Fails when a body named `L_...` or `R_...` has no twin of the other side; the
    /// character's rest pose must be symmetric for the result to be the same motion's mirror
    /// image (the default humanoid's is).
    pub fn mirrored(&self) -> Result<MotionClip> {
        let twin: Vec<usize> = self
            .bodies
            .iter()
            .map(|n| {
                let other = if let Some(r) = n.strip_prefix("L_") {
                    format!("R_{r}")
                } else if let Some(l) = n.strip_prefix("R_") {
                    format!("L_{l}")
                } else {
                    n.clone()
                };
                self.bodies
                    .iter()
                    .position(|b| *b == other)
                    .with_context(|| {
                        format!(
                            "motion `{}`: body {n} has no mirror twin {other}",
                            self.name
                        )
                    })
            })
            .collect::<Result<_>>()?;
        // Reflection through y = 0: positions (x, -y, z); rotations (-x, y, -z, w).
        let reflect = |q: Quat| Quat::from_xyzw(-q.x, q.y, -q.z, q.w);
        let j = self.num_joints();
        // Joint k moves body k + 1; its mirror is the twin body's joint.
        let mirror_frames = |rotations: &[Quat]| -> Vec<Quat> {
            rotations
                .chunks_exact(j.max(1))
                .flat_map(|frame| (0..j).map(|k| reflect(frame[twin[k + 1] - 1])))
                .collect()
        };
        let local_rotation = mirror_frames(&self.local_rotation);
        let pd_targets = self.pd_targets.as_deref().map(mirror_frames);
        let b = self.bodies.len();
        let pd_path = self.pd_path.as_deref().map(|path| {
            let flip = |v: [f32; 3]| [v[0], -v[1], v[2]];
            // An angular velocity is an axial vector: through y = 0 it turns to (-x, y, -z).
            let flip_axial = |v: [f32; 3]| [-v[0], v[1], -v[2]];
            path.chunks_exact(b)
                .flat_map(|frame| {
                    (0..b).map(|k| {
                        let st = &frame[twin[k]];
                        BodyState {
                            position: flip(st.position),
                            rotation: reflect(Quat::from_array(st.rotation)).to_array(),
                            linear_velocity: flip(st.linear_velocity),
                            angular_velocity: flip_axial(st.angular_velocity),
                        }
                    })
                })
                .collect()
        });
        Ok(MotionClip {
            name: format!("{}_mirrored", self.name),
            root_position: self
                .root_position
                .iter()
                .map(|p| Vec3::new(p.x, -p.y, p.z))
                .collect(),
            root_rotation: self.root_rotation.iter().map(|&q| reflect(q)).collect(),
            local_rotation,
            pd_targets,
            pd_path,
            ..self.clone()
        })
    }

    /// Makes a looping clip's last frame the first frame's pose, so that the loop has no seam
    /// (DeepMimic's loops do not close: the walk's last frame is up to 28 degrees from its
    /// first at one joint, a jolt in the reference's velocities at every cycle). The difference
    /// is blended in over the last `seconds`: joint rotations, the root's tilt (its heading
    /// and ground position stay, so the cycle offset is kept) and the root's height. A clip that
    /// does not loop is left alone.
    pub fn close_loop(&mut self, seconds: f32) {
        let t = self.num_frames();
        if !self.looping || t < 3 {
            return;
        }
        let j = self.num_joints();
        let last = t - 1;
        let span = ((seconds / self.frame_time).round() as usize).clamp(1, last);
        let turn =
            Quat::from_rotation_z(yaw(self.root_rotation[last]) - yaw(self.root_rotation[0]));
        let root_fix =
            (turn * self.root_rotation[0] * self.root_rotation[last].inverse()).normalize();
        let height_fix = self.root_position[0].z - self.root_position[last].z;
        let joint_fix: Vec<Quat> = (0..j)
            .map(|k| {
                (self.local_rotation[k] * self.local_rotation[last * j + k].inverse()).normalize()
            })
            .collect();
        for f in last - span + 1..=last {
            // Smoothstep from 0 (just before the span) to 1 (the last frame).
            let x = (f + span - last) as f32 / span as f32;
            let w = x * x * (3.0 - 2.0 * x);
            let part = |q: Quat| Quat::IDENTITY.slerp(q, w).normalize();
            self.root_rotation[f] = (part(root_fix) * self.root_rotation[f]).normalize();
            self.root_position[f].z += w * height_fix;
            let frame = &mut self.local_rotation[f * j..(f + 1) * j];
            for (q, fix) in frame.iter_mut().zip(&joint_fix) {
                *q = (part(*fix) * *q).normalize();
            }
        }
    }

    /// The change of the root's ground-plane pose over one cycle of a looping clip (from the
    /// first frame to the last): the offset that continues the motion into the next cycle.
    /// Identity for a clip that does not loop.
    pub fn cycle_offset(&self) -> Pose {
        if !self.looping {
            return Pose::IDENTITY;
        }
        let t = self.num_frames();
        let (y0, y1) = (yaw(self.root_rotation[0]), yaw(self.root_rotation[t - 1]));
        let (p0, p1) = (self.root_position[0], self.root_position[t - 1]);
        let end = Pose::from_parts(Vec3::new(p1.x, p1.y, 0.0), Quat::from_rotation_z(y1));
        let start = Pose::from_parts(Vec3::new(p0.x, p0.y, 0.0), Quat::from_rotation_z(y0));
        end * start.inverse()
    }

    /// Mean root speed in the ground plane over the clip (m/s).
    pub fn root_speed(&self) -> f32 {
        let t = self.num_frames();
        let d = self.root_position[t - 1] - self.root_position[0];
        Vec3::new(d.x, d.y, 0.0).length() / self.duration()
    }

    /// The clip as safetensors bytes (layout in the module docs).
    pub fn to_bytes(&self) -> Result<Vec<u8>> {
        self.validate(None)?;
        let t = self.num_frames();
        let floats = |v: Vec<f32>| -> Vec<u8> { v.iter().flat_map(|x| x.to_le_bytes()).collect() };
        let root_position = floats(
            self.root_position
                .iter()
                .flat_map(|p| p.to_array())
                .collect(),
        );
        let root_rotation = floats(
            self.root_rotation
                .iter()
                .flat_map(|q| q.to_array())
                .collect(),
        );
        let local_rotation = floats(
            self.local_rotation
                .iter()
                .flat_map(|q| q.to_array())
                .collect(),
        );
        let pd_target = self
            .pd_targets
            .as_ref()
            .map(|t| floats(t.iter().flat_map(|q| q.to_array()).collect()));
        let pd_path = self.pd_path.as_ref().map(|p| {
            floats(
                p.iter()
                    .flat_map(|st| {
                        (st.position.iter())
                            .chain(&st.rotation)
                            .chain(&st.linear_velocity)
                            .chain(&st.angular_velocity)
                            .copied()
                            .collect::<Vec<f32>>()
                    })
                    .collect(),
            )
        });
        let mut views = vec![
            (
                "root_position",
                TensorView::new(Dtype::F32, vec![t, 3], &root_position)?,
            ),
            (
                "root_rotation",
                TensorView::new(Dtype::F32, vec![t, 4], &root_rotation)?,
            ),
            (
                "local_rotation",
                TensorView::new(Dtype::F32, vec![t, self.num_joints(), 4], &local_rotation)?,
            ),
        ];
        if let Some(bytes) = &pd_path {
            let frames = self.path_frames();
            views.push((
                "pd_path",
                TensorView::new(Dtype::F32, vec![frames, self.bodies.len(), 13], bytes)?,
            ));
        }
        if let Some(bytes) = &pd_target {
            views.push((
                "pd_target",
                TensorView::new(Dtype::F32, vec![t, self.num_joints(), 4], bytes)?,
            ));
        }
        let metadata: HashMap<String, String> = [
            ("format", MOTION_FORMAT.to_string()),
            ("version", MOTION_VERSION.to_string()),
            ("name", self.name.clone()),
            ("source", self.source.clone()),
            ("frame_time", format!("{}", self.frame_time)),
            (
                "loop",
                if self.looping { "wrap" } else { "none" }.to_string(),
            ),
            ("bodies", serde_json::to_string(&self.bodies)?),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_string(), v))
        .collect();
        Ok(safetensors::serialize(views, Some(metadata))?)
    }

    /// Reads a clip from safetensors bytes, naming the field at fault.
    pub fn from_bytes(bytes: &[u8]) -> Result<Self> {
        let (_, meta) =
            safetensors::SafeTensors::read_metadata(bytes).context("not a safetensors file")?;
        let meta = meta.metadata().clone().unwrap_or_default();
        let get = |k: &str| -> Result<&String> {
            meta.get(k)
                .with_context(|| format!("motion file: no `{k}` metadata"))
        };
        ensure!(
            get("format")? == MOTION_FORMAT,
            "motion file: format `{}`, expected `{MOTION_FORMAT}`",
            get("format")?
        );
        ensure!(
            get("version")? == MOTION_VERSION,
            "motion file: version `{}`; this build reads version {MOTION_VERSION}",
            get("version")?
        );
        let bodies: Vec<String> =
            serde_json::from_str(get("bodies")?).context("motion file: `bodies` metadata")?;
        let frame_time: f32 = get("frame_time")?
            .parse()
            .context("motion file: `frame_time` metadata")?;
        let looping = match get("loop")?.as_str() {
            "wrap" => true,
            "none" => false,
            other => bail!("motion file: `loop` is `{other}`, expected `wrap` or `none`"),
        };
        let st = safetensors::SafeTensors::deserialize(bytes)?;
        let tensor = |name: &str, tail: &[usize]| -> Result<Vec<f32>> {
            let v = st
                .tensor(name)
                .with_context(|| format!("motion file: no tensor `{name}`"))?;
            ensure!(
                v.dtype() == Dtype::F32,
                "motion file: `{name}` is {:?}, expected F32",
                v.dtype()
            );
            ensure!(
                v.shape().len() == tail.len() + 1 && v.shape()[1..] == *tail,
                "motion file: `{name}` has shape {:?}, expected [frames, {}]",
                v.shape(),
                tail.iter()
                    .map(usize::to_string)
                    .collect::<Vec<_>>()
                    .join(", ")
            );
            Ok(v.data()
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect())
        };
        let joints = bodies.len().saturating_sub(1);
        let pos = tensor("root_position", &[3])?;
        let rot = tensor("root_rotation", &[4])?;
        let local = tensor("local_rotation", &[joints, 4])?;
        let quats = |v: &[f32]| -> Vec<Quat> {
            v.chunks_exact(4)
                .map(|c| Quat::from_xyzw(c[0], c[1], c[2], c[3]))
                .collect()
        };
        let pd_path = match st.tensor("pd_path") {
            Ok(_) => Some(
                tensor("pd_path", &[bodies.len(), 13])?
                    .chunks_exact(13)
                    .map(|c| BodyState {
                        position: [c[0], c[1], c[2]],
                        rotation: [c[3], c[4], c[5], c[6]],
                        linear_velocity: [c[7], c[8], c[9]],
                        angular_velocity: [c[10], c[11], c[12]],
                    })
                    .collect(),
            ),
            Err(_) => None,
        };
        let clip = MotionClip {
            name: get("name")?.clone(),
            source: get("source")?.clone(),
            frame_time,
            looping,
            bodies,
            root_position: pos.chunks_exact(3).map(Vec3::from_slice).collect(),
            root_rotation: quats(&rot),
            local_rotation: quats(&local),
            pd_targets: match st.tensor("pd_target") {
                Ok(_) => Some(quats(&tensor("pd_target", &[joints, 4])?)),
                Err(_) => None,
            },
            pd_path,
        };
        clip.validate(None)?;
        Ok(clip)
    }

    /// Writes the clip to `path` (through a temporary file and a rename).
    pub fn save(&self, path: impl AsRef<Path>) -> Result<()> {
        write_atomically(path.as_ref(), &self.to_bytes()?)?;
        Ok(())
    }

    /// Reads a clip from `path`.
    pub fn load(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
        Self::from_bytes(&bytes).with_context(|| format!("reading {}", path.display()))
    }
}

/// Body state `s` of the way from `a` to `b`: positions and velocities linearly, the rotation
/// by slerp.
pub(crate) fn lerp_state(a: &BodyState, b: &BodyState, s: f32) -> BodyState {
    let lerp3 =
        |x: [f32; 3], y: [f32; 3]| Vec3::from_array(x).lerp(Vec3::from_array(y), s).to_array();
    let (qa, qb) = (Quat::from_array(a.rotation), Quat::from_array(b.rotation));
    BodyState {
        position: lerp3(a.position, b.position),
        rotation: qa.slerp(qb, s).normalize().to_array(),
        linear_velocity: lerp3(a.linear_velocity, b.linear_velocity),
        angular_velocity: lerp3(a.angular_velocity, b.angular_velocity),
    }
}

/// The heading (rotation about world z) of a rotation: the yaw of its x axis.
pub fn yaw(q: Quat) -> f32 {
    let x = q * Vec3::X;
    x.y.atan2(x.x)
}
