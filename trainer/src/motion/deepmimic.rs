//! The DeepMimic motion format (the `humanoid3d_*.txt` clips of bullet3's `pybullet_data`) and
//! its retargeting to our SMPL humanoid.
//!
//! A DeepMimic file is JSON: `{"Loop": "wrap" | "none", "Frames": [[44 values], ...]}`; per
//! frame the frame's duration (s), the root position (m, y up), the root rotation and the local
//! rotations of chest, neck, right hip, right knee, right ankle, right shoulder, right elbow, then
//! the left leg and arm in the same order. Spherical joints are quaternions (w, x, y, z), knees
//! and elbows one angle (rad) about the joint's z axis. The character (bullet3's
//! `humanoid/humanoid.urdf`, loaded at scale 0.25) faces +x, y up, z to its right; its rest pose
//! stands with the arms hanging down.
//!
//! Retargeting works on world rotations: each DeepMimic body's rotation from its rest pose is
//! given to the matching SMPL body, after an alignment of the two rest poses (our arms are out
//! to the sides, DeepMimic's down). The chest's rotation is spread evenly over Torso, Spine and
//! Chest, the neck's over Neck and Head; collars, wrists, hands and toes stay at rest. The root's
//! path is scaled by the ratio of the leg lengths, and the clip is put on the ground with its toes
//! bent where they would dip into it ([`super::ground`]).

use anyhow::{bail, ensure, Context, Result};
use rapier3d::glamx::{Quat, Vec3};
use rapier3d::prelude::Pose;

use super::clip::MotionClip;
use super::kinematics;
use crate::sim::CharacterModel;

/// Values per DeepMimic frame.
pub const FRAME_SIZE: usize = 44;

/// A DeepMimic clip as read from its file (y up, the file's own units and rotations).
#[derive(Clone, Debug)]
pub struct DeepMimicClip {
    /// Whether the clip loops (`"Loop": "wrap"`).
    pub looping: bool,
    /// The frames, [`FRAME_SIZE`] values each.
    pub frames: Vec<[f64; FRAME_SIZE]>,
}

/// The joints of the DeepMimic humanoid, in frame order after the root.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum DmJoint {
    Chest,
    Neck,
    RightHip,
    RightKnee,
    RightAnkle,
    RightShoulder,
    RightElbow,
    LeftHip,
    LeftKnee,
    LeftAnkle,
    LeftShoulder,
    LeftElbow,
}

impl DmJoint {
    const ALL: [DmJoint; 12] = [
        DmJoint::Chest,
        DmJoint::Neck,
        DmJoint::RightHip,
        DmJoint::RightKnee,
        DmJoint::RightAnkle,
        DmJoint::RightShoulder,
        DmJoint::RightElbow,
        DmJoint::LeftHip,
        DmJoint::LeftKnee,
        DmJoint::LeftAnkle,
        DmJoint::LeftShoulder,
        DmJoint::LeftElbow,
    ];

    /// The joint's place in [`Self::ALL`] (frame order).
    fn index(self) -> usize {
        self as usize
    }

    /// Whether the joint is a one-angle hinge (about its z axis).
    fn is_hinge(self) -> bool {
        matches!(
            self,
            DmJoint::RightKnee | DmJoint::RightElbow | DmJoint::LeftKnee | DmJoint::LeftElbow
        )
    }

    /// The joint's parent (None: the root).
    fn parent(self) -> Option<DmJoint> {
        use DmJoint::*;
        match self {
            Chest | RightHip | LeftHip => None,
            Neck | RightShoulder | LeftShoulder => Some(Chest),
            RightKnee => Some(RightHip),
            RightAnkle => Some(RightKnee),
            RightElbow => Some(RightShoulder),
            LeftKnee => Some(LeftHip),
            LeftAnkle => Some(LeftKnee),
            LeftElbow => Some(LeftShoulder),
        }
    }

