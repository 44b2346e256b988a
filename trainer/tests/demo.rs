//! The README's first command on the bundled models: it runs, and the BVH it writes parses back
//! with the motion it recorded.

use std::path::PathBuf;

use tasktokens_trainer::demo::{run_demo, DemoOptions, SCHEDULE};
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
    };
    let mut lines = Vec::new();
    let report = run_demo(&o, |l| lines.push(l.to_string())).expect("demo runs");
    assert_eq!(report.segments.len(), SCHEDULE.len());
    assert_eq!(report.latencies_ms.len(), 3 * 30);
    assert!(report
        .latencies_ms
        .iter()
        .all(|t| t.is_finite() && *t > 0.0));
    assert!(lines.iter().any(|l| l.contains("median")));

    let bvh = Bvh::from_file(&report.bvh).expect("the demo's BVH parses");
    let rec = Recording::load(&report.recording).expect("the recording loads");
    assert_eq!(bvh.frames.len(), rec.num_frames());
    assert_eq!(bvh.frames.len(), 90);
    assert_eq!(bvh.joints.len(), 24);
    assert!((bvh.frame_time - 1.0 / 30.0).abs() < 1e-6);
    // The pelvis of the parsed motion is where the simulation put it (BVH: Y up, centimetres).
    for f in [0, 45, 89] {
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
    };
    let e = format!("{:#}", run_demo(&o, |_| {}).unwrap_err());
    assert!(e.contains("/nonexistent-models/bfm.safetensors"), "{e}");
}
