//! Tests of the export module: recordings, BVH round trips through a simulated rollout, parse
//! errors and PNG pictures.

use std::collections::HashMap;
use std::path::PathBuf;

use glam::{DQuat, DVec3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use safetensors::tensor::TensorView;
use safetensors::SafeTensors;

use super::*;
use crate::sim::{CharacterModel, SimConfig, World};

/// A fresh, empty scratch folder for one test.
fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("tasktokens-export-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("scratch folder");
    dir
}

/// A real simulated rollout: 60 control steps of small random actions (each held for 6
/// steps), labelled "stand" then "wave", with one target marker per frame. With `pinned`, the
/// root is fixed 0.5 m above its rest height (the limbs swing in the air).
fn rollout(pinned: bool) -> Recording {
    let cfg = SimConfig {
        pin_root: pinned,
        ..SimConfig::default()
    };
    let mut world = World::new(CharacterModel::default_humanoid(), cfg, &[]);
    if pinned {
        world.lift(0.5);
    }
    let mut rec = Recording::for_world(&world);
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let dofs = world.model.num_dofs();
    let mut action = vec![0.0f32; dofs];
    rec.push(&world, Some("stand"), &[[1.0, 0.5, 0.0]]);
    for step in 0..60 {
        if step % 6 == 0 {
            for a in &mut action {
                *a = rng.random_range(-0.12..0.12);
            }
        }
        world.step_control(&action);
        let (label, target) = if step < 30 {
            ("stand", [1.0, 0.5, 0.0])
        } else {
            ("wave", [-0.5, 1.0, 0.0])
        };
        rec.push(&world, Some(label), &[target]);
    }
    rec
}

fn simulated_recording() -> Recording {
    rollout(false)
}

#[test]
fn recording_push_records_world_states() {
    let rec = simulated_recording();
    assert_eq!(rec.num_frames(), 61);
    assert_eq!(rec.skeleton.num_bodies(), 24);
    assert!((rec.frame_time - 1.0 / 30.0).abs() < 1e-9);
    assert_eq!(rec.distinct_labels(), vec!["stand", "wave"]);
    assert_eq!(rec.markers.len(), 61);
    assert_eq!(rec.skeleton.end_sites.iter().flatten().count(), 5);
    // The joints moved: some body turned by more than 5 degrees relative to its parent.
    let first = &rec.frames[0];
    let last = rec.frames.last().unwrap();
    let moved = (1..24).any(|b| {
        let p = rec.skeleton.parents[b].unwrap();
        let q = |f: &[tasktokens_runtime::observation::BodyState], i: usize| {
            let r = f[i].rotation;
            DQuat::from_xyzw(r[0] as f64, r[1] as f64, r[2] as f64, r[3] as f64)
        };
        let l0 = q(first, p).inverse() * q(first, b);
        let l1 = q(last, p).inverse() * q(last, b);
        l0.angle_between(l1).to_degrees() > 5.0
    });
    assert!(moved, "the rollout should move the joints");
}

#[test]
fn recording_round_trips_through_safetensors() {
    let dir = scratch("roundtrip");
    let mut rec = simulated_recording();
    rec.labels[3] = None;
    let path = dir.join("rec.safetensors");
    rec.save(&path).unwrap();
    let back = Recording::load(&path).unwrap();
    assert_eq!(back, rec);
    // No temporary file is left behind.
    let names: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(names.len(), 1, "{names:?}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// Rebuilds recording bytes with each tensor passed through `edit` (None drops it).
fn rewrite(
    bytes: &[u8],
    mut edit: impl FnMut(&str, Vec<usize>, Vec<u8>) -> Option<(Vec<usize>, Vec<u8>)>,
    meta_edit: impl FnOnce(&mut HashMap<String, String>),
) -> Vec<u8> {
    let (_, header) = SafeTensors::read_metadata(bytes).unwrap();
    let mut meta = header.metadata().clone().unwrap();
    meta_edit(&mut meta);
    let st = SafeTensors::deserialize(bytes).unwrap();
    let mut kept = Vec::new();
    for (name, view) in st.tensors() {
        if let Some((shape, data)) = edit(&name, view.shape().to_vec(), view.data().to_vec()) {
            kept.push((name, view.dtype(), shape, data));
        }
    }
    let views: Vec<_> = kept
        .iter()
        .map(|(n, d, s, b)| (n.clone(), TensorView::new(*d, s.clone(), b).unwrap()))
        .collect();
    safetensors::serialize(views, Some(meta)).unwrap()
}

#[test]
fn recording_load_errors_name_the_problem() {
    let rec = simulated_recording();
    let bytes = rec.to_bytes().unwrap();
    let msg = |b: &[u8]| format!("{:#}", Recording::from_bytes(b).unwrap_err());

    let missing = rewrite(
        &bytes,
        |n, s, d| (n != "rotation").then_some((s, d)),
        |_| {},
    );
    let m = msg(&missing);
    assert!(m.contains("`rotation`") && m.contains("missing"), "{m}");

    let short = rewrite(
        &bytes,
        |n, s, d| {
            if n == "linear_velocity" {
                Some((vec![s[0], s[1], 2], d[..d.len() / 3 * 2].to_vec()))
            } else {
                Some((s, d))
            }
        },
        |_| {},
    );
    let m = msg(&short);
    assert!(
        m.contains("`linear_velocity`") && m.contains("shape"),
        "{m}"
    );

    let wrong_format = rewrite(
        &bytes,
        |_, s, d| Some((s, d)),
        |m| {
            m.insert("format".into(), "tasktokens-bfm".into());
        },
    );
    assert!(
        msg(&wrong_format).contains("format"),
        "{}",
        msg(&wrong_format)
    );

    let bad_label = rewrite(
        &bytes,
        |n, s, mut d| {
            if n == "label" {
                d[..4].copy_from_slice(&9i32.to_le_bytes());
            }
            Some((s, d))
        },
        |_| {},
    );
    let m = msg(&bad_label);
    assert!(m.contains("`label`") && m.contains("frame 0"), "{m}");

    let m = msg(&bytes[..bytes.len() / 2]);
    assert!(m.contains("safetensors"), "{m}");

    let dir = scratch("loaderr");
    let m = format!(
        "{:#}",
        Recording::load(dir.join("none.safetensors")).unwrap_err()
    );
    assert!(m.contains("none.safetensors"), "{m}");
    let _ = std::fs::remove_dir_all(&dir);
}

fn quat(r: [f32; 4]) -> DQuat {
    DQuat::from_xyzw(r[0] as f64, r[1] as f64, r[2] as f64, r[3] as f64).normalize()
}

fn vec3(p: [f32; 3]) -> DVec3 {
    DVec3::from_array(p.map(f64::from))
}

/// Writes `rec` to BVH, parses it back, checks the hierarchy, frame count and frame time, and
/// returns per frame and body the world position (m, z up) and rotation from forward
/// kinematics of the parsed channels.
fn bvh_round_trip(rec: &Recording, name: &str) -> Vec<Vec<(DVec3, DQuat)>> {
    let dir = scratch(name);
    let path = dir.join("motion.bvh");
    write_bvh(rec, &path).unwrap();
    let bvh = Bvh::from_file(&path).unwrap();
    let _ = std::fs::remove_dir_all(&dir);
    assert_eq!(bvh.joints.len(), 24);
    assert_eq!(bvh.frames.len(), rec.num_frames());
    assert!(
        (bvh.frame_time - rec.frame_time).abs() < 1e-8,
        "{}",
        bvh.frame_time
    );
    assert!(
        (bvh.frame_time - 1.0 / 30.0).abs() < 1e-8,
        "{}",
        bvh.frame_time
    );
    assert_eq!(bvh.num_channels(), 6 + 23 * 3);
    assert_eq!(
        bvh.joints.iter().filter(|j| j.end_site.is_some()).count(),
        5
    );
    let index: Vec<usize> = rec
        .skeleton
        .names
        .iter()
        .map(|n| bvh.joint_index(n).unwrap_or_else(|| panic!("joint {n}")))
        .collect();
    for (b, name) in rec.skeleton.names.iter().enumerate() {
        let parent = bvh.joints[index[b]]
            .parent
            .map(|p| bvh.joints[p].name.as_str());
        let want = rec.skeleton.parents[b].map(|p| rec.skeleton.names[p].as_str());
        assert_eq!(parent, want, "parent of {name}");
    }
    // BVH frame to world: positions by `bvh_to_world`, rotations by undoing the axis change.
    let c = DQuat::from_rotation_x(-std::f64::consts::FRAC_PI_2);
    (0..rec.num_frames())
        .map(|f| {
            let poses = bvh.forward_kinematics(f);
            index
                .iter()
                .map(|&j| {
                    let p = DVec3::from_array(bvh_to_world(poses[j].position.to_array()));
                    (p, c.inverse() * poses[j].rotation * c)
                })
                .collect()
        })
        .collect()
}

/// Worst rotation error (rad) of the forward kinematics against the recording.
fn worst_rotation_error(rec: &Recording, fk: &[Vec<(DVec3, DQuat)>]) -> f64 {
    let mut worst = 0.0f64;
    for (f, frame) in rec.frames.iter().enumerate() {
        for (b, s) in frame.iter().enumerate() {
            worst = worst.max(fk[f][b].1.angle_between(quat(s.rotation)));
        }
    }
    worst
}

#[test]
fn bvh_of_a_simulated_rollout_reproduces_body_positions() {
    // The character stands on the ground and moves its joints under random actions; the root
    // translates and turns.
    let rec = simulated_recording();
    let root_travel = (vec3(rec.frames[60][0].position) - vec3(rec.frames[0][0].position)).length();
    assert!(root_travel > 0.01, "the root should move ({root_travel} m)");
    let fk = bvh_round_trip(&rec, "bvh");
    let worst_rot = worst_rotation_error(&rec, &fk);
    assert!(
        worst_rot < 1e-4,
        "worst body rotation error {worst_rot} rad"
    );
    // A BVH skeleton is rigid, while rapier's joints give a little under load (up to about
    // 2.5 mm here, mostly in the legs carrying the weight): forward kinematics lands exactly on
    // the rigid skeleton placed by the recorded root and rotations, and within 1 mm of every
    // recorded body position plus the separation its chain of joints shows in the recording.
    let sk = &rec.skeleton;
    let mut worst_rigid = 0.0f64;
    let mut worst_raw = 0.0f64;
    for (f, frame) in rec.frames.iter().enumerate() {
        let mut rigid = [DVec3::ZERO; 24];
        let mut chain_sep = [0.0f64; 24];
        for b in 0..24 {
            let p = vec3(frame[b].position);
            let (want_rigid, sep) = match sk.parents[b] {
                None => (p, 0.0),
                Some(q) => {
                    let anchor = quat(frame[q].rotation) * vec3(sk.rest_offsets[b]);
                    let sep = (vec3(frame[q].position) + anchor - p).length();
                    (rigid[q] + anchor, chain_sep[q] + sep)
                }
            };
            rigid[b] = want_rigid;
            chain_sep[b] = sep;
            let got = fk[f][b].0;
            worst_rigid = worst_rigid.max((got - want_rigid).length());
            let raw = (got - p).length();
            worst_raw = worst_raw.max(raw);
            assert!(
                raw < 1e-3 + sep,
                "frame {f} body {}: {raw} m from the recording, joint separation {sep} m",
                sk.names[b]
            );
        }
    }
    assert!(
        worst_rigid < 1e-5,
        "worst error against the rigid skeleton {worst_rigid} m"
    );
    println!("worst position error {worst_raw} m, against the rigid skeleton {worst_rigid} m");
}

#[test]
fn bvh_of_a_rollout_in_the_air_is_within_a_millimetre_everywhere() {
    // Root pinned in the air: the joints carry only the limbs, and every body position comes
    // back within 1 mm of the recording.
    let rec = rollout(true);
    let fk = bvh_round_trip(&rec, "bvhair");
    assert!(worst_rotation_error(&rec, &fk) < 1e-4);
    for (f, frame) in rec.frames.iter().enumerate() {
        for (b, s) in frame.iter().enumerate() {
            let d = (fk[f][b].0 - vec3(s.position)).length();
            assert!(d < 1e-3, "frame {f} body {}: {d} m", rec.skeleton.names[b]);
        }
    }
}

#[test]
fn bvh_axes_and_units() {
    // Our z-up metres to Y-up centimetres and back.
    let p = [0.3, -0.2, 0.9];
    let q = world_to_bvh(p);
    assert_eq!(q, [30.0, 90.0, 20.0]);
    let back = bvh_to_world(q);
    for k in 0..3 {
        assert!((back[k] - p[k]).abs() < 1e-12);
    }
}

const GOOD_BVH: &str = "HIERARCHY
ROOT Hips
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT Knee
  {
    OFFSET 0 -40 0
    CHANNELS 3 Zrotation Xrotation Yrotation
    End Site
    {
      OFFSET 0 -40 0
    }
  }
}
MOTION
Frames: 2
Frame Time: 0.0333333
0 90 0 0 0 0 0 0 0
1 90 0 0 0 90 90 0 0
";

#[test]
fn bvh_parser_reads_a_small_file_and_its_forward_kinematics() {
    let bvh = Bvh::parse(GOOD_BVH).unwrap();
    assert_eq!(bvh.joints.len(), 2);
    assert_eq!(bvh.joints[1].parent, Some(0));
    assert_eq!(bvh.joints[1].first_channel, 6);
    assert_eq!(bvh.joints[1].end_site, Some([0.0, -40.0, 0.0]));
    let f0 = bvh.forward_kinematics(0);
    assert!((f0[1].position - DVec3::new(0.0, 50.0, 0.0)).length() < 1e-9);
    // Frame 1: the root moves 1 along X and turns 90 degrees about Y; its offset to the knee
    // is along Y, so the knee hangs straight below it.
    let f1 = bvh.forward_kinematics(1);
    assert!((f1[1].position - DVec3::new(1.0, 50.0, 0.0)).length() < 1e-9);
    let d = f1[1].rotation * DVec3::new(0.0, -1.0, 0.0);
    // Root Ry(90), knee Rz(90): down turns to +x under Rz, then to -z under Ry.
    assert!((d - DVec3::new(0.0, 0.0, -1.0)).length() < 1e-9, "{d}");
}

#[test]
fn malformed_bvh_errors_name_the_line() {
    let cases: [(&str, &str, usize, &str); 8] = [
        ("HIERARCHY", "HIERARCH", 1, "HIERARCHY"),
        ("OFFSET 0 -40 0", "OFFSET 0 -4x0 0", 8, "OFFSET"),
        (
            "CHANNELS 3 Zrotation",
            "CHANNELS 3 Qrotation",
            9,
            "Qrotation",
        ),
        ("Frames: 2", "Frames: two", 17, "Frames"),
        ("Frame Time: 0.0333333", "Frame Time: -1", 18, "frame time"),
        ("1 90 0 0 0 90 90 0 0", "1 90 0 0 0 90 90 0", 20, "8 values"),
        (
            "1 90 0 0 0 90 90 0 0",
            "1 90 0 0 0 90 90 0 zero",
            20,
            "zero",
        ),
        ("End Site", "End Sight", 10, "Site"),
    ];
    for (from, to, line, word) in cases {
        let text = GOOD_BVH.replacen(from, to, 1);
        let e = Bvh::parse(&text).unwrap_err();
        assert_eq!(e.line, line, "{to:?}: {e}");
        assert!(e.to_string().contains(&format!("line {line}")), "{e}");
        assert!(e.to_string().contains(word), "{to:?}: {e}");
    }
    // An unclosed joint: the error is at the end of the hierarchy.
    let text = GOOD_BVH.replacen("  }\n}\nMOTION", "  }\nMOTION", 1);
    let e = Bvh::parse(&text).unwrap_err();
    assert!(e.message.contains("end of file"), "{e}");
    // Fewer frames than announced: the error names the last frame's line.
    let text = GOOD_BVH.replacen("Frames: 2", "Frames: 3", 1);
    let e = Bvh::parse(&text).unwrap_err();
    assert_eq!(e.line, 20, "{e}");
    assert!(e.message.contains("announces 3"), "{e}");
    // No motion section.
    let text = &GOOD_BVH[..GOOD_BVH.find("MOTION").unwrap()];
    let e = Bvh::parse(text).unwrap_err();
    assert!(e.message.contains("MOTION"), "{e}");
}

#[test]
fn bvh_of_an_empty_recording_is_an_error() {
    let rec = Recording::new(&CharacterModel::default_humanoid(), 1.0 / 30.0);
    let e = to_bvh_string(&rec).unwrap_err();
    assert!(e.to_string().contains("no frames"), "{e}");
}

/// Decodes a PNG; returns (width, height, number of distinct pixel values).
fn decode_png(bytes: &[u8]) -> (u32, u32, usize) {
    let decoder = png::Decoder::new(std::io::Cursor::new(bytes));
    let mut reader = decoder.read_info().expect("PNG header");
    let mut buf = vec![0u8; reader.output_buffer_size().expect("buffer size")];
    let info = reader.next_frame(&mut buf).expect("PNG data");
    let px = info.color_type.samples();
    let mut distinct = std::collections::HashSet::new();
    for p in buf[..info.buffer_size()].chunks_exact(px) {
        distinct.insert(p.to_vec());
        if distinct.len() > 50 {
            break;
        }
    }
    (info.width, info.height, distinct.len())
}

#[test]
fn trajectory_png_writes_a_picture() {
    let dir = scratch("trajpng");
    let rec = simulated_recording();
    let path = dir.join("path.png");
    trajectory_png(&rec, &path).unwrap();
    let (w, h, distinct) = decode_png(&std::fs::read(&path).unwrap());
    assert_eq!((w, h), plot::TRAJECTORY_SIZE);
    assert!(distinct > 10, "only {distinct} distinct colours");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn trajectory_png_of_an_empty_recording_is_an_error() {
    let dir = scratch("trajempty");
    let rec = Recording::new(&CharacterModel::default_humanoid(), 1.0 / 30.0);
    let path = dir.join("path.png");
    let e = format!("{:#}", trajectory_png(&rec, &path).unwrap_err());
    assert!(e.contains("no frames") && e.contains("path.png"), "{e}");
    assert!(!path.exists());
    let _ = std::fs::remove_dir_all(&dir);
}

fn write_log(path: &std::path::Path, updates: usize, scale: f64) {
    let mut text = String::new();
    for u in 1..=updates {
        let line = serde_json::json!({
            "update": u,
            "env_steps": u * 4096,
            "mean_reward": scale * (1.0 - (-(u as f64) / 10.0).exp()),
            "episodes": if u == 1 { 0 } else { 12 },
            "success_rate": (u as f64 / updates as f64).min(1.0),
            "policy_loss": 0.1,
        });
        text.push_str(&line.to_string());
        text.push('\n');
    }
    std::fs::write(path, text).unwrap();
}

#[test]
fn learning_curve_png_compares_logs() {
    let dir = scratch("curve");
    let a = dir.join("a.jsonl");
    let b = dir.join("b.jsonl");
    write_log(&a, 40, 0.8);
    write_log(&b, 25, 0.5);
    let logs: Vec<NamedLog> = vec![
        format!("task-tokens={}", a.display()).parse().unwrap(),
        format!("finetune={}", b.display()).parse().unwrap(),
    ];
    assert_eq!(logs[0].name, "task-tokens");
    let out = dir.join("curve.png");
    learning_curve_png(&logs, &out).unwrap();
    let (w, h, distinct) = decode_png(&std::fs::read(&out).unwrap());
    assert_eq!((w, h), plot::LEARNING_CURVE_SIZE);
    assert!(distinct > 10, "only {distinct} distinct colours");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn learning_curve_png_errors_on_empty_or_bad_logs() {
    let dir = scratch("curveerr");
    let empty = dir.join("empty.jsonl");
    std::fs::write(&empty, "\n\n").unwrap();
    let out = dir.join("curve.png");
    let logs = vec![NamedLog {
        name: "e".into(),
        path: empty,
    }];
    let e = format!("{:#}", learning_curve_png(&logs, &out).unwrap_err());
    assert!(e.contains("empty.jsonl") && e.contains("no updates"), "{e}");
    assert!(!out.exists());

    let bad = dir.join("bad.jsonl");
    std::fs::write(
        &bad,
        "{\"env_steps\": 1, \"mean_reward\": 0.1, \"success_rate\": 0}\n{oops\n",
    )
    .unwrap();
    let logs = vec![NamedLog {
        name: "b".into(),
        path: bad,
    }];
    let e = format!("{:#}", learning_curve_png(&logs, &out).unwrap_err());
    assert!(e.contains("bad.jsonl line 2"), "{e}");

    let e = format!("{:#}", learning_curve_png(&[], &out).unwrap_err());
    assert!(e.contains("no training logs"), "{e}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn named_log_parses_name_and_path() {
    let l: NamedLog = "seed1=runs/s1/log.jsonl".parse().unwrap();
    assert_eq!(l.name, "seed1");
    assert_eq!(l.path, PathBuf::from("runs/s1/log.jsonl"));
    let l: NamedLog = "runs/s2/log.jsonl".parse().unwrap();
    assert_eq!(l.name, "s2");
    assert!("=x".parse::<NamedLog>().is_err());
}

#[test]
fn export_and_plot_commands_parse_their_arguments() {
    use clap::Parser;
    #[derive(clap::Parser)]
    enum Cli {
        Export(ExportArgs),
        Plot(PlotArgs),
    }
    let Cli::Export(a) = Cli::try_parse_from([
        "t",
        "export",
        "--recording",
        "r.safetensors",
        "--bvh",
        "o.bvh",
    ])
    .unwrap() else {
        panic!("export")
    };
    assert_eq!(a.bvh, Some(PathBuf::from("o.bvh")));
    assert!(a.png.is_none());
    let Cli::Plot(p) = Cli::try_parse_from([
        "t",
        "plot",
        "--log",
        "a=x.jsonl",
        "--log",
        "b=y.jsonl",
        "--out",
        "c.png",
    ])
    .unwrap() else {
        panic!("plot")
    };
    assert_eq!(p.logs.len(), 2);
    assert_eq!(p.logs[1].name, "b");
    assert!(Cli::try_parse_from(["t", "plot", "--out", "c.png"]).is_err());
    let Cli::Plot(p) = Cli::try_parse_from([
        "t", "plot", "--curve", "tt=a,b", "--curve", "ft=c", "--out", "c.png",
    ])
    .unwrap() else {
        panic!("plot")
    };
    assert_eq!((p.curves.len(), p.curves[0].paths.len()), (2, 2));
    // One kind of picture at a time.
    for kinds in [
        ["--curve", "tt=a", "--log", "a"],
        ["--sweep", "tt=a", "--curve", "tt=b"],
    ] {
        let mut a = vec!["t", "plot", "--out", "c.png"];
        a.extend_from_slice(&kinds);
        assert!(Cli::try_parse_from(a).is_err(), "{kinds:?}");
    }
}

#[test]
fn export_command_writes_bvh_png_and_a_contact_sheet() {
    let dir = scratch("cmd");
    let rec = simulated_recording();
    let r = dir.join("r.safetensors");
    rec.save(&r).unwrap();
    run_export(ExportArgs {
        recording: r.clone(),
        bvh: Some(dir.join("o.bvh")),
        png: Some(dir.join("o.png")),
        sheet: Some(dir.join("s.png")),
        poses: 4,
    })
    .unwrap();
    assert_eq!(Bvh::from_file(dir.join("o.bvh")).unwrap().frames.len(), 61);
    assert!(dir.join("o.png").exists());
    let sheet = std::fs::read(dir.join("s.png")).unwrap();
    assert_eq!(sheet, crate::export::pose_sheet_png_bytes(&rec, 4).unwrap());
    let e = run_export(ExportArgs {
        recording: r,
        bvh: None,
        png: None,
        sheet: None,
        poses: 4,
    })
    .unwrap_err();
    assert!(e.to_string().contains("nothing to do"), "{e}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// Writes a `curve.jsonl` with one point per `(update, passed of 100)`, scored with `seed`.
fn write_curve(path: &std::path::Path, points: &[(u64, usize)], seed: u64) {
    let mut text = String::new();
    for &(update, passed) in points {
        let p = crate::eval::curve::CurvePoint {
            update,
            env_steps: update * 2048,
            unit: "segment".into(),
            success: crate::eval::Rate::new(passed, 100),
            strict_episode: crate::eval::Rate::new(0, 50),
            mean_return: 1.0,
            rule_fired_rate: 0.0,
            seed,
            num_envs: 50,
            games: 1,
        };
        text.push_str(&serde_json::to_string(&p).unwrap());
        text.push('\n');
    }
    std::fs::write(path, text).unwrap();
}

#[test]
fn named_runs_parse_a_name_and_its_files() {
    let r: NamedRuns = "Task Tokens=a/curve.jsonl,b/curve.jsonl".parse().unwrap();
    assert_eq!(r.name, "Task Tokens");
    assert_eq!(
        r.paths,
        [PathBuf::from("a/curve.jsonl"), "b/curve.jsonl".into()]
    );
    for bad in ["a/curve.jsonl", "=a", "tt=", "tt=a,,b"] {
        let e = bad.parse::<NamedRuns>().unwrap_err();
        assert!(e.contains("NAME=PATH"), "{bad}: {e}");
    }
}

#[test]
fn curve_band_averages_runs_at_their_common_updates() {
    let dir = scratch("curveband");
    let (a, b, c) = (
        dir.join("a.jsonl"),
        dir.join("b.jsonl"),
        dir.join("c.jsonl"),
    );
    write_curve(&a, &[(0, 0), (50, 20), (100, 40)], 1000);
    // Killed before its third point: the method's line ends at update 50.
    write_curve(&b, &[(0, 10), (50, 30)], 1000);
    let two = NamedRuns {
        name: "tt".into(),
        paths: vec![a.clone(), b.clone()],
    };
    let band = curve_band(&two, CurveMetric::Success).unwrap();
    assert_eq!(band.len(), 2);
    assert_eq!(band[1].x, 50.0 * 2048.0);
    assert!((band[1].mean - 0.25).abs() < 1e-12);
    // Sample deviation of 0.2 and 0.3.
    let sd = (2.0 * 0.05f64 * 0.05).sqrt();
    assert!((band[1].low - (0.25 - sd)).abs() < 1e-12);
    assert!((band[1].high - (0.25 + sd)).abs() < 1e-12);
    assert_eq!(band[0].low, 0.0, "clamped at 0");
    // One run: its Wilson interval.
    let one = curve_band(
        &NamedRuns {
            name: "a".into(),
            paths: vec![a.clone()],
        },
        CurveMetric::Success,
    )
    .unwrap();
    // The mean return: the runs' mean, no band for one run.
    let ret = curve_band(&two, CurveMetric::MeanReturn).unwrap();
    assert_eq!((ret[1].mean, ret[1].low, ret[1].high), (1.0, 1.0, 1.0));
    assert_eq!(one.len(), 3);
    assert_eq!([one[2].low, one[2].high], crate::eval::wilson(40, 100));
    // Runs scored on other episodes are not averaged.
    write_curve(&c, &[(0, 0), (50, 20)], 1001);
    let e = curve_band(
        &NamedRuns {
            name: "mixed".into(),
            paths: vec![a.clone(), c.clone()],
        },
        CurveMetric::Success,
    )
    .unwrap_err();
    let msg = format!("{e:#}");
    assert!(
        msg.contains("c.jsonl") && msg.contains("other episodes"),
        "{msg}"
    );

    let out = dir.join("curve.png");
    protocol_curve_png(
        &[
            two,
            NamedRuns {
                name: "c".into(),
                paths: vec![c],
            },
        ],
        &out,
    )
    .unwrap();
    let (w, h, distinct) = decode_png(&std::fs::read(&out).unwrap());
    assert_eq!((w, h), PROTOCOL_CURVE_SIZE);
    assert!(distinct > 10, "only {distinct} distinct colours");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn sweep_band_reads_eval_json_and_shares_the_unscaled_point() {
    let dir = scratch("sweepband");
    let row = |parameter: &str, scale: f64, passed: usize| {
        serde_json::json!({
            "parameter": parameter,
            "scale": scale,
            "result": { "success": crate::eval::Rate::new(passed, 200), "episodes": 100 }
        })
    };
    let a = dir.join("a.json");
    let b = dir.join("b.json");
    let rows_a = vec![
        row("friction", 1.0, 100),
        row("friction", 0.4, 50),
        row("gravity", 1.5, 20),
    ];
    let rows_b = vec![
        row("friction", 1.0, 120),
        row("friction", 0.4, 70),
        row("gravity", 1.5, 40),
    ];
    std::fs::write(&a, serde_json::to_vec(&rows_a).unwrap()).unwrap();
    std::fs::write(&b, serde_json::to_vec(&rows_b).unwrap()).unwrap();
    let runs = NamedRuns {
        name: "tt".into(),
        paths: vec![a.clone(), b],
    };
    let friction = sweep_band(&runs, "friction").unwrap();
    let xs: Vec<f64> = friction.iter().map(|p| p.x).collect();
    assert_eq!(xs, [0.4, 1.0]);
    assert!((friction[0].mean - 0.3).abs() < 1e-12);
    // Gravity x1 is the unscaled evaluation, friction x1.
    let gravity = sweep_band(&runs, "gravity").unwrap();
    assert_eq!(gravity.iter().map(|p| p.x).collect::<Vec<_>>(), [1.0, 1.5]);
    assert!((gravity[0].mean - 0.55).abs() < 1e-12);
    let out = dir.join("sweep.png");
    sweep_png(&[runs], &out).unwrap();
    let (w, h, distinct) = decode_png(&std::fs::read(&out).unwrap());
    assert_eq!((w, h), SWEEP_SIZE);
    assert!(distinct > 10, "only {distinct} distinct colours");
    // An evaluation without sweeps has nothing to draw; a file that is not one is named.
    std::fs::write(&a, serde_json::to_vec(&[row("none", 1.0, 100)]).unwrap()).unwrap();
    let flat = NamedRuns {
        name: "flat".into(),
        paths: vec![a.clone()],
    };
    let e = sweep_png(&[flat], &out).unwrap_err();
    assert!(format!("{e:#}").contains("no sweep"), "{e:#}");
    std::fs::write(&a, "{}").unwrap();
    let e = sweep_band(
        &NamedRuns {
            name: "bad".into(),
            paths: vec![a],
        },
        "friction",
    )
    .unwrap_err();
    assert!(format!("{e:#}").contains("a.json"), "{e:#}");
    let _ = std::fs::remove_dir_all(&dir);
}
