//! Tests of the observation module: golden fixtures from the independent numpy reference
//! (`tools/reference/observation_reference.py`), hand-computed cases, invariances and errors.

use std::f32::consts::FRAC_PI_2;

use glam::{Quat, Vec3};
use serde_json::Value;
use tasktokens_runtime::config::{BfmConfig, PoseInput, Skeleton};
use tasktokens_runtime::observation::{
    self_observation, task_encoder_input, write_flat_terrain, write_object_token,
    write_target_pose_token, write_text_token, BodyState, History, JointTarget, ObjectBox,
    PoseTarget, TargetPoseLayout, OBJECT_TOKEN_SIZE,
};

const TOL: f32 = 1e-5;

// ------------------------------------------------------------------ helpers

fn golden() -> Value {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/fixtures/observation/golden.json"
    );
    serde_json::from_str(&std::fs::read_to_string(path).expect("read golden.json"))
        .expect("parse golden.json")
}

fn floats(v: &Value) -> Vec<f32> {
    v.as_array()
        .expect("array")
        .iter()
        .map(|x| x.as_f64().expect("number") as f32)
        .collect()
}

fn bodies_from(v: &Value) -> Vec<BodyState> {
    v.as_array()
        .expect("bodies")
        .iter()
        .map(|row| {
            let r = floats(row);
            assert_eq!(r.len(), 13);
            BodyState {
                position: [r[0], r[1], r[2]],
                rotation: [r[3], r[4], r[5], r[6]],
                linear_velocity: [r[7], r[8], r[9]],
                angular_velocity: [r[10], r[11], r[12]],
            }
        })
        .collect()
}

fn max_abs_diff(a: &[f32], b: &[f32]) -> (f32, usize) {
    assert_eq!(a.len(), b.len(), "length mismatch");
    a.iter()
        .zip(b)
        .enumerate()
        .map(|(i, (x, y))| ((x - y).abs(), i))
        .fold((0.0, 0), |m, d| if d.0 > m.0 { d } else { m })
}

fn assert_close(what: &str, got: &[f32], want: &[f32], tol: f32) {
    let (d, i) = max_abs_diff(got, want);
    assert!(
        d <= tol,
        "{what}: max abs diff {d} at index {i} (got {}, want {})",
        got[i],
        want[i]
    );
}

fn quat(q: Quat) -> [f32; 4] {
    [q.x, q.y, q.z, q.w]
}

/// 24 bodies standing at the origin area, identity rotations, distinct offsets.
fn standing(yaw: f32) -> Vec<BodyState> {
    let h = Quat::from_rotation_z(yaw);
    (0..24)
        .map(|i| {
            let offset = Vec3::new(0.1 * i as f32, -0.05 * i as f32, 0.02 * i as f32);
            BodyState {
                position: (Vec3::new(0.5, -0.25, 0.9) + h * offset).to_array(),
                rotation: quat(h),
                linear_velocity: (h * Vec3::new(1.0, 0.5 * i as f32, -0.1)).to_array(),
                angular_velocity: (h * Vec3::new(0.0, 0.2, 0.3 * i as f32)).to_array(),
            }
        })
        .collect()
}

/// A pseudo-random pose (small LCG, no dependency).
fn random_pose(seed: u64) -> Vec<BodyState> {
    let mut s = seed
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    let mut next = move || {
        s = s
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((s >> 33) as f32 / (1u64 << 31) as f32) * 2.0 - 1.0
    };
    (0..24)
        .map(|_| {
            let q = Quat::from_xyzw(next(), next(), next(), next()).normalize();
            BodyState {
                position: [2.0 * next(), 2.0 * next(), 1.0 + 0.5 * next()],
                rotation: quat(q),
                linear_velocity: [2.0 * next(), 2.0 * next(), next()],
                angular_velocity: [3.0 * next(), 3.0 * next(), 3.0 * next()],
            }
        })
        .collect()
}

fn err_text<T: std::fmt::Debug>(r: tasktokens_runtime::Result<T>) -> String {
    r.expect_err("expected an error").to_string()
}

// ------------------------------------------------------------------ golden fixtures

