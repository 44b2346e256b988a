//! Kinematic checks of a retargeted clip: ground penetration, feet floating, foot skating and
//! joint ranges.

use std::fmt;

use rapier3d::glamx::Vec3;

use super::clip::MotionClip;
use super::kinematics;
use crate::sim::CharacterModel;

/// A foot counts as on the ground when its lowest point is below this height (m).
pub const CONTACT_HEIGHT: f32 = 0.02;

/// What [`check`] measured of one clip.
#[derive(Clone, Debug, PartialEq)]
pub struct ClipReport {
    /// The clip's name.
    pub name: String,
    /// Number of frames.
    pub frames: usize,
    /// Length (s).
    pub duration: f32,
    /// Mean root speed in the ground plane (m/s).
    pub root_speed: f32,
    /// Depth of the deepest geom point below the ground over the clip (m, 0 when none).
    pub penetration: f32,
    /// Median over frames of the lowest point of either foot (m): how high the feet float.
    pub foot_float: f32,
    /// Median horizontal speed of the touching point of a foot body while it is on the ground
    /// (m/s): skating. (The median, because a swing foot that skims the ground also counts as
    /// touching it for a frame or two.)
    pub skating: f32,
    /// Share of foot-frames on the ground.
    pub contact_share: f32,
    /// The largest excess of a joint angle over its range (rad), and the body it moves.
    pub range_excess: (f32, String),
    /// The longest span with no foot on the ground (s) and the lowest foot point's highest
    /// height in it (m). A flight of `T` seconds rises `g T^2 / 8` (0.20 m for 0.4 s): a long
    /// span that stays far lower is a reference that floats (a retargeting artefact), not a
    /// jump.
    pub airborne: (f32, f32),
    /// The deepest overlap of two bodies that collide in the simulator (m), the two bodies,
    /// and the share of frames where some pair overlaps by more than [`SELF_OVERLAP`].
    pub self_penetration: (f32, String, f32),
    /// The largest change of one hinge angle between two frames (rad), and the body it moves:
    /// a jump here is a reference action that jumps (a hinge chart flipping, or a retargeting
    /// step), not a fast motion, unless the clip is very fast.
    pub angle_step: (f32, String),
    /// The furthest a standing foot slides over one stance (m; [`super::stance`]): a tracker
    /// whose feet grip the ground cannot follow a reference whose support foot slides.
    pub stance_slide: f32,
}

/// Two bodies that overlap by more than this (m) in a frame count as interpenetrating there.
pub const SELF_OVERLAP: f32 = 0.01;

/// The longest run of frames whose lowest foot point is above [`CONTACT_HEIGHT`]: its
/// length (s) and the highest of those points in it (m).
fn longest_airborne(lowest_foot: &[f32], frame_time: f32) -> (f32, f32) {
    let (mut best, mut run) = ((0usize, 0f32), (0usize, 0f32));
    for &z in lowest_foot {
        run = if z > CONTACT_HEIGHT {
            (run.0 + 1, run.1.max(z))
        } else {
            (0, 0.0)
        };
        if run.0 > best.0 {
            best = run;
        }
    }
    (best.0 as f32 * frame_time, best.1)
}

/// Measures `clip` on `model` (the clip must have been made for that skeleton).
pub fn check(model: &CharacterModel, clip: &MotionClip) -> ClipReport {
    let feet: Vec<usize> = (0..model.num_bodies())
        .filter(|&b| model.is_foot[b])
        .collect();
    let mut penetration = 0f32;
    let mut lowest_foot = Vec::with_capacity(clip.num_frames());
    let (mut contact_speeds, mut foot_frames) = (Vec::new(), 0usize);
    let mut worst = (0f32, String::new());
    let (mut overlap, mut overlap_frames) = ((0f32, 0, 0), 0usize);
    let mut angle_step = (0f32, String::new());
    let mut previous: Option<Vec<f32>> = None;
    for f in 0..clip.num_frames() {
        let poses = clip.body_poses(model, f);
        let here = kinematics::self_penetration(model, &poses);
        overlap_frames += usize::from(here.0 > SELF_OVERLAP);
        if here.0 > overlap.0 {
            overlap = here;
        }
        let low = kinematics::lowest_points(model, &poses);
        penetration = penetration.max(-low.iter().copied().fold(f32::INFINITY, f32::min));
        lowest_foot.push(feet.iter().map(|&b| low[b]).fold(f32::INFINITY, f32::min));
        let contacts = clip.lowest_point_velocities(model, f);
        for &b in &feet {
            foot_frames += 1;
            if let Some((_, v)) = contacts[b].filter(|(p, _)| p.z < CONTACT_HEIGHT) {
                contact_speeds.push(Vec3::new(v.x, v.y, 0.0).length());
            }
        }
        let angles = kinematics::joint_angles(model, clip.local(f));
        if let Some(p) = &previous {
            for (i, (a, b)) in angles.iter().zip(p).enumerate() {
                if (a - b).abs() > angle_step.0 {
                    let body = &model.mjcf.bodies[model.joints[i / 3].child].name;
                    angle_step = ((a - b).abs(), body.clone());
                }
            }
        }
        let excess = kinematics::range_excess(model, &angles);
        previous = Some(angles);
        for (i, e) in excess.iter().enumerate() {
            if *e > worst.0 {
                worst = (
                    *e,
                    model.mjcf.bodies[model.joints[i / 3].child].name.clone(),
                );
            }
        }
    }

    let airborne = longest_airborne(&lowest_foot, clip.frame_time);
    let body = |b: usize| model.mjcf.bodies[b].name.as_str();
    ClipReport {
        airborne,
        angle_step,
        stance_slide: super::stance::stance_slides(model, clip)
            .into_iter()
            .fold(0.0, f32::max),
        self_penetration: (
            overlap.0,
            if overlap.0 > 0.0 {
                format!("{}-{}", body(overlap.1), body(overlap.2))
            } else {
                String::new()
            },
            overlap_frames as f32 / clip.num_frames().max(1) as f32,
        ),
        name: clip.name.clone(),
        frames: clip.num_frames(),
        duration: clip.duration(),
        root_speed: clip.root_speed(),
        penetration: penetration.max(0.0),
        foot_float: median(&mut lowest_foot),
        contact_share: contact_speeds.len() as f32 / foot_frames.max(1) as f32,
        skating: median(&mut contact_speeds),
        range_excess: worst,
    }
}

