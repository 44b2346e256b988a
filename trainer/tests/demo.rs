//! The README's first command on the bundled models: it runs, and the BVH it writes parses back
//! with the motion it recorded.

use std::path::PathBuf;

use tasktokens_trainer::demo::{run_demo, DemoOptions, PROMPTED_CLIP, SCHEDULE};
use tasktokens_trainer::export::{Bvh, Recording};

fn bundled_models() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../models")
}

#[test]
fn demo_on_the_bundled_models_writes_a_bvh_that_parses_back() {
    let out = std::env::temp_dir().join(format!("tasktokens-demo-{}", std::process::id()));
    let o = DemoOptions {
        models: bundled_models(),
        out: out.clone(),
        seconds: 1.0,
        seed: 3,
        mjcf: None,
    };
    let mut lines = Vec::new();
    let report = run_demo(&o, |l| lines.push(l.to_string())).expect("demo runs");
    // The scheduled tasks, 1 s each, then the prompted clip until it ends or is lost.
    assert_eq!(report.segments.len(), SCHEDULE.len() + 1);
    assert!(report.segments[..SCHEDULE.len()]
        .iter()
        .all(|s| s.steps == 30));
    let prompted = report.segments.last().unwrap();
    assert!(prompted.task.starts_with(PROMPTED_CLIP), "{prompted:?}");
    assert!(prompted.steps >= 1, "{prompted:?}");
    let steps: usize = report.segments.iter().map(|s| s.steps).sum();
    assert_eq!(report.latencies_ms.len(), 30 * SCHEDULE.len());
    assert_eq!(report.prompted_latencies_ms.len(), prompted.steps);
    assert!(report
        .latencies_ms
        .iter()
        .all(|t| t.is_finite() && *t > 0.0));
    assert!(lines.iter().any(|l| l.contains("median")));

    let bvh = Bvh::from_file(&report.bvh).expect("the demo's BVH parses");
    let rec = Recording::load(&report.recording).expect("the recording loads");
    assert_eq!(bvh.frames.len(), rec.num_frames());
    assert_eq!(bvh.frames.len(), steps);
    assert_eq!(bvh.joints.len(), 24);
    assert!((bvh.frame_time - 1.0 / 30.0).abs() < 1e-6);
    // The pelvis of the parsed motion is where the simulation put it (BVH: Y up, centimetres).
    for f in [0, 45, steps - 1] {
        let pose = bvh.forward_kinematics(f);
        let want = rec.frames[f][0].position;
        let got = tasktokens_trainer::export::bvh_to_world([
            pose[0].position.x,
            pose[0].position.y,
            pose[0].position.z,
        ]);
        for k in 0..3 {
            assert!(
                (got[k] - want[k] as f64).abs() < 1e-3,
                "frame {f}: {got:?} vs {want:?}"
            );
        }
    }
    // Strike's box is marked in its segment only, placed near the character (its task draws it
    // 0.5-10 m away), not where it waits off the path during the other segments.
    let strike: Vec<usize> = (0..steps)
        .filter(|&f| rec.labels[f].as_deref() == Some("strike"))
        .collect();
    assert_eq!(strike.len(), 30);
    let boxes: Vec<&(usize, [f32; 3])> = rec
        .markers
        .iter()
        .filter(|(f, _)| strike.contains(f))
        .collect();
    assert_eq!(boxes.len(), strike.len(), "one box marker per Strike frame");
    for (f, b) in boxes {
        let p = rec.frames[*f][0].position;
        let d = (b[0] - p[0]).hypot(b[1] - p[1]);
        assert!(d < 11.0, "frame {f}: the box is {d} m from the pelvis");
    }
    let png = std::fs::read(&report.png).unwrap();
    assert_eq!(&png[1..4], b"PNG");
    std::fs::remove_dir_all(out).ok();
}

#[test]
fn demo_names_a_missing_model_file() {
    let o = DemoOptions {
        models: PathBuf::from("/nonexistent-models"),
        out: std::env::temp_dir(),
        seconds: 1.0,
        seed: 0,
        mjcf: None,
    };
    let e = format!("{:#}", run_demo(&o, |_| {}).unwrap_err());
    assert!(e.contains("/nonexistent-models/bfm.safetensors"), "{e}");
}