#[test]
fn golden_self_observation() {
    let g = golden();
    let skeleton = Skeleton::smpl();
    let cases = g["self_observation"].as_array().unwrap();
    assert!(!cases.is_empty());
    for case in cases {
        let bodies = bodies_from(&case["bodies"]);
        let ground = case["ground_height"].as_f64().unwrap() as f32;
        let want = floats(&case["expected"]);
        let mut out = vec![0.0; skeleton.self_obs_size()];
        self_observation(&skeleton, &bodies, ground, &mut out).unwrap();
        assert_close(case["name"].as_str().unwrap(), &out, &want, TOL);
    }
}

#[test]
fn golden_history_tokens() {
    let g = golden();
    let pool: Vec<Vec<BodyState>> = g["history"]["pool"]
        .as_array()
        .unwrap()
        .iter()
        .map(bodies_from)
        .collect();
    for case in g["history"]["cases"].as_array().unwrap() {
        let frames = case["frames"].as_u64().unwrap() as usize;
        let stride = case["stride"].as_u64().unwrap() as usize;
        let count = case["count"].as_u64().unwrap() as usize;
        let dt = case["control_dt"].as_f64().unwrap() as f32;
        let mut h = History::new(24, frames, stride, count, dt).unwrap();
        h.reset(&pool[case["reset"].as_u64().unwrap() as usize])
            .unwrap();
        let pushes: Vec<usize> = case["pushes"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_u64().unwrap() as usize)
            .collect();
        let mut done = 0;
        for snap in case["snapshots"].as_array().unwrap() {
            let upto = snap["after_pushes"].as_u64().unwrap() as usize;
            for &p in &pushes[done..upto] {
                h.push(&pool[p]).unwrap();
            }
            done = upto;
            let current = &pool[snap["current"].as_u64().unwrap() as usize];
            let want = floats(&snap["expected"]);
            let mut out = vec![0.0; h.output_size()];
            assert_eq!(out.len(), want.len());
            h.write_tokens(current, &mut out).unwrap();
            assert_close(
                &format!("history {frames}/{stride}/{count} after {upto} pushes"),
                &out,
                &want,
                TOL,
            );
        }
    }
}

#[test]
fn golden_target_pose_tokens() {
    let g = golden();
    let skeleton = Skeleton::smpl();
    let layout = TargetPoseLayout::new(&skeleton).unwrap();
    let current = bodies_from(&g["target_pose"]["current"]);
    let opt3 = |v: &Value| (!v.is_null()).then(|| floats(v).try_into().unwrap());
    let opt4 = |v: &Value| (!v.is_null()).then(|| floats(v).try_into().unwrap());
    for (k, case) in g["target_pose"]["cases"]
        .as_array()
        .unwrap()
        .iter()
        .enumerate()
    {
        let joints: Vec<JointTarget> = case["bodies"]
            .as_array()
            .unwrap()
            .iter()
            .map(|b| JointTarget {
                body: b["body"].as_u64().unwrap() as usize,
                position: opt3(&b["position"]),
                rotation: opt4(&b["rotation"]),
            })
            .collect();
        let target = PoseTarget {
            time_offset: case["time_offset"].as_f64().unwrap() as f32,
            bodies: &joints,
            root_heading: case["root_heading"].as_f64().map(|v| v as f32),
            root_velocity: (!case["root_velocity"].is_null())
                .then(|| floats(&case["root_velocity"]).try_into().unwrap()),
        };
        let mut out = vec![0.0; skeleton.target_pose_size()];
        let visible = layout.write(&current, &target, &mut out).unwrap();
        assert_eq!(
            visible,
            case["visible"].as_bool().unwrap(),
            "case {k} visibility"
        );
        assert_close(
            &format!("target pose case {k}"),
            &out,
            &floats(&case["expected"]),
            TOL,
        );
    }
}

#[test]
fn golden_object_token() {
    let g = golden();
    let o = &g["object"];
    let current = bodies_from(&o["current"]);
    let object = ObjectBox {
        position: floats(&o["position"]).try_into().unwrap(),
        rotation: floats(&o["rotation"]).try_into().unwrap(),
        half_extents: floats(&o["half_extents"]).try_into().unwrap(),
        class: o["class"].as_u64().unwrap() as usize,
    };
    let mut out = [0.0; OBJECT_TOKEN_SIZE];
    write_object_token(&current, &object, &mut out).unwrap();
    assert_close("object token", &out, &floats(&o["expected"]), TOL);
}

// ------------------------------------------------------------------ hand-computed cases

