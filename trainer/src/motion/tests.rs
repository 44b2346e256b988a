//! Motion clips: the file format, the DeepMimic importer on synthetic clips, and the bundled
//! clips' kinematic checks.

use std::path::PathBuf;

use rapier3d::glamx::{Quat, Vec3};

use super::check::check;
use super::deepmimic::{DeepMimicClip, FRAME_SIZE};
use super::{bundled, MotionClip};
use crate::sim::CharacterModel;

/// A DeepMimic frame: the root at `height` moved `x` forward, every rotation at rest, the right
/// knee bent by `knee` (rad).
fn dm_frame(dt: f64, x: f64, height: f64, knee: f64) -> Vec<f64> {
    let mut f = vec![0.0; FRAME_SIZE];
    f[0] = dt;
    f[1] = x;
    f[2] = height;
    // Unit quaternions (w first) at rest, for the root and every spherical joint.
    for k in [4, 8, 12, 16, 21, 25, 30, 35, 39] {
        f[k] = 1.0;
    }
    f[20] = knee;
    f
}

fn dm_text(looping: bool, frames: &[Vec<f64>]) -> String {
    serde_json::json!({ "Loop": if looping { "wrap" } else { "none" }, "Frames": frames })
        .to_string()
}

fn body(model: &CharacterModel, name: &str) -> usize {
    model.mjcf.body_index(name).unwrap()
}

#[test]
fn a_rest_clip_retargets_to_a_standing_pose_with_the_arms_down() {
    let model = CharacterModel::default_humanoid();
    // The pose glides at 2 m/s, fast enough that its feet on the ground are not standing ones
    // (`stance::BALL_SPEED`): the root path is the source's, scaled.
    let frames: Vec<Vec<f64>> = (0..5)
        .map(|i| dm_frame(0.1, 0.2 * i as f64, 0.9, 0.0))
        .collect();
    let dm = DeepMimicClip::parse(&dm_text(false, &frames)).unwrap();
    let clip = dm.retarget(&model, "rest", "test", 30.0).unwrap();
    assert_eq!(clip.num_frames(), 13, "0.4 s at 30 Hz, both ends included");
    let poses = clip.body_poses(&model, 0);
    // The soles rest on the ground and the pelvis stands at the model's own rest height.
    let report = check(&model, &clip);
    assert!(report.penetration < 1e-4, "{report:?}");
    assert!(report.foot_float.abs() < 1e-3, "{report:?}");
    let pelvis = poses[0].translation;
    assert!(
        (pelvis.z - model.rest_poses[0].translation.z).abs() < 0.01,
        "{pelvis:?}"
    );
    // DeepMimic's arms hang down: each hand ends up well below its shoulder, beside the body.
    for side in ["L", "R"] {
        let s = poses[body(&model, &format!("{side}_Shoulder"))].translation;
        let h = poses[body(&model, &format!("{side}_Hand"))].translation;
        assert!(s.z - h.z > 0.4, "{side}: shoulder {s:?}, hand {h:?}");
        assert!((s.x - h.x).abs() < 0.05 && (s.y - h.y).abs() < 0.05);
    }
    // The root path (2 m/s) is scaled by the leg-length ratio (ours 0.74 m, DeepMimic's 0.83 m).
    let speed = clip.root_speed();
    assert!((speed - 2.0 * 0.74 / 0.8314).abs() < 0.02, "{speed}");
}

#[test]
fn a_bent_knee_bends_our_knee_backwards() {
    let model = CharacterModel::default_humanoid();
    // DeepMimic's knee angles are negative when the shank swings back.
    let frames: Vec<Vec<f64>> = (0..3).map(|_| dm_frame(0.1, 0.0, 0.9, -1.0)).collect();
    let clip = DeepMimicClip::parse(&dm_text(false, &frames))
        .unwrap()
        .retarget(&model, "knee", "test", 30.0)
        .unwrap();
    let poses = clip.body_poses(&model, 0);
    let knee = poses[body(&model, "R_Knee")].translation;
    let ankle = poses[body(&model, "R_Ankle")].translation;
    assert!(
        ankle.x < knee.x - 0.2,
        "the shank points back: knee {knee:?}, ankle {ankle:?}"
    );
    let left = poses[body(&model, "L_Ankle")].translation;
    assert!((left.x - poses[body(&model, "L_Knee")].translation.x).abs() < 1e-3);
}

#[test]
fn a_looping_clip_continues_across_its_seam() {
    let model = CharacterModel::default_humanoid();
    // One second walking 1 m forward at rest pose: the last frame is the next cycle's first.
    let frames: Vec<Vec<f64>> = (0..11)
        .map(|i| dm_frame(0.1, 0.1 * i as f64, 0.9, 0.0))
        .collect();
    let clip = DeepMimicClip::parse(&dm_text(true, &frames))
        .unwrap()
        .retarget(&model, "loop", "test", 30.0)
        .unwrap();
    assert_eq!(clip.num_frames(), 31);
    let offset = clip.cycle_offset();
    assert!((offset.translation.x - clip.root_position[30].x).abs() < 1e-5);
    // The velocity at the seam is the one in the middle of the clip.
    let v0 = clip.body_states(&model, 0)[0].linear_velocity;
    let v15 = clip.body_states(&model, 15)[0].linear_velocity;
    for k in 0..3 {
        assert!((v0[k] - v15[k]).abs() < 1e-3, "{v0:?} vs {v15:?}");
    }
}

