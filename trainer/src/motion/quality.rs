//! Motion quality of a rollout: how human its poses are and how it moves, numbers that can sit
//! beside a success rate (the paper's second claim is that Task Tokens keep the BFM's motion
//! human-like where fine-tuning and PPO from scratch lose it).
//!
//! For a [`Recording`] (any simulator's: the demo's, `eval`'s, `examples/mujoco --record`'s):
//! - **pose distance**: per frame, the mean angle (over the pelvis's tilt and every joint's local
//!   rotation) to the nearest frame of the motion-capture clips and their mirror images
//!   ([`PoseLibrary`]); the heading and the position do not count;
//! - **pelvis height** (m);
//! - **foot skating**: the median horizontal speed of a foot's lowest point while it is on the
//!   ground (below [`CONTACT_HEIGHT`]);
//! - **jerk**: the median over frames of the bodies' mean third derivative of position (m/s^3),
//!   robust to the jumps of a reset after a fall.
//!
//! The same numbers of a clip (through [`super::command::recording`]) are the reference.

use rapier3d::glamx::{Quat, Vec3};
use rapier3d::prelude::Pose;
use rayon::prelude::*;

use super::check::CONTACT_HEIGHT;
use super::clip::{yaw, MotionClip};
use super::kinematics;
use crate::export::Recording;
use crate::sim::CharacterModel;

/// The pose features of one frame: the pelvis's rotation with its heading removed, then every
/// joint's local rotation.
fn features(model: &CharacterModel, poses: &[Pose]) -> Vec<Quat> {
    let root = poses[0].rotation;
    let tilt = (Quat::from_rotation_z(-yaw(root)) * root).normalize();
    std::iter::once(tilt)
        .chain(kinematics::local_rotations(model, poses))
        .collect()
}

/// The mean angle (rad) between two poses' features.
fn distance(a: &[Quat], b: &[Quat]) -> f32 {
    let sum: f32 = a
        .iter()
        .zip(b)
        .map(|(p, q)| 2.0 * p.dot(*q).abs().min(1.0).acos())
        .sum();
    sum / a.len() as f32
}

/// The poses of a set of clips, searched for the nearest one.
#[derive(Clone, Debug)]
pub struct PoseLibrary {
    frames: Vec<Vec<Quat>>,
    /// The clips' names, with `mirror` for the mirror images.
    pub clips: Vec<String>,
}

impl PoseLibrary {
    /// Every frame of `clips` and of their mirror images; an error names a clip whose bodies
    /// are not `model`'s.
    pub fn from_clips(model: &CharacterModel, clips: &[MotionClip]) -> anyhow::Result<Self> {
        let mut frames = Vec::new();
        let mut names = Vec::new();
        let bodies: Vec<&str> = model.mjcf.bodies.iter().map(|b| b.name.as_str()).collect();
        for clip in clips {
            if clip.bodies != bodies {
                anyhow::bail!(
                    "the clip {} is of another skeleton ({} bodies) than the character's ({} bodies)",
                    clip.name,
                    clip.bodies.len(),
                    bodies.len()
                );
            }
            for c in [clip.clone(), clip.mirrored()?] {
                for f in 0..c.num_frames() {
                    frames.push(features(model, &c.body_poses(model, f)));
                }
            }
            names.push(clip.name.clone());
        }
        Ok(PoseLibrary {
            frames,
            clips: names,
        })
    }

    /// Every bundled clip ([`super::bundled_names`]) and its mirror image.
    pub fn bundled(model: &CharacterModel) -> anyhow::Result<Self> {
        let clips = super::bundled_names()
            .map(super::bundled)
            .collect::<anyhow::Result<Vec<_>>>()?;
        Self::from_clips(model, &clips)
    }

    /// Number of poses.
    pub fn len(&self) -> usize {
        self.frames.len()
    }

    /// Whether the library holds no pose.
    pub fn is_empty(&self) -> bool {
        self.frames.is_empty()
    }

    /// The distance (rad) from body poses to the nearest library pose.
    pub fn nearest(&self, model: &CharacterModel, poses: &[Pose]) -> f32 {
        let x = features(model, poses);
        self.frames
            .iter()
            .map(|f| distance(&x, f))
            .fold(f32::INFINITY, f32::min)
    }
}

/// The motion quality of a recording, or of the frames of one of its labels.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct Quality {
    /// What was measured (`all`, or the label, e.g. a task).
    pub label: String,
    /// Frames measured.
    pub frames: usize,
    /// Mean distance to the nearest motion-capture pose (degrees).
    pub pose_distance: f32,
    /// Median of the same (degrees).
    pub pose_distance_median: f32,
    /// Mean pelvis height (m).
    pub pelvis_height: f32,
    /// Median horizontal speed of a foot's lowest point on the ground (m/s); NaN when no foot
    /// touched the ground.
    pub skating: f32,
    /// Median over frames of the bodies' mean jerk (m/s^3); NaN with fewer than four frames.
    pub jerk: f32,
}