    /// Offset from the parent joint in the parent's frame (DeepMimic coordinates, m: the
    /// URDF's offsets times the 0.25 scale the clips were made at).
    fn offset(self) -> Vec3 {
        use DmJoint::*;
        let v = match self {
            Chest => [0.0, 0.944604, 0.0],
            Neck => [0.0, 0.895576, 0.0],
            RightHip => [0.0, 0.0, 0.339548],
            LeftHip => [0.0, 0.0, -0.339548],
            RightKnee | LeftKnee => [0.0, -1.686184, 0.0],
            RightAnkle | LeftAnkle => [0.0, -1.63948, 0.0],
            RightShoulder => [-0.0962, 0.974, 0.73244],
            LeftShoulder => [-0.0962, 0.974, -0.73244],
            RightElbow | LeftElbow => [0.0, -1.099152, 0.0],
        };
        Vec3::from_array(v) * 0.25
    }
}

/// Where each SMPL body's motion comes from.
#[derive(Clone, Copy, Debug)]
enum Source {
    /// The root.
    Root,
    /// A share of a DeepMimic joint's local rotation: `(joint, fraction)`.
    Share(DmJoint, f32),
    /// The joint's own rotation, seen through a rest-pose alignment (world frame at rest).
    Aligned(DmJoint, Quat),
    /// Held at rest.
    Rest,
}

/// The source of each SMPL body (by name).
fn source_of(name: &str) -> Result<Source> {
    use std::f32::consts::FRAC_PI_2;
    // Our arms point along +y (left) / -y (right) at rest, DeepMimic's hang along -z.
    let left_arm = Quat::from_rotation_x(-FRAC_PI_2);
    let right_arm = Quat::from_rotation_x(FRAC_PI_2);
    Ok(match name {
        "Pelvis" => Source::Root,
        "Torso" | "Spine" | "Chest" => Source::Share(DmJoint::Chest, 1.0 / 3.0),
        "Neck" | "Head" => Source::Share(DmJoint::Neck, 0.5),
        "L_Hip" => Source::Aligned(DmJoint::LeftHip, Quat::IDENTITY),
        "L_Knee" => Source::Aligned(DmJoint::LeftKnee, Quat::IDENTITY),
        "L_Ankle" => Source::Aligned(DmJoint::LeftAnkle, Quat::IDENTITY),
        "R_Hip" => Source::Aligned(DmJoint::RightHip, Quat::IDENTITY),
        "R_Knee" => Source::Aligned(DmJoint::RightKnee, Quat::IDENTITY),
        "R_Ankle" => Source::Aligned(DmJoint::RightAnkle, Quat::IDENTITY),
        "L_Shoulder" => Source::Aligned(DmJoint::LeftShoulder, left_arm),
        "L_Elbow" => Source::Aligned(DmJoint::LeftElbow, left_arm),
        "R_Shoulder" => Source::Aligned(DmJoint::RightShoulder, right_arm),
        "R_Elbow" => Source::Aligned(DmJoint::RightElbow, right_arm),
        "L_Toe" | "R_Toe" | "L_Thorax" | "R_Thorax" | "L_Wrist" | "R_Wrist" | "L_Hand"
        | "R_Hand" => Source::Rest,
        other => bail!("no DeepMimic source for body `{other}` (the importer maps SMPL bodies)"),
    })
}

/// DeepMimic coordinates (x forward, y up, z right) to ours (x forward, y left, z up): a
/// rotation of +90 degrees about x.
fn to_ours() -> Quat {
    Quat::from_rotation_x(std::f32::consts::FRAC_PI_2)
}