#[test]
fn bad_deepmimic_files_name_the_problem() {
    let short = {
        let mut f = dm_frame(0.1, 0.0, 0.9, 0.0);
        f.pop();
        f
    };
    let e = DeepMimicClip::parse(&dm_text(false, &[dm_frame(0.1, 0.0, 0.9, 0.0), short]))
        .unwrap_err()
        .to_string();
    assert!(e.contains("frame 1 has 43 values"), "{e}");
    let e = DeepMimicClip::parse(r#"{"Loop": "bounce", "Frames": []}"#)
        .unwrap_err()
        .to_string();
    assert!(e.contains("bounce"), "{e}");
    // JSON has no NaN; a number too large for f64 is refused by the parser.
    let text = dm_text(
        false,
        &[dm_frame(0.1, 0.0, 0.9, 0.0), dm_frame(0.1, 0.0, 0.9, 0.0)],
    )
    .replacen("0.9", "1e999", 1);
    assert!(DeepMimicClip::parse(&text).is_err());
}

#[test]
fn motion_files_round_trip_and_bad_ones_are_refused() {
    let model = CharacterModel::default_humanoid();
    let frames: Vec<Vec<f64>> = (0..4)
        .map(|i| dm_frame(0.1, 0.1 * i as f64, 0.9, -0.3))
        .collect();
    let clip = DeepMimicClip::parse(&dm_text(true, &frames))
        .unwrap()
        .retarget(&model, "rt", "synthetic", 30.0)
        .unwrap();
    let dir = tempfile_dir();
    let path = dir.join("rt.motion.safetensors");
    clip.save(&path).unwrap();
    assert_eq!(MotionClip::load(&path).unwrap(), clip);

    let mut bad = clip.clone();
    bad.local_rotation[3] = Quat::from_xyzw(0.0, 0.0, 0.0, 2.0);
    let e = bad.to_bytes().unwrap_err().to_string();
    assert!(e.contains("not a unit quaternion"), "{e}");
    let mut other = clip.clone();
    other.bodies[5] = "Knee".into();
    let e = other.validate(Some(&model)).unwrap_err().to_string();
    assert!(e.contains("first difference at body 5"), "{e}");
    let e = MotionClip::from_bytes(b"not a file")
        .unwrap_err()
        .to_string();
    assert!(e.contains("not a safetensors file"), "{e}");
    std::fs::remove_dir_all(dir).unwrap();
}

fn tempfile_dir() -> PathBuf {
    let dir = std::env::temp_dir().join(format!("tasktokens-motion-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// The bundled clips (`trainer/assets/motions`, imported from DeepMimic's): each loads for the
/// default humanoid, stays out of the ground, and the locomotion clips keep their speeds and
/// planted feet.
#[test]
fn the_bundled_clips_pass_their_kinematic_checks() {
    let model = CharacterModel::default_humanoid();
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("assets/motions");
    let mut names = Vec::new();
    for entry in std::fs::read_dir(&dir).unwrap() {
        let path = entry.unwrap().path();
        if !path.to_string_lossy().ends_with(".motion.safetensors") {
            continue;
        }
        let clip = MotionClip::load(&path).unwrap();
        clip.validate(Some(&model)).unwrap();
        let r = check(&model, &clip);
        assert!(r.penetration < 0.03, "{r:?}");
        match clip.name.as_str() {
            "walk" => {
                assert!((0.8..0.95).contains(&r.root_speed), "{r:?}");
                assert!(r.skating < 0.1 && r.foot_float.abs() < 0.01, "{r:?}");
                assert!(r.contact_share > 0.6, "{r:?}");
            }
            "run" => assert!(r.root_speed > 3.0, "{r:?}"),
            _ => {}
        }
        // No lift jolts the whole body between two frames of the clips that stay on their
        // feet (the run once jumped 5.9 cm between frames; the source's largest step is 3.5 cm).
        if ["walk", "run", "kick", "punch"].contains(&clip.name.as_str())
            || clip.name.starts_with("turn_")
        {
            let jump = (1..clip.num_frames())
                .map(|f| (clip.root_position[f].z - clip.root_position[f - 1].z).abs())
                .fold(0.0, f32::max);
            assert!(jump < 0.04, "{}: root height jumps {jump} m", clip.name);
        }
        // No hinge angle jumps between frames of the clips that stay on their feet: a knee
        // bent past 90 degrees once read as half turns about its other two axes, the angles
        // jumping by pi (kick, punch, jump, every stride of the run).
        if ["walk", "run", "punch", "jump"].contains(&clip.name.as_str())
            || clip.name.starts_with("turn_")
        {
            assert!(r.angle_step.0 < 1.2, "{}: {:?}", clip.name, r.angle_step);
        }
        // The support foot stands still: the kick's slid 35 cm over the kick, the walk's
        // stances up to 6.6 cm, before the importer locked the standing feet.
        match clip.name.as_str() {
            "kick" => assert!(r.stance_slide < 0.05, "kick slides {}", r.stance_slide),
            "walk" => assert!(r.stance_slide < 0.06, "walk slides {}", r.stance_slide),
            _ => {}
        }
        // A loop closes: its last frame is its first frame's pose, continued by the cycle.
        if clip.looping {
            let last = clip.num_frames() - 1;
            let seam = clip
                .local(0)
                .iter()
                .zip(clip.local(last))
                .map(|(a, b)| a.angle_between(*b))
                .fold(0.0, f32::max);
            assert!(
                seam < 1e-3,
                "{}: the loop's seam turns a joint {seam} rad",
                clip.name
            );
            let (first, end) = (
                clip.root(0),
                clip.cycle_offset().inverse() * clip.root(last),
            );
            assert!(
                (first.translation - end.translation).length() < 1e-4,
                "{}",
                clip.name
            );
            assert!(
                first.rotation.angle_between(end.rotation) < 1e-3,
                "{}",
                clip.name
            );
        }
        names.push(clip.name);
    }
    names.sort();
    for expected in [
        "jump",
        "kick",
        "punch",
        "run",
        "turn_left0",
        "turn_right0",
        "walk",
    ] {
        assert!(
            names.iter().any(|n| n == expected),
            "{expected} missing: {names:?}"
        );
    }
}

#[test]
fn sampling_interpolates_frames_and_continues_a_loop_by_its_cycle_offset() {
    let walk = super::bundled("walk").unwrap();
    let d = walk.duration();
    // (The last frame of a looping clip is sampled as the next cycle's first one.)
    for f in [0, 7, walk.num_frames() - 2] {
        let (root, local) = walk.sample(f as f32 * walk.frame_time);
        assert!(
            (root.translation - walk.root_position[f]).length() < 1e-4,
            "frame {f}"
        );
        assert!(local[3].angle_between(walk.local(f)[3]) < 1e-3, "frame {f}");
    }
    // Halfway between two frames: halfway between their root positions.
    let (mid, _) = walk.sample(2.5 * walk.frame_time);
    let half = 0.5 * (walk.root_position[2] + walk.root_position[3]);
    assert!((mid.translation - half).length() < 1e-4);
    // The second cycle is the first moved by the cycle offset, forwards and backwards.
    let (a, la) = walk.sample(0.3);
    let (b, lb) = walk.sample(0.3 + d);
    let (c, _) = walk.sample(0.3 - d);
    let moved = walk.cycle_offset() * a;
    assert!((moved.translation - b.translation).length() < 1e-4);
    assert!(moved.rotation.angle_between(b.rotation) < 1e-4);
    assert!(((walk.cycle_offset().inverse() * a).translation - c.translation).length() < 1e-4);
    assert!(la.iter().zip(&lb).all(|(x, y)| x.angle_between(*y) < 1e-3));
    // A clip that does not loop holds its ends.
    let kick = super::bundled("kick").unwrap();
    let (end, _) = kick.sample(kick.duration() + 5.0);
    assert!((end.translation - *kick.root_position.last().unwrap()).length() < 1e-5);
    let e = super::bundled("moonwalk").unwrap_err().to_string();
    assert!(e.contains("moonwalk") && e.contains("walk"), "{e}");
}

/// A clip written as BVH by our exporter and imported again lands where it started: the BVH
/// importer's axes, rest alignment, scale and ground handling agree with the writer's.
#[test]
fn a_clip_survives_a_round_trip_through_bvh() {
    let model = CharacterModel::default_humanoid();
    let walk = super::bundled("walk").unwrap();
    let rec = super::command::recording(&model, &walk).unwrap();
    let text = crate::export::to_bvh_string(&rec).unwrap();
    let bvh = crate::export::Bvh::parse(&text).unwrap();
    let back = super::bvh_import::retarget(&model, &bvh, "walk", "round trip", 30.0).unwrap();
    assert!((back.frame_time - walk.frame_time).abs() < 0.002);
    let frames = back.num_frames().min(walk.num_frames() - 1);
    let mut worst = 0f32;
    for f in 0..frames {
        let (a, b) = (walk.body_poses(&model, f), back.body_poses(&model, f));
        for (p, q) in a.iter().zip(&b) {
            worst = worst.max((p.translation - q.translation).length());
        }
    }
    assert!(worst < 0.02, "a body moved {worst} m in the round trip");
}

#[test]
fn a_bvh_without_known_joint_names_is_refused_by_name() {
    let model = CharacterModel::default_humanoid();
    let text = "HIERARCHY\nROOT Base\n{\n\tOFFSET 0 0 0\n\tCHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation\n\tEnd Site\n\t{\n\t\tOFFSET 0 1 0\n\t}\n}\nMOTION\nFrames: 2\nFrame Time: 0.033333\n0 90 0 0 0 0\n0 90 0 0 0 0\n";
    let bvh = crate::export::Bvh::parse(text).unwrap();
    let e = super::bvh_import::retarget(&model, &bvh, "x", "x", 30.0)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("neither SMPL nor CMU") && e.contains("Base"),
        "{e}"
    );
}

/// A CMU-style BVH skeleton (Y up, facing +Z, left +X, arms out in a T-pose, centimetre-ish
/// units, the hip joints one level down): at rest it retargets to our rest pose, and a root
/// moving along +Z walks our character forward (+x).
#[test]
fn a_cmu_style_t_pose_retargets_to_our_rest_pose_facing_forward() {
    let model = CharacterModel::default_humanoid();
    // (name, parent index, offset)
    let joints: [(&str, Option<usize>, [f64; 3]); 20] = [
        ("Hips", None, [0.0, 0.0, 0.0]),
        ("LHipJoint", Some(0), [0.0, 0.0, 0.0]),
        ("LeftUpLeg", Some(1), [9.0, -8.0, 0.0]),
        ("LeftLeg", Some(2), [0.0, -37.0, 0.0]),
        ("LeftFoot", Some(3), [0.0, -37.0, 0.0]),
        ("LeftToeBase", Some(4), [0.0, -4.5, 14.0]),
        ("RHipJoint", Some(0), [0.0, 0.0, 0.0]),
        ("RightUpLeg", Some(6), [-9.0, -8.0, 0.0]),
        ("RightLeg", Some(7), [0.0, -37.0, 0.0]),
        ("RightFoot", Some(8), [0.0, -37.0, 0.0]),
        ("RightToeBase", Some(9), [0.0, -4.5, 14.0]),
        ("LowerBack", Some(0), [0.0, 10.0, 0.0]),
        ("Spine", Some(11), [0.0, 12.0, 0.0]),
        ("Spine1", Some(12), [0.0, 12.0, 0.0]),
        ("Neck", Some(13), [0.0, 20.0, 0.0]),
        ("Head", Some(14), [0.0, 8.0, 0.0]),
        ("LeftShoulder", Some(13), [8.0, 12.0, 0.0]),
        ("LeftArm", Some(16), [14.0, 0.0, 0.0]),
        ("LeftForeArm", Some(17), [27.0, 0.0, 0.0]),
        ("LeftHand", Some(18), [25.0, 0.0, 0.0]),
    ];
    // Mirror the left arm for the right one.
    let mut all: Vec<(String, Option<usize>, [f64; 3])> = joints
        .iter()
        .map(|(n, p, o)| (n.to_string(), *p, *o))
        .collect();
    for (n, p, o) in &joints[16..] {
        let parent = if *n == "LeftShoulder" {
            13
        } else {
            all.len() - 1
        };
        let _ = p;
        all.push((
            n.replace("Left", "Right"),
            Some(parent),
            [-o[0], o[1], o[2]],
        ));
    }
    // The hierarchy text, depth-first (parents before children, as listed).
    fn write(all: &[(String, Option<usize>, [f64; 3])], i: usize, out: &mut String) {
        let (n, p, o) = &all[i];
        let kind = if p.is_none() { "ROOT" } else { "JOINT" };
        out.push_str(&format!(
            "{kind} {n}\n{{\nOFFSET {} {} {}\n",
            o[0], o[1], o[2]
        ));
        if p.is_none() {
            out.push_str(
                "CHANNELS 6 Xposition Yposition Zposition Zrotation Yrotation Xrotation\n",
            );
        } else {
            out.push_str("CHANNELS 3 Zrotation Yrotation Xrotation\n");
        }
        let children: Vec<usize> = (0..all.len()).filter(|&c| all[c].1 == Some(i)).collect();
        if children.is_empty() {
            out.push_str("End Site\n{\nOFFSET 0 1 0\n}\n");
        }
        for c in children {
            write(all, c, out);
        }
        out.push_str("}\n");
    }
    let mut text = String::from("HIERARCHY\n");
    write(&all, 0, &mut text);
    let channels = 6 + 3 * (all.len() - 1);
    text.push_str("MOTION\nFrames: 11\nFrame Time: 0.1\n");
    for f in 0..11 {
        let mut values = vec!["0".to_string(); channels];
        values[1] = "90".into();
        // 2 m/s: gliding feet that fast are not standing ones (`stance::BALL_SPEED`).
        values[2] = format!("{}", 20 * f);
        text.push_str(&values.join(" "));
        text.push('\n');
    }
    let bvh = crate::export::Bvh::parse(&text).unwrap();
    let clip = super::bvh_import::retarget(&model, &bvh, "t", "synthetic", 30.0).unwrap();
    for (j, q) in clip.local(0).iter().enumerate() {
        assert!(q.angle_between(Quat::IDENTITY) < 1e-3, "joint {j}: {q:?}");
    }
    let (start, end) = (clip.root_position[0], *clip.root_position.last().unwrap());
    assert!(
        end.x - start.x > 0.5 && (end.y - start.y).abs() < 1e-4,
        "{start:?} -> {end:?}"
    );
    assert!(clip.root_rotation[0].angle_between(Quat::IDENTITY) < 1e-3);
}

/// Mirroring reflects every body's path through the clip's sagittal plane and swaps the sides;
/// mirroring twice gives the clip back.
#[test]
fn a_mirrored_clip_is_the_reflection_of_the_original() {
    let model = CharacterModel::default_humanoid();
    let kick = super::bundled("kick").unwrap();
    let m = kick.mirrored().unwrap();
    m.validate(Some(&model)).unwrap();
    let twin = |n: &str| {
        n.strip_prefix("L_")
            .map(|r| format!("R_{r}"))
            .or_else(|| n.strip_prefix("R_").map(|l| format!("L_{l}")))
            .unwrap_or_else(|| n.to_string())
    };
    for f in [0, 20, kick.num_frames() - 1] {
        let (a, b) = (kick.body_poses(&model, f), m.body_poses(&model, f));
        for (i, name) in kick.bodies.iter().enumerate() {
            let t = body(&model, &twin(name));
            let p = a[i].translation;
            let q = b[t].translation;
            assert!(
                (Vec3::new(p.x, -p.y, p.z) - q).length() < 2e-3,
                "frame {f}, {name}: {p:?} mirrored is not {q:?}"
            );
        }
    }
    let back = m.mirrored().unwrap();
    for (a, b) in back.local_rotation.iter().zip(&kick.local_rotation) {
        assert!(
            (*a - *b).length() < 1e-5 || (*a + *b).length() < 1e-5,
            "{a:?} vs {b:?}"
        );
    }
}

/// The lift envelope raises every frame at least by its depth, fades out over the ramp, and for
/// a looping clip wraps around the seam so that the last frame and the first agree.
#[test]
fn ground_lifts_cover_every_depth_and_fade_out_around_the_seam() {
    use super::ground::smooth_lifts;
    let mut depth = vec![0.0f32; 12];
    depth[4] = 0.04;
    let lifts = smooth_lifts(&depth, 3, false);
    assert!(lifts.iter().zip(&depth).all(|(l, d)| l >= d), "{lifts:?}");
    assert_eq!(lifts[4], 0.04);
    assert!(lifts[3] > 0.0 && lifts[3] < 0.04 && lifts[5] == lifts[3]);
    assert_eq!((lifts[0], lifts[8]), (0.0, 0.0), "{lifts:?}");
    let steps = lifts.windows(2).map(|w| (w[1] - w[0]).abs());
    assert!(steps.fold(0.0, f32::max) < 0.02, "{lifts:?}");
    // Looping: a depth at the last frame is the first frame's too, and spreads into both ends.
    let mut depth = vec![0.0f32; 12];
    depth[11] = 0.04;
    let lifts = smooth_lifts(&depth, 3, true);
    assert_eq!((lifts[0], lifts[11]), (0.04, 0.04), "{lifts:?}");
    assert!(
        lifts[1] > 0.0 && lifts[10] > 0.0 && lifts[1] == lifts[10],
        "{lifts:?}"
    );
    assert_eq!(lifts[5], 0.0);
    // Without looping, the last frame's depth stays at the end.
    let lifts = smooth_lifts(&depth, 3, false);
    assert_eq!((lifts[0], lifts[11]), (0.0, 0.04), "{lifts:?}");
}

/// The generated standing clip: still, on the ground with both feet, the hands below the
/// shoulders and beside the hips, within the joint ranges.
#[test]
fn the_standing_clip_stands_on_both_feet_with_lowered_arms() {
    let model = CharacterModel::default_humanoid();
    let clip = super::bundled("stand").unwrap();
    clip.validate(Some(&model)).unwrap();
    let r = check(&model, &clip);
    assert!(r.penetration < 0.005 && r.foot_float.abs() < 0.005, "{r:?}");
    assert!(r.root_speed < 1e-6 && r.range_excess.0 < 1e-3, "{r:?}");
    let poses = clip.body_poses(&model, 0);
    let z = |name: &str| {
        let b = model
            .mjcf
            .bodies
            .iter()
            .position(|x| x.name == name)
            .unwrap();
        poses[b].translation
    };
    for side in ["L", "R"] {
        let (hand, shoulder) = (z(&format!("{side}_Hand")), z(&format!("{side}_Shoulder")));
        assert!(
            hand.z < shoulder.z - 0.4,
            "{side} hand at {hand}, shoulder at {shoulder}"
        );
        let pelvis = z("Pelvis");
        let sideways = Vec3::new(hand.x - pelvis.x, hand.y - pelvis.y, 0.0).length();
        assert!(
            sideways < 0.35,
            "{side} hand {sideways} m from the pelvis axis"
        );
    }
    assert!((0.85..1.0).contains(&z("Pelvis").z), "{}", z("Pelvis"));
}

/// A clip measured as a recording is its own reference: its poses are in the library (distance
/// about 0), its skating agrees with `motion check`'s, and against a library of another clip
/// its poses are far; one joint turned by 90 degrees in every frame moves the distance by about
/// 90 degrees over the 24 features.
#[test]
fn motion_quality_of_a_clip_against_libraries() {
    use super::quality::{measure, PoseLibrary};
    let model = CharacterModel::default_humanoid();
    let walk = super::bundled("walk").unwrap();
    let own = PoseLibrary::from_clips(&model, std::slice::from_ref(&walk)).unwrap();
    assert_eq!(
        own.len(),
        2 * walk.num_frames(),
        "the clip and its mirror image"
    );
    let rec = super::command::recording(&model, &walk).unwrap();
    let q = &measure(&model, &own, &rec).unwrap()[0];
    assert_eq!(q.frames, walk.num_frames());
    assert!(q.pose_distance < 0.05, "{q:?}");
    let report = check(&model, &walk);
    assert!(
        (q.skating - report.skating).abs() < 0.05,
        "{q:?} vs {report}"
    );
    let run = PoseLibrary::from_clips(&model, &[super::bundled("run").unwrap()]).unwrap();
    let far = &measure(&model, &run, &rec).unwrap()[0];
    assert!(far.pose_distance > q.pose_distance + 2.0, "{far:?}");

    let mut bent = walk.clone();
    let elbow = body(&model, "R_Elbow") - 1;
    let turn = Quat::from_rotation_z(std::f32::consts::FRAC_PI_2);
    for f in 0..bent.num_frames() {
        let k = f * bent.num_joints() + elbow;
        bent.local_rotation[k] = (bent.local_rotation[k] * turn).normalize();
    }
    let bent_rec = super::command::recording(&model, &bent).unwrap();
    let b = &measure(&model, &own, &bent_rec).unwrap()[0];
    assert!(
        b.pose_distance > 2.0 && b.pose_distance <= 90.0 / 24.0 + 0.05,
        "{b:?}"
    );
}

/// Skating and jerk from positions: the standing pose slid at 1 m/s skates at 1 m/s with no
/// jerk; moved along a cubic, its jerk is the cubic's third derivative.
#[test]
fn skating_and_jerk_of_a_sliding_stand() {
    use super::quality::{measure, PoseLibrary};
    use crate::export::Recording;
    use tasktokens_runtime::observation::BodyState;
    let model = CharacterModel::default_humanoid();
    let stand = super::bundled("stand").unwrap();
    let poses = stand.body_poses(&model, 0);
    let library = PoseLibrary::from_clips(&model, std::slice::from_ref(&stand)).unwrap();
    let dt = 1.0 / 30.0;
    let record = |x: &dyn Fn(f32) -> f32, label: &str, rec: &mut Recording| {
        for f in 0..30 {
            let shift = Vec3::new(x(f as f32 * dt), 0.0, 0.0);
            let states: Vec<BodyState> = poses
                .iter()
                .map(|p| BodyState {
                    position: (p.translation + shift).to_array(),
                    rotation: p.rotation.to_array(),
                    linear_velocity: [0.0; 3],
                    angular_velocity: [0.0; 3],
                })
                .collect();
            rec.push_states(&states, Some(label), &[]).unwrap();
        }
    };
    let mut rec = Recording::new(&model, dt as f64);
    record(&|t| t, "slide", &mut rec);
    record(&|t| 10.0 + 2.0 * t * t * t, "cubic", &mut rec);
    let rows = measure(&model, &library, &rec).unwrap();
    let labels: Vec<&str> = rows.iter().map(|q| q.label.as_str()).collect();
    assert_eq!(labels, ["all", "slide", "cubic"]);
    let (slide, cubic) = (&rows[1], &rows[2]);
    assert!(slide.pose_distance < 0.05, "{slide:?}");
    assert!((slide.skating - 1.0).abs() < 1e-3, "{slide:?}");
    assert!(slide.jerk.abs() < 1e-2, "{slide:?}");
    assert!((cubic.jerk - 12.0).abs() < 0.05, "{cubic:?}");
    assert!(
        (slide.pelvis_height - poses[0].translation.z).abs() < 1e-5,
        "{slide:?}"
    );
}

/// A standing clip raised 5 cm for 0.5 s floats (a flight that long would rise 31 cm) and is
/// lowered back onto the ground; the same clip raised on a ballistic arc of that length (a
/// jump) keeps its flight.
#[test]
fn a_floating_stance_is_lowered_and_a_flight_is_kept() {
    use super::ground::settle_on_ground;
    use super::kinematics::lowest_points;
    let model = CharacterModel::default_humanoid();
    let stand = super::standing::standing_clip(&model);
    let lowest = |clip: &MotionClip, f: usize| {
        lowest_points(&model, &clip.body_poses(&model, f))
            .into_iter()
            .fold(f32::INFINITY, f32::min)
    };
    let (a, b) = (10usize, 25usize); // 0.5 s at 30 frames per second
    for flight in [false, true] {
        let mut clip = stand.clone();
        clip.looping = false;
        for f in a..b {
            let s = (f - a) as f32 / (b - a) as f32;
            clip.root_position[f].z += if flight {
                // The arc of a 0.5-s flight: g T^2 / 8 = 0.31 m at its top.
                4.0 * 0.31 * s * (1.0 - s)
            } else {
                0.05
            };
        }
        settle_on_ground(&model, &mut clip);
        let mid = lowest(&clip, (a + b) / 2);
        if flight {
            assert!(mid > 0.25, "the flight was lowered to {mid}");
        } else {
            for f in 0..clip.num_frames() {
                let z = lowest(&clip, f);
                assert!(z.abs() < 0.005, "frame {f} floats at {z}");
            }
        }
    }
}

/// PD targets travel with a clip: through its file (a file without them reads as none), its
/// mirror image (the twin joints' targets, reflected; twice is the original), a resampling,
/// and validation refuses a count that does not match the frames.
#[test]
fn pd_targets_survive_the_file_the_mirror_and_resampling() {
    let model = CharacterModel::default_humanoid();
    let walk = super::bundled("walk").unwrap();
    assert!(walk.pd_targets.is_none() && walk.pd_path.is_none());
    let mut with = walk.clone();
    // Targets that differ from the poses: each joint's rotation turned a little about x.
    let turn = Quat::from_rotation_x(0.2);
    with.pd_targets = Some(walk.local_rotation.iter().map(|q| *q * turn).collect());
    with.validate(Some(&model)).unwrap();
    let read = MotionClip::from_bytes(&with.to_bytes().unwrap()).unwrap();
    assert_eq!(read, with);
    let plain = MotionClip::from_bytes(&walk.to_bytes().unwrap()).unwrap();
    assert_eq!(plain.pd_targets, None);
    // The mirror's targets are the mirror of the targets (as its poses are of the poses).
    let m = with.mirrored().unwrap();
    let mut as_poses = with.clone();
    as_poses.local_rotation = with.pd_targets.clone().unwrap();
    let poses_mirrored = as_poses.mirrored().unwrap().local_rotation;
    assert_eq!(m.pd_targets.as_ref().unwrap(), &poses_mirrored);
    let back = m.mirrored().unwrap();
    for (a, b) in back
        .pd_targets
        .unwrap()
        .iter()
        .zip(with.pd_targets.as_ref().unwrap())
    {
        assert!((*a - *b).length() < 1e-5 || (*a + *b).length() < 1e-5);
    }
    // Resampled: one frame of targets per frame, sampled as the poses are.
    let r = with.resampled(60.0);
    r.validate(Some(&model)).unwrap();
    let t = 0.5;
    let (want, got) = (
        with.sample_targets(t).unwrap(),
        r.sample_targets(t).unwrap(),
    );
    for (a, b) in want.iter().zip(&got) {
        assert!(a.angle_between(*b) < 2e-3);
    }
    // A path: the clip's own body states over its first 20 frames. Through the file; its
    // mirror is the mirrored clip's body states (positions, rotations, both velocities).
    let frames = 20;
    with.pd_path = Some(
        (0..frames)
            .flat_map(|f| with.body_states(&model, f))
            .collect(),
    );
    with.validate(Some(&model)).unwrap();
    assert_eq!(with.path_frames(), frames);
    let read = MotionClip::from_bytes(&with.to_bytes().unwrap()).unwrap();
    assert_eq!(read, with);
    let m = with.mirrored().unwrap();
    let b = with.bodies.len();
    for f in [0, 7, frames - 1] {
        let want = m.body_states(&model, f);
        let got = &m.pd_path.as_ref().unwrap()[f * b..(f + 1) * b];
        for (w, g) in want.iter().zip(got) {
            let d = |x: [f32; 3], y: [f32; 3]| (Vec3::from_array(x) - Vec3::from_array(y)).length();
            assert!(
                d(w.position, g.position) < 2e-3,
                "frame {f}: {w:?} vs {g:?}"
            );
            assert!(
                d(w.linear_velocity, g.linear_velocity) < 2e-2,
                "frame {f}: {w:?} vs {g:?}"
            );
            assert!(
                d(w.angular_velocity, g.angular_velocity) < 2e-2,
                "frame {f}: {w:?} vs {g:?}"
            );
            let (qw, qg) = (Quat::from_array(w.rotation), Quat::from_array(g.rotation));
            assert!(qw.angle_between(qg) < 3e-3, "frame {f}: {w:?} vs {g:?}");
        }
    }
    // Sampled between frames; none past its end.
    let mid = with.sample_path(3.5 * with.frame_time).unwrap();
    let (a, c) = (with.body_states(&model, 3), with.body_states(&model, 4));
    let x = (a[5].position[2] + c[5].position[2]) / 2.0;
    assert!((mid[5].position[2] - x).abs() < 1e-5);
    assert!(with.sample_path(with.path_duration() + 0.01).is_none());
    // Resampled, the path keeps its span.
    let r = with.resampled(60.0);
    r.validate(Some(&model)).unwrap();
    assert!((r.path_duration() - with.path_duration()).abs() < 1e-3 + 1.0 / 60.0);
    // A wrong count is named.
    let mut bad = with.clone();
    bad.pd_targets.as_mut().unwrap().pop();
    let err = bad.validate(None).unwrap_err().to_string();
    assert!(err.contains("PD targets"), "{err}");
    let mut bad = with.clone();
    bad.pd_path.as_mut().unwrap().pop();
    let err = bad.validate(None).unwrap_err().to_string();
    assert!(err.contains("path states"), "{err}");
}

#[test]
fn the_content_hash_follows_every_value_but_the_source_text() {
    let kick = crate::motion::bundled("kick").unwrap();
    let h = kick.content_hash();
    assert_eq!(h.len(), 64);
    assert_eq!(kick.clone().content_hash(), h);
    let mut other = kick.clone();
    other.source = "elsewhere".into();
    assert_eq!(other.content_hash(), h, "the source text is not content");
    other.local_rotation[7].x += 1e-6;
    assert_ne!(other.content_hash(), h);
    let mut other = kick.clone();
    other.pd_targets = None;
    assert_ne!(other.content_hash(), h);
    let mut other = kick.clone();
    other.pd_path.as_mut().unwrap()[3].linear_velocity[1] += 1e-3;
    assert_ne!(other.content_hash(), h);
    assert_ne!(kick.mirrored().unwrap().content_hash(), h);
}

/// Averaging a clip's targets over 3 frames takes out an alternating jitter whatever the sign
/// a rotation is stored with, and keeps a steady rotation; a looping clip's window wraps round
/// its seam; 1 frame, or a clip without targets, is left as it is; even counts are refused.
#[test]
fn smoothing_targets_takes_out_their_jitter() {
    let mut clip = bundled("kick").unwrap();
    let (n, j) = (clip.num_frames(), clip.num_joints());
    let steady = Quat::from_rotation_x(0.4);
    // Joint 0 steady, joint 1 alternating between +-0.2 rad about z (frame 3 stored with the
    // opposite sign: the same rotation).
    let swing = |f: usize| Quat::from_rotation_z(if f.is_multiple_of(2) { 0.2 } else { -0.2 });
    let targets: Vec<Quat> = (0..n)
        .flat_map(|f| {
            (0..j).map(move |k| match k {
                0 => steady,
                1 if f == 3 => -swing(f),
                1 => swing(f),
                _ => Quat::IDENTITY,
            })
        })
        .collect();
    clip.pd_targets = Some(targets);
    let smooth = clip.with_smoothed_targets(3);
    smooth.validate(None).unwrap();
    assert!(smooth.pd_path.is_none());
    for f in 1..n - 1 {
        let t = smooth.targets(f).unwrap();
        assert!(t[0].angle_between(steady) < 1e-3, "frame {f}");
        // Two of three frames on the neighbours' side: a third of their swing is left.
        let q = if t[1].w < 0.0 { -t[1] } else { t[1] };
        let about_z = 2.0 * q.z.atan2(q.w);
        let want = if f.is_multiple_of(2) { -0.2 } else { 0.2 } / 3.0;
        assert!((about_z - want).abs() < 1e-3, "frame {f}: {about_z}");
    }
    // Looping: the first and the last frame (the same time) get the same average.
    let mut looping = clip.clone();
    looping.looping = true;
    let smooth = looping.with_smoothed_targets(5);
    assert_eq!(smooth.targets(0), smooth.targets(n - 1));
    assert_eq!(clip.with_smoothed_targets(1), clip);
    let plain = bundled("walk").unwrap();
    assert_eq!(plain.with_smoothed_targets(5), plain);
}

/// A clip of another skeleton is refused by name instead of being measured against the wrong
/// bodies.
#[test]
fn a_pose_library_refuses_a_clip_of_another_skeleton() {
    use super::quality::PoseLibrary;
    let model = CharacterModel::default_humanoid();
    let mut clip = super::bundled("stand").unwrap();
    clip.bodies[1] = "left_thigh".into();
    let e = PoseLibrary::from_clips(&model, &[clip]).unwrap_err();
    assert!(
        format!("{e:#}").contains("the clip stand is of another skeleton"),
        "{e:#}"
    );
}