/// Hand-computed expectation of the standing pose: offsets rotated back by the yaw are the raw
/// offsets, all rotations are identity, velocities are the unrotated ones.
fn standing_expected() -> Vec<f32> {
    let mut e = vec![0.9 - 0.1];
    for i in 1..24 {
        e.extend([0.1 * i as f32, -0.05 * i as f32, 0.02 * i as f32]);
    }
    for _ in 0..24 {
        e.extend([1.0, 0.0, 0.0, 0.0, 0.0, 1.0]);
    }
    for i in 0..24 {
        e.extend([1.0, 0.5 * i as f32, -0.1]);
    }
    for i in 0..24 {
        e.extend([0.0, 0.2, 0.3 * i as f32]);
    }
    e
}

#[test]
fn identity_pose_at_yaw_0() {
    let skeleton = Skeleton::smpl();
    let mut out = vec![f32::NAN; 358];
    self_observation(&skeleton, &standing(0.0), 0.1, &mut out).unwrap();
    assert_close("yaw 0", &out, &standing_expected(), 1e-6);
}

#[test]
fn identity_pose_at_yaw_90() {
    let skeleton = Skeleton::smpl();
    let mut out = vec![f32::NAN; 358];
    self_observation(&skeleton, &standing(FRAC_PI_2), 0.1, &mut out).unwrap();
    assert_close("yaw 90", &out, &standing_expected(), 1e-6);

    // And spelled out without the helper: root yawed 90 deg, a body 1 m along world +x is 1 m
    // to the character's right (heading-frame -y); a world +x velocity likewise.
    let mut bodies = standing(0.0);
    let yaw90 = quat(Quat::from_rotation_z(FRAC_PI_2));
    for b in bodies.iter_mut() {
        *b = BodyState {
            position: [0.0, 0.0, 1.0],
            rotation: yaw90,
            linear_velocity: [1.0, 0.0, 0.0],
            angular_velocity: [0.0, 0.0, 2.0],
        };
    }
    bodies[1].position = [1.0, 0.0, 1.0];
    bodies[2].rotation = [0.0, 0.0, 0.0, 1.0]; // identity in the world = yaw -90 in the heading frame
    self_observation(&skeleton, &bodies, 0.0, &mut out).unwrap();
    assert!((out[0] - 1.0).abs() < 1e-6);
    assert_close("body 1 position", &out[1..4], &[0.0, -1.0, 0.0], 1e-6);
    let rot = 1 + 69;
    assert_close(
        "root 6-D",
        &out[rot..rot + 6],
        &[1.0, 0.0, 0.0, 0.0, 0.0, 1.0],
        1e-6,
    );
    assert_close(
        "body 2 6-D",
        &out[rot + 12..rot + 18],
        &[0.0, -1.0, 0.0, 0.0, 0.0, 1.0],
        1e-6,
    );
    let lin = rot + 144;
    assert_close("root lin vel", &out[lin..lin + 3], &[0.0, -1.0, 0.0], 1e-6);
    let ang = lin + 72;
    assert_close("root ang vel", &out[ang..ang + 3], &[0.0, 0.0, 2.0], 1e-6);
}

#[test]
fn self_observation_is_heading_invariant() {
    let skeleton = Skeleton::smpl();
    for seed in 0..5u64 {
        let pose = random_pose(seed);
        let mut base = vec![0.0; 358];
        self_observation(&skeleton, &pose, 0.05, &mut base).unwrap();
        for &angle in &[0.3f32, 1.7, -2.9, 3.1] {
            let r = Quat::from_rotation_z(angle);
            let shift = Vec3::new(3.0, -7.0, 0.0);
            let moved: Vec<BodyState> = pose
                .iter()
                .map(|b| BodyState {
                    position: (r * Vec3::from(b.position) + shift).to_array(),
                    rotation: quat(r * Quat::from_array(b.rotation)),
                    linear_velocity: (r * Vec3::from(b.linear_velocity)).to_array(),
                    angular_velocity: (r * Vec3::from(b.angular_velocity)).to_array(),
                })
                .collect();
            let mut out = vec![0.0; 358];
            self_observation(&skeleton, &moved, 0.05, &mut out).unwrap();
            assert_close(&format!("seed {seed} angle {angle}"), &out, &base, TOL);
        }
    }
}

/// Frame pushed at step `s` (1-based): body `b` at `(100 s + 10 b, 100 s + 10 b + 1, ...+2)`,
/// rotated about z by `0.1 s + 0.01 b`.
fn marked_frame(s: usize) -> Vec<BodyState> {
    (0..2)
        .map(|b| {
            let v = (100 * s + 10 * b) as f32;
            BodyState {
                position: [v, v + 1.0, v + 2.0],
                rotation: quat(Quat::from_rotation_z(0.1 * s as f32 + 0.01 * b as f32)),
                ..Default::default()
            }
        })
        .collect()
}