/// `--mjcf`: another file of the BFM's skeleton drives the demo (here the shipped humanoid with
/// its root where ProtoMotions' `smpl_humanoid.xml` puts it, inside the ground: it spawns on its
/// feet); a file whose skeleton differs from the BFM's is refused, naming the first body that
/// differs; a malformed one names the file and the line.
#[test]
fn demo_takes_an_mjcf_of_the_bfms_skeleton_and_refuses_another() {
    use tasktokens_trainer::sim::character::DEFAULT_HUMANOID_MJCF;
    let dir = std::env::temp_dir().join(format!("tasktokens-demo-mjcf-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let root = r#"<body name="Pelvis" pos="0 0 0.89">"#;
    let low = dir.join("low_root.xml");
    std::fs::write(
        &low,
        DEFAULT_HUMANOID_MJCF.replace(root, r#"<body name="Pelvis" pos="0 0 0.028">"#),
    )
    .unwrap();
    let o = |mjcf: &std::path::Path| DemoOptions {
        models: bundled_models(),
        out: dir.join("out"),
        seconds: 0.5,
        seed: 3,
        mjcf: Some(mjcf.to_path_buf()),
    };
    let report = run_demo(&o(&low), |_| {}).expect("the demo runs on the lowered file");
    assert!(report.segments.iter().all(|s| s.falls == 0), "{report:?}");
    let rec = Recording::load(&report.recording).unwrap();
    let z = rec.frames[0][0].position[2];
    assert!(z > 0.8, "the pelvis starts at {z} m");

    // R_Hip hung under L_Toe: the same body order, another parent.
    let start = DEFAULT_HUMANOID_MJCF.find(r#"<body name="R_Hip""#).unwrap();
    let end = DEFAULT_HUMANOID_MJCF.find(r#"<body name="Torso""#).unwrap();
    let right_leg = &DEFAULT_HUMANOID_MJCF[start..end];
    let toe = DEFAULT_HUMANOID_MJCF.find(r#"<body name="L_Toe""#).unwrap();
    let toe_end = toe + DEFAULT_HUMANOID_MJCF[toe..].find("</body>").unwrap();
    let moved = format!(
        "{}{}{}{}",
        &DEFAULT_HUMANOID_MJCF[..toe_end],
        right_leg,
        &DEFAULT_HUMANOID_MJCF[toe_end..start],
        &DEFAULT_HUMANOID_MJCF[end..]
    );
    let other = dir.join("other_tree.xml");
    std::fs::write(&other, moved).unwrap();
    let e = format!("{:#}", run_demo(&o(&other), |_| {}).unwrap_err());
    assert!(e.contains("body 5"), "{e}");
    assert!(e.contains("\"R_Hip\" (parent \"Pelvis\""), "{e}");
    assert!(e.contains("(parent \"L_Toe\""), "{e}");

    let broken = dir.join("broken.xml");
    std::fs::write(&broken, "<mujoco>\n<worldbody>\n<body name=\"Pelvis\">\n<freejoint/>\n<geom type=\"mesh\"/>\n</body></worldbody></mujoco>").unwrap();
    let e = format!("{:#}", run_demo(&o(&broken), |_| {}).unwrap_err());
    assert!(e.contains("broken.xml"), "{e}");
    assert!(e.contains("line 5"), "{e}");
    std::fs::remove_dir_all(dir).ok();
}

/// The character starts in the pose the encoders were trained from (their provenance), so
/// encoders trained from different start poses are refused, naming both files.
#[test]
fn demo_refuses_encoders_trained_from_different_start_poses() {
    use tasktokens_runtime::TaskEncoderFile;
    let dir = std::env::temp_dir().join(format!("tasktokens-demo-poses-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::copy(
        bundled_models().join("bfm.safetensors"),
        dir.join("bfm.safetensors"),
    )
    .unwrap();
    let pose_of = |enc: &TaskEncoderFile| {
        enc.config
            .provenance
            .get("start_pose")
            .and_then(|v| v.as_str())
            .unwrap_or("rest")
            .to_string()
    };
    for (k, (stem, _)) in SCHEDULE.iter().enumerate() {
        let mut enc =
            TaskEncoderFile::load(bundled_models().join(format!("{stem}.safetensors"))).unwrap();
        let pose = pose_of(&enc);
        if k == 1 {
            let other = if pose == "stand" { "rest" } else { "stand" };
            enc.config
                .provenance
                .insert("start_pose".into(), other.into());
        }
        enc.save(dir.join(format!("{stem}.safetensors"))).unwrap();
    }
    let o = DemoOptions {
        models: dir.clone(),
        out: dir.join("out"),
        seconds: 0.5,
        seed: 0,
        mjcf: None,
    };
    let e = format!("{:#}", run_demo(&o, |_| {}).unwrap_err());
    assert!(e.contains("direction.safetensors"), "{e}");
    assert!(e.contains("steering.safetensors"), "{e}");
    assert!(e.contains("start pose"), "{e}");
    std::fs::remove_dir_all(dir).ok();
}