impl DeepMimicClip {
    /// Parses a DeepMimic motion file's text.
    pub fn parse(text: &str) -> Result<Self> {
        #[derive(serde::Deserialize)]
        struct File {
            #[serde(rename = "Loop")]
            looping: Option<String>,
            #[serde(rename = "Frames")]
            frames: Vec<Vec<f64>>,
        }
        let file: File = serde_json::from_str(text).context("not a DeepMimic motion file")?;
        let looping = match file.looping.as_deref() {
            Some("wrap") => true,
            Some("none") | None => false,
            Some(other) => bail!("`Loop` is `{other}`, expected `wrap` or `none`"),
        };
        ensure!(
            file.frames.len() >= 2,
            "{} frames; at least 2 needed",
            file.frames.len()
        );
        let mut frames = Vec::with_capacity(file.frames.len());
        for (f, values) in file.frames.iter().enumerate() {
            let frame: [f64; FRAME_SIZE] = values.as_slice().try_into().map_err(|_| {
                anyhow::anyhow!(
                    "frame {f} has {} values; the humanoid3d format has {FRAME_SIZE}",
                    values.len()
                )
            })?;
            ensure!(
                frame.iter().all(|v| v.is_finite()),
                "frame {f} holds a value that is not finite"
            );
            frames.push(frame);
        }
        for (f, frame) in frames[..frames.len() - 1].iter().enumerate() {
            ensure!(frame[0] > 0.0, "frame {f} has duration {}", frame[0]);
        }
        Ok(DeepMimicClip { looping, frames })
    }

    /// Reads and parses a DeepMimic motion file.
    pub fn load(path: impl AsRef<std::path::Path>) -> Result<Self> {
        let path = path.as_ref();
        let text =
            std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        Self::parse(&text).with_context(|| format!("reading {}", path.display()))
    }

    /// Length in seconds (the durations of every frame but the last).
    pub fn duration(&self) -> f64 {
        self.frames[..self.frames.len() - 1]
            .iter()
            .map(|f| f[0])
            .sum()
    }

    /// The pose at time `t` (s, clamped to the clip), in our coordinates: root position, root
    /// rotation and each joint's local rotation, interpolated between the two nearest frames.
    fn pose_at(&self, t: f64) -> (Vec3, Quat, [Quat; 12]) {
        let mut start = 0.0;
        let mut i = 0;
        while i + 2 < self.frames.len() && start + self.frames[i][0] <= t {
            start += self.frames[i][0];
            i += 1;
        }
        let a = &self.frames[i];
        let b = &self.frames[(i + 1).min(self.frames.len() - 1)];
        let s = ((t - start) / a[0]).clamp(0.0, 1.0) as f32;
        let q = to_ours();
        let pos = |f: &[f64; FRAME_SIZE]| q * Vec3::new(f[1] as f32, f[2] as f32, f[3] as f32);
        let quat = |f: &[f64; FRAME_SIZE], k: usize| {
            let r = Quat::from_xyzw(
                f[k + 1] as f32,
                f[k + 2] as f32,
                f[k + 3] as f32,
                f[k] as f32,
            )
            .normalize();
            q * r * q.inverse()
        };
        let root_pos = pos(a).lerp(pos(b), s);
        let root_rot = quat(a, 4).slerp(quat(b, 4), s).normalize();
        let mut local = [Quat::IDENTITY; 12];
        let mut k = 8;
        for (j, joint) in DmJoint::ALL.iter().enumerate() {
            if joint.is_hinge() {
                let axis = q * Vec3::Z;
                let angle = (a[k] as f32) * (1.0 - s) + (b[k] as f32) * s;
                local[j] = Quat::from_axis_angle(axis, angle);
                k += 1;
            } else {
                local[j] = quat(a, k).slerp(quat(b, k), s).normalize();
                k += 4;
            }
        }
        debug_assert_eq!(k, FRAME_SIZE);
        (root_pos, root_rot, local)
    }

    /// World rotations of the DeepMimic joints (identity at rest) for a root rotation and local
    /// rotations (only rotations are retargeted; positions come from our skeleton).
    fn world_rotations(root: Quat, local: &[Quat; 12]) -> [Quat; 12] {
        let mut world = [Quat::IDENTITY; 12];
        for (j, joint) in DmJoint::ALL.iter().enumerate() {
            let parent = joint.parent().map_or(root, |p| world[p.index()]);
            world[j] = (parent * local[j]).normalize();
        }
        world
    }