#[test]
fn history_layout_quirk() {
    // 2 bodies, 3 tokens at stride 2 from 6 frames: 9n = 18, and the 3 x 3n = 18 positions fill
    // exactly row 0; rows 1 and 2 hold the 3 x 6n = 36 rotation values.
    let dt = 0.5;
    let mut h = History::new(2, 6, 2, 3, dt).unwrap();
    assert_eq!(h.token_size(), 19);
    h.reset(&marked_frame(0)).unwrap();
    for s in 1..=8 {
        h.push(&marked_frame(s)).unwrap();
    }
    // The current pose: root at the origin, identity rotation, so tokens show the raw values.
    let current = vec![
        BodyState {
            rotation: [0.0, 0.0, 0.0, 1.0],
            ..Default::default()
        };
        2
    ];
    let mut out = vec![f32::NAN; 3 * 19];
    h.write_tokens(&current, &mut out).unwrap();

    // Token i uses the frame 1 + 2 i steps ago: steps 8, 6, 4.
    let steps = [8usize, 6, 4];
    let mut row0 = Vec::new();
    for &s in &steps {
        for b in 0..2 {
            let v = (100 * s + 10 * b) as f32;
            row0.extend([v, v + 1.0, v + 2.0]);
        }
    }
    let mut rots = Vec::new();
    for &s in &steps {
        for b in 0..2 {
            let a = 0.1 * s as f32 + 0.01 * b as f32;
            rots.extend([a.cos(), a.sin(), 0.0, 0.0, 0.0, 1.0]);
        }
    }
    assert_close("row 0 = all positions", &out[0..18], &row0, 1e-4);
    assert_close(
        "row 1 = rotations of step 8 and step 6 body 0",
        &out[19..37],
        &rots[0..18],
        1e-6,
    );
    assert_close(
        "row 2 = rotations of step 6 body 1 and step 4",
        &out[38..56],
        &rots[18..36],
        1e-6,
    );
    // Spot checks on where individual values come from.
    assert_eq!(out[3], 810.0); // row 0: step 8, body 1, x
    assert_eq!(out[6], 600.0); // row 0: step 6, body 0, x
    assert!((out[19 + 12] - (0.6f32).cos()).abs() < 1e-6); // row 1 col 12: step 6 body 0 tangent x
    assert!((out[38] - (0.61f32).cos()).abs() < 1e-6); // row 2 col 0: step 6 body 1 tangent x
                                                       // Time offsets (1 + stride i) dt.
    assert_eq!([out[18], out[37], out[56]], [0.5, 1.5, 2.5]);
}

#[test]
fn history_relative_to_current_heading() {
    // One body, one token; the past frame is 1 m ahead along world +y, the current root faces +y.
    let mut h = History::new(1, 1, 1, 1, 0.1).unwrap();
    h.reset(&[BodyState {
        position: [0.0, 1.0, 0.5],
        rotation: quat(Quat::from_rotation_z(FRAC_PI_2)),
        ..Default::default()
    }])
    .unwrap();
    let current = [BodyState {
        position: [0.0, 0.0, 0.5],
        rotation: quat(Quat::from_rotation_z(FRAC_PI_2)),
        ..Default::default()
    }];
    let mut out = [0.0; 10];
    h.write_tokens(&current, &mut out).unwrap();
    assert_close(
        "token",
        &out,
        &[1.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.1],
        1e-6,
    );
}

