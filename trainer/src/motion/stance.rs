//! Stance feet that slide: a retargeted clip keeps the source's root path while our legs are
//! not the source's, so a foot that stood still in the source can slide on our humanoid.
//! DeepMimic's kick slid its support foot 43 cm forward over the 0.7 s of the kick: a tracker
//! whose foot grips the ground cannot follow that, and the kicking leg ends up more than 0.5 m
//! from its reference.
//!
//! A foot's anchor is its toe body's origin (the ball of the foot, which stays put when a foot
//! stands flat and when it pivots). A foot stands between two frames when, at both, its toe or
//! the foot body above it is on the ground (lowest point below [`CONTACT_HEIGHT`]) and its
//! anchor moves slower than [`BALL_SPEED`] (a swing that brushes the ground does not stand).
//! [`lock_stance_feet`] moves the root horizontally, frame by frame, by the opposite of the
//! slide of the stillest standing foot, so that a foot standing alone does not slide, two feet
//! sliding alike do not either, and a foot still landing (slow, but moving) does not drag the
//! one it lands beside; the correction is carried through the frames where no foot stands
//! (flights keep their own path), and through those where a body other than a foot touches
//! the ground (a crawl's hands, a roll's back). Heights and joint rotations are unchanged.

use rapier3d::glamx::Vec3;

use super::check::CONTACT_HEIGHT;
use super::clip::MotionClip;
use super::kinematics;
use crate::sim::CharacterModel;

/// A foot on the ground whose anchor moves slower than this (m/s, horizontally) stands.
pub const BALL_SPEED: f32 = 1.5;

/// Per foot (by its toe body), the bodies whose contact makes it touch the ground: the toe and
/// the foot bodies above it.
fn feet(model: &CharacterModel) -> Vec<(usize, Vec<usize>)> {
    let bodies = &model.mjcf.bodies;
    kinematics::toes(model)
        .into_iter()
        .map(|toe| {
            let mut chain = vec![toe];
            let mut b = toe;
            while let Some(p) = bodies[b].parent.filter(|&p| model.is_foot[p]) {
                chain.push(p);
                b = p;
            }
            (toe, chain)
        })
        .collect()
}

/// One frame: each foot's anchor position and whether the foot touches the ground, and
/// whether a body other than a foot touches it (a hand, a knee, the back: a crawl or a roll,
/// where the feet are not what carries the body).
struct Frame {
    feet: Vec<(Vec3, bool)>,
    other_contact: bool,
}

fn anchors(model: &CharacterModel, clip: &MotionClip) -> Vec<Frame> {
    let feet = feet(model);
    (0..clip.num_frames())
        .map(|f| {
            let poses = clip.body_poses(model, f);
            let low = kinematics::lowest_points(model, &poses);
            Frame {
                feet: feet
                    .iter()
                    .map(|(toe, chain)| {
                        let touches = chain.iter().any(|&b| low[b] < CONTACT_HEIGHT);
                        (poses[*toe].translation, touches)
                    })
                    .collect(),
                other_contact: (0..low.len()).any(|b| !model.is_foot[b] && low[b] < CONTACT_HEIGHT),
            }
        })
        .collect()
}

/// The horizontal slide of each standing foot from frame `f - 1` to `f` (`None` for a foot that
/// does not stand then).
fn slides(frames: &[Frame], f: usize, dt: f32) -> Vec<Option<Vec3>> {
    frames[f - 1]
        .feet
        .iter()
        .zip(&frames[f].feet)
        .map(|(&(a, ta), &(b, tb))| {
            let d = Vec3::new(b.x - a.x, b.y - a.y, 0.0);
            (ta && tb && d.length() < BALL_SPEED * dt).then_some(d)
        })
        .collect()
}

/// The horizontal distance each foot slides over each of its stances (m), every stance of
/// every foot in the order they end: 0 for a foot that stands still.
pub fn stance_slides(model: &CharacterModel, clip: &MotionClip) -> Vec<f32> {
    let frames = anchors(model, clip);
    let n = frames.first().map_or(0, |f| f.feet.len());
    let (mut out, mut open) = (Vec::new(), vec![None::<f32>; n]);
    for f in 1..frames.len() {
        for (k, s) in slides(&frames, f, clip.frame_time).into_iter().enumerate() {
            match (s, open[k]) {
                (Some(d), run) => open[k] = Some(run.unwrap_or(0.0) + d.length()),
                (None, Some(run)) => {
                    out.push(run);
                    open[k] = None;
                }
                (None, None) => {}
            }
        }
    }
    out.extend(open.into_iter().flatten());
    out
}

/// Moves `clip`'s root so that its standing feet do not slide (see the module docs); returns
/// the largest horizontal correction of the root (m).
pub fn lock_stance_feet(model: &CharacterModel, clip: &mut MotionClip) -> f32 {
    let frames = anchors(model, clip);
    let mut shift = Vec3::ZERO;
    let mut largest = 0f32;
    for f in 1..frames.len() {
        let stillest = slides(&frames, f, clip.frame_time)
            .into_iter()
            .flatten()
            .min_by(|a, b| a.length().total_cmp(&b.length()));
        let others = frames[f - 1].other_contact || frames[f].other_contact;
        if let Some(d) = stillest.filter(|_| !others) {
            shift -= d;
        }
        clip.root_position[f] += shift;
        largest = largest.max(shift.length());
    }
    largest
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::motion::bundled;

    /// A walk whose root drifts forward at 0.3 m/s slides its stance feet; locking them takes
    /// the drift out again: the slides and the root speed come back to the clip's own.
    #[test]
    fn a_drifting_root_is_brought_back_over_the_standing_feet() {
        let model = CharacterModel::default_humanoid();
        let clip = bundled("walk").unwrap();
        let worst = |c: &MotionClip| stance_slides(&model, c).into_iter().fold(0.0, f32::max);
        let mut drifted = clip.clone();
        for (f, p) in drifted.root_position.iter_mut().enumerate() {
            p.x += 0.3 * f as f32 * clip.frame_time;
        }
        assert!(worst(&drifted) > worst(&clip) + 0.1, "{}", worst(&drifted));
        let moved = lock_stance_feet(&model, &mut drifted);
        assert!(moved > 0.3, "the root moved back {moved} m");
        assert!(
            worst(&drifted) < worst(&clip) + 0.01,
            "{} against {}",
            worst(&drifted),
            worst(&clip)
        );
        let speed = drifted.root_speed();
        assert!(
            (speed - clip.root_speed()).abs() < 0.03 * clip.root_speed(),
            "{speed}"
        );
        // Heights and rotations are the clip's own.
        for (a, b) in drifted.root_position.iter().zip(&clip.root_position) {
            assert!((a.z - b.z).abs() < 1e-6);
        }
        assert_eq!(drifted.local_rotation, clip.local_rotation);
    }
}