/// The median of `v` (0 when empty).
fn median(v: &mut [f32]) -> f32 {
    if v.is_empty() {
        return 0.0;
    }
    v.sort_by(f32::total_cmp);
    v[v.len() / 2]
}

impl ClipReport {
    /// The header of [`fmt::Display`]'s table rows.
    pub const HEADER: &'static str = "| clip | frames | s | root m/s | penetration cm | foot float cm (median) | skating m/s (median) | feet on ground | worst range excess | longest airborne s (highest foot cm; a flight that long rises cm) | self-overlap cm (bodies; frames over 1 cm) | largest hinge step between frames, rad (body) | largest stance slide cm |\n|---|---|---|---|---|---|---|---|---|---|---|---|---|";
}

impl fmt::Display for ClipReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let range = if self.range_excess.0 > 0.0 {
            format!("{:.2} rad ({})", self.range_excess.0, self.range_excess.1)
        } else {
            "none".to_string()
        };
        write!(
            f,
            "| {} | {} | {:.2} | {:.2} | {:.1} | {:.1} | {:.2} | {:.0}% | {} | {:.2} ({:.1}; {:.1}) | {:.1} ({}; {:.0}%) | {:.2} ({}) | {:.1} |",
            self.name,
            self.frames,
            self.duration,
            self.root_speed,
            100.0 * self.penetration,
            100.0 * self.foot_float,
            self.skating,
            100.0 * self.contact_share,
            range,
            self.airborne.0,
            100.0 * self.airborne.1,
            100.0 * 9.81 * self.airborne.0 * self.airborne.0 / 8.0,
            100.0 * self.self_penetration.0,
            self.self_penetration.1,
            100.0 * self.self_penetration.2,
            self.angle_step.0,
            self.angle_step.1,
            100.0 * self.stance_slide,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The longest airborne span counts consecutive frames above the contact height and keeps
    /// that span's highest point, not another span's.
    #[test]
    fn the_longest_airborne_span_and_its_height() {
        let z = [0.0, 0.05, 0.30, 0.0, 0.03, 0.04, 0.05, 0.04, 0.0];
        let (t, h) = longest_airborne(&z, 0.1);
        assert!((t - 0.4).abs() < 1e-6 && (h - 0.05).abs() < 1e-6, "{t} {h}");
        assert_eq!(longest_airborne(&[0.0, 0.01], 0.1), (0.0, 0.0));
    }

    /// The rest pose overlaps nowhere by more than the check's tolerance; a hand pushed into the
    /// chest is found, with its depth and the two bodies.
    #[test]
    fn self_penetration_finds_a_hand_inside_the_chest() {
        use crate::sim::character::BodyRole;
        let model = CharacterModel::default_humanoid();
        let rest = kinematics::body_poses(
            &model,
            rapier3d::prelude::Pose::from_translation(Vec3::new(0.0, 0.0, 0.9)),
            &vec![rapier3d::glamx::Quat::IDENTITY; model.joints.len()],
        );
        let (depth, _, _) = kinematics::self_penetration(&model, &rest);
        assert!(depth < SELF_OVERLAP, "rest pose overlaps by {depth} m");
        let (hand, chest) = (
            model.body_of(BodyRole::RightHand),
            model.mjcf.body_index("Chest").unwrap(),
        );
        let mut poses = rest.clone();
        poses[hand].translation = rest[chest].translation;
        let (depth, a, b) = kinematics::self_penetration(&model, &poses);
        assert!(depth > 0.05, "hand in the chest overlaps by {depth} m");
        let pair = [a, b];
        assert!(pair.contains(&hand), "pair {pair:?}, hand {hand}");
    }
}