#[test]
fn history_from_v1_config_and_save_restore() {
    let config = BfmConfig::masked_mimic_v1();
    let mut h = History::from_config(&config).unwrap();
    assert_eq!(
        (h.frames(), h.stride(), h.token_count(), h.token_size()),
        (120, 8, 15, 217)
    );
    h.reset(&random_pose(1)).unwrap();
    for s in 0..133 {
        h.push(&random_pose(10 + s)).unwrap();
    }
    let saved: Vec<f32> = h.raw_frames().to_vec();
    let cursor = h.cursor();
    assert_eq!(saved.len(), 120 * 24 * 7);
    assert_eq!(cursor, 133 % 120);

    let mut restored = History::from_config(&config).unwrap();
    assert_eq!(h.valid_frames(), 120);
    restored.load(&saved, cursor, h.valid_frames()).unwrap();
    assert_eq!(restored, h);
    let current = random_pose(999);
    let mut a = vec![0.0; 15 * 217];
    let mut b = vec![1.0; 15 * 217];
    h.write_tokens(&current, &mut a).unwrap();
    restored.write_tokens(&current, &mut b).unwrap();
    assert!(a == b, "restored history writes different tokens");
    assert_eq!(h.frame(1).unwrap(), restored.frame(1).unwrap());
    // The latest pushed frame is "1 ago".
    assert_eq!(h.frame(1).unwrap()[..3], random_pose(10 + 132)[0].position);

    // Bad loads leave the history untouched.
    let before = restored.clone();
    assert!(err_text(restored.load(&saved[1..], 0, 0)).contains("`frames`"));
    assert!(err_text(restored.load(&saved, 120, 0)).contains("`cursor`"));
    assert!(err_text(restored.load(&saved, 0, 121)).contains("`valid`"));
    let mut bad = saved.clone();
    bad[3..7].copy_from_slice(&[0.0; 4]);
    assert!(err_text(restored.load(&bad, 0, 0)).contains("rotation"));
    assert_eq!(restored, before);
}

#[test]
fn target_pose_hand_computed() {
    let skeleton = Skeleton::smpl();
    let layout = TargetPoseLayout::new(&skeleton).unwrap();
    assert_eq!(layout.conditioning_indices(), &[3, 7, 0, 13, 18, 23]);
    // Current: every body at the origin area, facing +y (yaw 90).
    let yaw90 = Quat::from_rotation_z(FRAC_PI_2);
    let mut current = vec![
        BodyState {
            position: [1.0, 2.0, 0.9],
            rotation: quat(yaw90),
            ..Default::default()
        };
        24
    ];
    current[23].position = [1.0, 2.0, 1.2]; // R_Hand
    let joints = [JointTarget {
        body: 23,
        position: Some([1.0, 3.0, 1.2]), // 1 m further along +y = straight ahead
        rotation: Some([0.0, 0.0, 0.0, 1.0]), // world identity
    }];
    let target = PoseTarget {
        time_offset: 0.5,
        bodies: &joints,
        root_heading: Some(std::f32::consts::PI), // facing -x: 90 deg left of now
        root_velocity: Some([0.0, 2.0]),          // 2 m/s straight ahead
    };
    let mut out = vec![f32::NAN; 184];
    assert!(write_target_pose_token(&layout, &current, &target, &mut out).unwrap());

    let mut want = vec![0.0; 184];
    // R_Hand is the 6th entry (index 5).
    let e = 5 * 26;
    want[e..e + 3].copy_from_slice(&[1.0, 0.0, 0.0]); // target - hand, heading frame
    want[e + 6..e + 9].copy_from_slice(&[1.0, 0.0, 0.3]); // target - root, heading frame
    want[e + 12] = 1.0;
    // q_current^-1 * identity = yaw -90; heading^-1 * identity = yaw -90.
    want[e + 13..e + 19].copy_from_slice(&[0.0, -1.0, 0.0, 0.0, 0.0, 1.0]);
    want[e + 19..e + 25].copy_from_slice(&[0.0, -1.0, 0.0, 0.0, 0.0, 1.0]);
    want[e + 25] = 1.0;
    // Pseudo-body: relative heading +90 deg twice; velocity (2, 0, 0), zeros, twice.
    let p = 6 * 26;
    want[p..p + 6].copy_from_slice(&[0.0, 1.0, 0.0, 0.0, 0.0, 1.0]);
    want[p + 6..p + 12].copy_from_slice(&[0.0, 1.0, 0.0, 0.0, 0.0, 1.0]);
    want[p + 12] = 1.0;
    want[p + 13..p + 16].copy_from_slice(&[2.0, 0.0, 0.0]);
    want[p + 19..p + 22].copy_from_slice(&[2.0, 0.0, 0.0]);
    want[p + 25] = 1.0;
    want[182] = 0.5;
    want[183] = 1.0;
    assert_close("target pose", &out, &want, 1e-6);

    // Nothing set: invisible, features zero, tail kept.
    let empty = PoseTarget {
        time_offset: 0.25,
        ..Default::default()
    };
    assert!(empty.is_empty());
    assert!(!write_target_pose_token(&layout, &current, &empty, &mut out).unwrap());
    assert!(out[..182].iter().all(|&v| v == 0.0));
    assert_eq!(&out[182..], &[0.25, 1.0]);
}