    /// The DeepMimic leg length (hip to ankle, m).
    fn leg_length() -> f32 {
        DmJoint::RightKnee.offset().length() + DmJoint::RightAnkle.offset().length()
    }

    /// Retargets the clip to `model` (an SMPL humanoid), resampled at `rate` frames per second
    /// (a looping clip gets a whole number of frames per cycle, so its frame time is within a
    /// few percent of `1 / rate`).
    pub fn retarget(
        &self,
        model: &CharacterModel,
        name: &str,
        source: &str,
        rate: f32,
    ) -> Result<MotionClip> {
        ensure!(
            rate.is_finite() && rate > 0.0,
            "frame rate {rate} must be positive"
        );
        let sources: Vec<Source> = model
            .mjcf
            .bodies
            .iter()
            .map(|b| source_of(&b.name))
            .collect::<Result<_>>()?;
        let bodies = &model.mjcf.bodies;
        let index = |n: &str| bodies.iter().position(|b| b.name == n);
        let (hip, ankle) = (
            index("L_Hip").context("no L_Hip")?,
            index("L_Ankle").context("no L_Ankle")?,
        );
        let ours_leg =
            (model.rest_poses[hip].translation - model.rest_poses[ankle].translation).length();
        let scale = ours_leg / Self::leg_length();

        let duration = self.duration();
        let (frames, frame_time) = if self.looping {
            let n = (duration * rate as f64).round().max(1.0) as usize;
            (n + 1, duration / n as f64)
        } else {
            let n = (duration * rate as f64).floor() as usize;
            (n + 1, 1.0 / rate as f64)
        };
        let mut root_position = Vec::with_capacity(frames);
        let mut root_rotation = Vec::with_capacity(frames);
        let mut local_rotation = Vec::with_capacity(frames * model.joints.len());
        for f in 0..frames {
            let t = (f as f64 * frame_time).min(duration);
            let (pos, root, local) = self.pose_at(t);
            let dm_world = Self::world_rotations(root, &local);
            // Our world rotations, body by body (parents first).
            let mut world: Vec<Quat> = Vec::with_capacity(bodies.len());
            for (b, src) in sources.iter().enumerate() {
                let rest_world = model.rest_poses[b].rotation;
                let parent = bodies[b].parent.map(|p| world[p]);
                let w = match *src {
                    Source::Root => root * rest_world,
                    Source::Aligned(j, align) => dm_world[j.index()] * align * rest_world,
                    Source::Share(j, share) => {
                        let l = local[j.index()];
                        let part = Quat::IDENTITY.slerp(l, share);
                        parent.context("a shared joint has a parent")? * bodies[b].quat * part
                    }
                    Source::Rest => parent.context("a body at rest has a parent")? * bodies[b].quat,
                };
                world.push(w.normalize());
            }
            let poses: Vec<Pose> = world.iter().map(|&r| Pose::from_rotation(r)).collect();
            local_rotation.extend(kinematics::local_rotations(model, &poses));
            root_position.push(pos * scale);
            root_rotation.push(world[0]);
        }
        let mut clip = MotionClip {
            name: name.to_string(),
            source: source.to_string(),
            frame_time: frame_time as f32,
            looping: self.looping,
            bodies: bodies.iter().map(|b| b.name.clone()).collect(),
            root_position,
            root_rotation,
            local_rotation,
            pd_targets: None,
            pd_path: None,
        };
        // Closing the loop touches the root's rotation and height, not its ground position.
        clip.close_loop(LOOP_BLEND_SECONDS);
        super::finish_retargeting(model, clip)
    }
}

/// Over how much of its end a looping clip is blended into its first frame
/// ([`MotionClip::close_loop`]).
pub const LOOP_BLEND_SECONDS: f32 = 0.1;

#[cfg(test)]
mod tests {
    use super::DmJoint;

    #[test]
    fn a_joint_index_is_its_place_in_frame_order() {
        for (i, j) in DmJoint::ALL.iter().enumerate() {
            assert_eq!(j.index(), i, "{j:?}");
        }
    }
}