impl Quality {
    /// The header of [`Quality`]'s table rows.
    pub const HEADER: &'static str =
        "label          frames  pose distance deg (median)  pelvis m  skating m/s  jerk m/s^3";

    /// One table row.
    pub fn row(&self) -> String {
        format!(
            "{:<14} {:>6} {:>13.1} ({:>6.1}) {:>15.3} {:>12.3} {:>11.0}",
            self.label,
            self.frames,
            self.pose_distance,
            self.pose_distance_median,
            self.pelvis_height,
            self.skating,
            self.jerk
        )
    }
}

fn median(v: &mut [f32]) -> f32 {
    if v.is_empty() {
        return f32::NAN;
    }
    v.sort_by(f32::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

/// Measures `rec` (a recording of `model`'s character) over all its frames and over the frames
/// of each of its labels, in order of first appearance.
pub fn measure(
    model: &CharacterModel,
    library: &PoseLibrary,
    rec: &Recording,
) -> anyhow::Result<Vec<Quality>> {
    let names: Vec<&str> = model.mjcf.bodies.iter().map(|b| b.name.as_str()).collect();
    if rec.skeleton.names != names {
        anyhow::bail!(
            "the recording's bodies {:?} are not the character's {:?}",
            rec.skeleton.names,
            names
        );
    }
    let poses: Vec<Vec<Pose>> = rec
        .frames
        .iter()
        .map(|frame| {
            frame
                .iter()
                .map(|s| {
                    let [x, y, z, w] = s.rotation;
                    Pose::from_parts(Vec3::from_array(s.position), Quat::from_xyzw(x, y, z, w))
                })
                .collect()
        })
        .collect();
    let distances: Vec<f32> = poses
        .par_iter()
        .map(|p| library.nearest(model, p).to_degrees())
        .collect();
    let dt = rec.frame_time as f32;
    let feet: Vec<usize> = (0..model.num_bodies())
        .filter(|&b| model.is_foot[b])
        .collect();
    // Per frame: the skating speeds of the feet on the ground (central differences of the
    // lowest point as a material point of the foot) and the mean jerk (third differences).
    let n = poses.len();
    let skating: Vec<Vec<f32>> = (0..n)
        .map(|f| {
            if f == 0 || f + 1 >= n {
                return Vec::new();
            }
            feet.iter()
                .filter_map(|&b| {
                    let around = [poses[f - 1][b], poses[f][b], poses[f + 1][b]];
                    let (point, v) = kinematics::lowest_point_velocity(model, b, around, 2.0 * dt)?;
                    (point.z < CONTACT_HEIGHT).then(|| Vec3::new(v.x, v.y, 0.0).length())
                })
                .collect()
        })
        .collect();
    let jerk: Vec<Option<f32>> = (0..n)
        .map(|f| {
            if f == 0 || f + 2 >= n {
                return None;
            }
            let p = |k: usize, b: usize| poses[k][b].translation;
            let sum: f32 = (0..model.num_bodies())
                .map(|b| {
                    ((p(f + 2, b) - 3.0 * p(f + 1, b) + 3.0 * p(f, b) - p(f - 1, b))
                        / (dt * dt * dt))
                        .length()
                })
                .sum();
            Some(sum / model.num_bodies() as f32)
        })
        .collect();

    let summarise = |label: &str, keep: &dyn Fn(usize) -> bool| -> Quality {
        let frames: Vec<usize> = (0..n).filter(|&f| keep(f)).collect();
        let mut d: Vec<f32> = frames.iter().map(|&f| distances[f]).collect();
        let mean = d.iter().sum::<f32>() / d.len().max(1) as f32;
        let height = frames
            .iter()
            .map(|&f| poses[f][0].translation.z)
            .sum::<f32>()
            / frames.len().max(1) as f32;
        let mut s: Vec<f32> = frames
            .iter()
            .flat_map(|&f| skating[f].iter().copied())
            .collect();
        // A jerk window must lie within the label's frames (a task switch is not a motion).
        let mut j: Vec<f32> = frames
            .iter()
            .filter(|&&f| f >= 1 && (f - 1..=f + 2).all(|k| k < n && keep(k)))
            .filter_map(|&f| jerk[f])
            .collect();
        Quality {
            label: label.to_string(),
            frames: frames.len(),
            pose_distance: mean,
            pose_distance_median: median(&mut d),
            pelvis_height: height,
            skating: median(&mut s),
            jerk: median(&mut j),
        }
    };
    let mut out = vec![summarise("all", &|_| true)];
    let labels = rec.distinct_labels();
    if labels.len() > 1 {
        for label in &labels {
            out.push(summarise(label, &|f| {
                rec.labels[f].as_deref() == Some(label.as_str())
            }));
        }
    }
    Ok(out)
}