#[test]
fn small_token_inputs() {
    // The input for task observation [1, 2, 3] with head body 13.
    let input = |bodies: &[BodyState], pose: PoseInput| {
        let mut out = vec![0.0; 3 + pose.size()];
        task_encoder_input(&[1.0, 2.0, 3.0], bodies, 13, pose, &mut out).unwrap();
        out
    };
    let bodies = standing(0.3);
    let out = input(&bodies, PoseInput::RootHeadCoords);
    assert_eq!(&out[..3], &[1.0, 2.0, 3.0]);
    assert_eq!(&out[3..6], &bodies[0].position);
    assert_eq!(&out[6..9], &bodies[13].position);
    assert_eq!(
        input(&bodies, PoseInput::RootHeadHeights),
        [1.0, 2.0, 3.0, bodies[0].position[2], bodies[13].position[2]]
    );
    // Heading coordinates: the root's height, then the head's offset from the root in the
    // root's heading frame, the same at every yaw (body 13 sits at (1.3, -0.65, 0.26)).
    for yaw in [0.3f32, -2.0, 3.0] {
        let local = input(&standing(yaw), PoseInput::HeadingCoords);
        let expected = [1.0, 2.0, 3.0, 0.9, 1.3, -0.65, 0.26];
        assert_eq!(local.len(), expected.len());
        for (a, b) in local.iter().zip(expected) {
            assert!((a - b).abs() < 1e-5, "yaw {yaw}: {local:?}");
        }
    }
    assert_eq!(
        PoseInput::parse("root_head_heights"),
        Some(PoseInput::RootHeadHeights)
    );
    assert_eq!(PoseInput::parse("elbows"), None);

    let emb: Vec<f32> = (0..512).map(|i| i as f32 * 0.01).collect();
    let mut text = vec![0.0; 512];
    write_text_token(&emb, &mut text).unwrap();
    assert_eq!(text, emb);

    let mut terrain = vec![0.0; 256];
    write_flat_terrain(&bodies, 0.4, &mut terrain).unwrap();
    assert!(terrain.iter().all(|&v| (v - 0.5).abs() < 1e-6));

    // An axis-aligned unit box 2 m ahead of a character at yaw 0, class 0.
    let at_origin = vec![
        BodyState {
            rotation: [0.0, 0.0, 0.0, 1.0],
            ..Default::default()
        };
        24
    ];
    let object = ObjectBox {
        position: [2.0, 0.0, 0.5],
        rotation: [0.0, 0.0, 0.0, 1.0],
        half_extents: [0.5, 0.5, 0.5],
        class: 0,
    };
    let mut tok = [0.0; OBJECT_TOKEN_SIZE];
    write_object_token(&at_origin, &object, &mut tok).unwrap();
    assert_eq!(&tok[0..3], &[1.5, -0.5, 0.0]); // corner 0: (-,-,-)
    assert_eq!(&tok[21..24], &[2.5, 0.5, 1.0]); // corner 7: (+,+,+)
    assert_eq!(&tok[24..30], &[1.0, 0.0, 0.0, 0.0, 0.0, 1.0]);
    assert_eq!(&tok[30..], &[1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
}

// ------------------------------------------------------------------ errors

#[test]
fn errors_name_the_argument() {
    let skeleton = Skeleton::smpl();
    let pose = standing(0.0);
    let mut out = vec![0.0; 358];

    let e = err_text(self_observation(&skeleton, &pose, 0.0, &mut out[..100]));
    assert!(
        e.contains("`out`") && e.contains("358") && e.contains("100"),
        "{e}"
    );
    let e = err_text(self_observation(&skeleton, &pose[..23], 0.0, &mut out));
    assert!(
        e.contains("`bodies`") && e.contains("24") && e.contains("23"),
        "{e}"
    );
    let e = err_text(self_observation(&skeleton, &pose, f32::NAN, &mut out));
    assert!(e.contains("`ground_height`"), "{e}");
    let mut bad = pose.clone();
    bad[5].position[1] = f32::INFINITY;
    let e = err_text(self_observation(&skeleton, &bad, 0.0, &mut out));
    assert!(
        e.contains("`bodies`") && e.contains("body 5") && e.contains("position"),
        "{e}"
    );
    let mut bad = pose.clone();
    bad[7].rotation = [0.0; 4];
    let e = err_text(self_observation(&skeleton, &bad, 0.0, &mut out));
    assert!(
        e.contains("`bodies`") && e.contains("body 7") && e.contains("rotation"),
        "{e}"
    );
    let mut bad = pose.clone();
    bad[2].angular_velocity[0] = f32::NAN;
    let e = err_text(self_observation(&skeleton, &bad, 0.0, &mut out));
    assert!(e.contains("angular velocity"), "{e}");

    // History.
    let e = err_text(History::new(24, 100, 8, 15, 1.0 / 30.0));
    assert!(e.contains("`frames`") && e.contains("113"), "{e}");
    let e = err_text(History::new(24, 120, 8, 15, 0.0));
    assert!(e.contains("`control_dt`"), "{e}");
    let mut h = History::new(24, 120, 8, 15, 1.0 / 30.0).unwrap();
    let e = err_text(h.push(&pose[..3]));
    assert!(e.contains("`bodies`") && e.contains("3"), "{e}");
    let e = err_text(h.write_tokens(&pose, &mut out));
    assert!(
        e.contains("`out`") && e.contains("3255") && e.contains("358"),
        "{e}"
    );
    let e = err_text(h.write_tokens(&pose[..1], &mut vec![0.0; 3255]));
    assert!(e.contains("`current`"), "{e}");

    // Target pose.
    let layout = TargetPoseLayout::new(&skeleton).unwrap();
    let mut tok = vec![0.0; 184];
    let knee = [JointTarget {
        body: 2,
        position: Some([0.0, 0.0, 0.5]),
        rotation: None,
    }];
    let t = PoseTarget {
        time_offset: 0.1,
        bodies: &knee,
        ..Default::default()
    };
    let e = err_text(write_target_pose_token(&layout, &pose, &t, &mut tok));
    assert!(e.contains("`target.bodies`") && e.contains("L_Knee"), "{e}");
    let twice = [JointTarget::default(), JointTarget::default()]; // Pelvis twice
    let t = PoseTarget {
        time_offset: 0.1,
        bodies: &twice,
        ..Default::default()
    };
    let e = err_text(write_target_pose_token(&layout, &pose, &t, &mut tok));
    assert!(e.contains("Pelvis") && e.contains("more than once"), "{e}");
    let zero_rot = [JointTarget {
        body: 13,
        position: None,
        rotation: Some([0.0; 4]),
    }];
    let t = PoseTarget {
        time_offset: 0.1,
        bodies: &zero_rot,
        ..Default::default()
    };
    let e = err_text(write_target_pose_token(&layout, &pose, &t, &mut tok));
    assert!(e.contains("`target.bodies`") && e.contains("Head"), "{e}");
    let t = PoseTarget {
        time_offset: f32::NAN,
        ..Default::default()
    };
    let e = err_text(write_target_pose_token(&layout, &pose, &t, &mut tok));
    assert!(e.contains("`target.time_offset`"), "{e}");
    let t = PoseTarget::default();
    let e = err_text(write_target_pose_token(&layout, &pose, &t, &mut tok[..183]));
    assert!(e.contains("`out`") && e.contains("184"), "{e}");

    // Small inputs.
    let e = err_text(write_text_token(&[0.0; 511], &mut vec![0.0; 512]));
    assert!(
        e.contains("`embedding`") && e.contains("512") && e.contains("511"),
        "{e}"
    );
    let e = err_text(write_text_token(&[f32::NAN; 4], &mut [0.0; 4]));
    assert!(e.contains("`embedding`"), "{e}");
    let coords = PoseInput::RootHeadCoords;
    let e = err_text(task_encoder_input(
        &[0.0; 3],
        &pose,
        24,
        coords,
        &mut [0.0; 9],
    ));
    assert!(e.contains("`head_index`"), "{e}");
    let e = err_text(task_encoder_input(
        &[0.0; 3],
        &pose,
        13,
        coords,
        &mut [0.0; 8],
    ));
    assert!(e.contains("`out`") && e.contains("9"), "{e}");
    let object = ObjectBox {
        rotation: [0.0, 0.0, 0.0, 1.0],
        class: 7,
        ..Default::default()
    };
    let e = err_text(write_object_token(
        &pose,
        &object,
        &mut [0.0; OBJECT_TOKEN_SIZE],
    ));
    assert!(e.contains("`object.class`"), "{e}");
}
