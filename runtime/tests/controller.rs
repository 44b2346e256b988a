//! The controller: task switching, prompts, sampling, batching and error atomicity.

mod common;

use tasktokens_runtime::controller::{
    CharacterId, CharacterInput, Controller, HistoryMasking, Prompt, PromptTarget, TaskId,
};
use tasktokens_runtime::format::{Weight, WeightData};
use tasktokens_runtime::observation::{BodyState, History, JointTarget};
use tasktokens_runtime::{BfmFile, TaskEncoderFile};

fn fixture() -> (BfmFile, TaskEncoderFile) {
    common::fixture("a")
}

/// A second encoder for the same BFM: the first with its weights scaled and shifted.
fn other_encoder(enc: &TaskEncoderFile, name: &str) -> TaskEncoderFile {
    let mut e = enc.clone();
    e.config.task = name.into();
    let mut w = e.weights.clone();
    let names: Vec<String> = w.iter().map(|(n, _)| n.to_string()).collect();
    for n in names.iter().filter(|n| n.starts_with("mlp.")) {
        let old = w.get(n).unwrap().clone();
        let vals: Vec<f32> = old
            .values()
            .unwrap()
            .iter()
            .enumerate()
            .map(|(i, v)| -1.3 * v + 0.01 * (i % 7) as f32)
            .collect();
        w.insert(
            n.clone(),
            Weight {
                shape: old.shape.clone(),
                data: WeightData::Float {
                    values: vals,
                    storage: tasktokens_runtime::format::StorageType::F32,
                },
            },
        );
    }
    TaskEncoderFile::new(e.config, w).unwrap()
}

/// A plausible pose of the 5-body test skeleton at time step `t`, walking along +x.
fn pose(t: usize, shift: f32) -> Vec<BodyState> {
    let x = 0.05 * t as f32 + shift;
    let yaw = 0.1 * (t as f32 * 0.3).sin();
    let q = [0.0, 0.0, (yaw / 2.0).sin(), (yaw / 2.0).cos()];
    let offsets = [
        [0.0, 0.0, 0.9],
        [0.0, 0.1, 0.1],
        [0.0, -0.1, 0.1],
        [0.0, 0.0, 1.6],
        [0.3, -0.2, 1.0],
    ];
    offsets
        .iter()
        .enumerate()
        .map(|(i, o)| BodyState {
            position: [x + o[0], o[1], o[2] + 0.01 * ((t + i) as f32).sin()],
            rotation: q,
            linear_velocity: [1.5, 0.1 * i as f32, 0.0],
            angular_velocity: [0.0, 0.0, 0.2 * (t as f32).cos()],
        })
        .collect()
}

const TASK_OBS: [f32; 1] = [0.7];

struct Rig {
    ctl: Controller,
    a: TaskId,
    b: TaskId,
}

fn rig() -> Rig {
    let (bfm, enc) = fixture();
    let mut ctl = Controller::new(bfm).unwrap();
    let a = ctl.add_task(&enc).unwrap();
    let b = ctl.add_task(&other_encoder(&enc, "b")).unwrap();
    Rig { ctl, a, b }
}

fn step_one(ctl: &mut Controller, id: CharacterId, t: usize, task_obs: &[f32]) -> Vec<f32> {
    let bodies = pose(t, 0.0);
    let mut mu = vec![0.0; ctl.bfm().config.action_size];
    ctl.step(
        &[CharacterInput {
            id,
            bodies: &bodies,
            ground_height: 0.0,
            task_obs,
        }],
        &mut mu,
        None,
    )
    .unwrap();
    mu
}

#[test]
fn task_switch_takes_effect_on_the_next_step() {
    let mut r = rig();
    let mut reference = rig();
    let id = r.ctl.add_character(&pose(0, 0.0), 1).unwrap();
    let rid = reference.ctl.add_character(&pose(0, 0.0), 1).unwrap();
    r.ctl.set_task(id, Some(r.a)).unwrap();
    reference.ctl.set_task(rid, Some(reference.b)).unwrap();
    let mut before = Vec::new();
    for t in 0..6 {
        before.push(step_one(&mut r.ctl, id, t, &TASK_OBS));
        let other = step_one(&mut reference.ctl, rid, t, &TASK_OBS);
        assert_ne!(before[t], other, "tasks a and b must act differently");
    }
    r.ctl.set_task(id, Some(r.b)).unwrap();
    assert_eq!(r.ctl.active_task(id).unwrap(), Some(r.b));
    // After the switch the character acts exactly as one that had task b all along (the history
    // does not depend on the task).
    for t in 6..9 {
        let switched = step_one(&mut r.ctl, id, t, &TASK_OBS);
        let always_b = step_one(&mut reference.ctl, rid, t, &TASK_OBS);
        assert_eq!(switched, always_b);
    }
    r.ctl.set_task(id, None).unwrap();
    let none = step_one(&mut r.ctl, id, 9, &[]);
    assert_ne!(none, step_one(&mut reference.ctl, rid, 9, &TASK_OBS));
}

#[test]
fn batched_step_equals_one_character_at_a_time_bit_for_bit() {
    let mut batched = rig();
    let mut single = rig();
    let ids: Vec<CharacterId> = (0..3)
        .map(|i| batched.ctl.add_character(&pose(0, i as f32), i).unwrap())
        .collect();
    let sids: Vec<CharacterId> = (0..3)
        .map(|i| single.ctl.add_character(&pose(0, i as f32), i).unwrap())
        .collect();
    let tasks = [Some(batched.a), None, Some(batched.b)];
    for (k, t) in tasks.iter().enumerate() {
        batched.ctl.set_task(ids[k], *t).unwrap();
        single.ctl.set_task(sids[k], *t).unwrap();
    }
    let a = batched.ctl.bfm().config.action_size;
    for t in 0..4 {
        let poses: Vec<Vec<BodyState>> = (0..3).map(|i| pose(t, i as f32)).collect();
        let obs = |k: usize| {
            if tasks[k].is_some() {
                &TASK_OBS[..]
            } else {
                &[][..]
            }
        };
        let inputs: Vec<CharacterInput> = (0..3)
            .map(|k| CharacterInput {
                id: ids[k],
                bodies: &poses[k],
                ground_height: 0.0,
                task_obs: obs(k),
            })
            .collect();
        let mut mu = vec![0.0; 3 * a];
        batched.ctl.step(&inputs, &mut mu, None).unwrap();
        for k in 0..3 {
            let mut one = vec![0.0; a];
            let inp = CharacterInput {
                id: sids[k],
                bodies: &poses[k],
                ground_height: 0.0,
                task_obs: obs(k),
            };
            single.ctl.step(&[inp], &mut one, None).unwrap();
            assert_eq!(
                &mu[k * a..(k + 1) * a],
                &one[..],
                "step {t} character {k}: batched and single steps differ"
            );
        }
    }
}

#[test]
fn sampled_actions_follow_the_fixed_sigma_and_the_seed() {
    let mut r1 = rig();
    let mut r2 = rig();
    let id1 = r1.ctl.add_character(&pose(0, 0.0), 42).unwrap();
    let id2 = r2.ctl.add_character(&pose(0, 0.0), 42).unwrap();
    let a = r1.ctl.bfm().config.action_size;
    let (mut dev, mut dev2, mut n) = (0.0f64, 0.0f64, 0usize);
    for t in 0..50 {
        let bodies = pose(t, 0.0);
        let (mut mu1, mut s1, mut mu2, mut s2) =
            (vec![0.0; a], vec![0.0; a], vec![0.0; a], vec![0.0; a]);
        let inp1 = CharacterInput {
            id: id1,
            bodies: &bodies,
            ground_height: 0.0,
            task_obs: &[],
        };
        let inp2 = CharacterInput { id: id2, ..inp1 };
        r1.ctl.step(&[inp1], &mut mu1, Some(&mut s1)).unwrap();
        r2.ctl.step(&[inp2], &mut mu2, Some(&mut s2)).unwrap();
        assert_eq!(s1, s2, "same seed, same samples");
        for j in 0..a {
            let d = (s1[j] - mu1[j]) as f64;
            dev += d;
            dev2 += d * d;
            n += 1;
        }
    }
    let sigma = (-2.9f64).exp();
    let mean = dev / n as f64;
    let std = (dev2 / n as f64 - mean * mean).sqrt();
    assert!(
        mean.abs() < 3.0 * sigma / (n as f64).sqrt() + 1e-4,
        "mean deviation {mean}"
    );
    assert!(
        (std / sigma - 1.0).abs() < 0.1,
        "sample std {std} vs sigma {sigma}"
    );
}

#[test]
fn prompts_change_the_action_and_are_validated() {
    let mut r = rig();
    let id = r.ctl.add_character(&pose(0, 0.0), 0).unwrap();
    let mut reference = rig();
    let rid = reference.ctl.add_character(&pose(0, 0.0), 0).unwrap();
    let head = r.ctl.bfm().config.skeleton.body_index("Head").unwrap();
    let prompt = Prompt {
        targets: vec![PromptTarget {
            time_offset: 1.0,
            bodies: vec![JointTarget {
                body: head,
                position: Some([1.0, 0.0, 1.6]),
                rotation: None,
            }],
            root_heading: Some(0.5),
            root_velocity: Some([1.0, 0.0]),
        }],
        text: Some(vec![0.1; 16]),
    };
    r.ctl.set_prompt(id, prompt.clone()).unwrap();
    assert_ne!(
        step_one(&mut r.ctl, id, 0, &[]),
        step_one(&mut reference.ctl, rid, 0, &[])
    );

    let too_many = Prompt {
        targets: vec![PromptTarget::default(); 4],
        text: None,
    };
    let e = r.ctl.set_prompt(id, too_many).unwrap_err().to_string();
    assert!(
        e.contains("prompt.targets") && e.contains("3 target-pose tokens"),
        "{e}"
    );
    let bad_text = Prompt {
        targets: vec![],
        text: Some(vec![0.0; 5]),
    };
    let e = r.ctl.set_prompt(id, bad_text).unwrap_err().to_string();
    assert!(
        e.contains("prompt.text") && e.contains("expected 16"),
        "{e}"
    );
    // A target on a body that is not a conditioning body is refused when set, naming the body
    // (so that no later step can fail on it).
    let not_conditioning = Prompt {
        targets: vec![PromptTarget {
            time_offset: 0.1,
            bodies: vec![JointTarget {
                body: 2,
                position: Some([0.0; 3]),
                rotation: None,
            }],
            ..Default::default()
        }],
        text: None,
    };
    let e = r
        .ctl
        .set_prompt(id, not_conditioning)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("R_Ankle") && e.contains("prompt.targets[0]"),
        "{e}"
    );
}

#[test]
fn a_failed_step_changes_nothing() {
    let mut r = rig();
    let mut reference = rig();
    let id = r.ctl.add_character(&pose(0, 0.0), 3).unwrap();
    let other = r.ctl.add_character(&pose(0, 1.0), 4).unwrap();
    let rid = reference.ctl.add_character(&pose(0, 0.0), 3).unwrap();
    r.ctl.set_task(other, Some(r.a)).unwrap();
    step_one(&mut r.ctl, id, 0, &[]);
    step_one(&mut reference.ctl, rid, 0, &[]);
    // Character `other` has a task but gets the wrong number of task values: the whole step fails
    // and `id`'s history must not advance.
    let (b0, b1) = (pose(1, 0.0), pose(1, 1.0));
    let mut mu = vec![9.0; 24];
    let err = r
        .ctl
        .step(
            &[
                CharacterInput {
                    id,
                    bodies: &b0,
                    ground_height: 0.0,
                    task_obs: &[],
                },
                CharacterInput {
                    id: other,
                    bodies: &b1,
                    ground_height: 0.0,
                    task_obs: &[1.0, 2.0],
                },
            ],
            &mut mu,
            None,
        )
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("task_obs") && err.contains("takes 1 values, found 2"),
        "{err}"
    );
    assert!(
        mu.iter().all(|v| *v == 9.0),
        "outputs were written by a failed step"
    );
    assert_eq!(
        step_one(&mut r.ctl, id, 1, &[]),
        step_one(&mut reference.ctl, rid, 1, &[])
    );
}

#[test]
fn misuse_is_reported_with_the_argument_name() {
    let mut r = rig();
    let id = r.ctl.add_character(&pose(0, 0.0), 0).unwrap();
    let bodies = pose(0, 0.0);
    let inp = CharacterInput {
        id,
        bodies: &bodies,
        ground_height: 0.0,
        task_obs: &[],
    };
    let mut mu = vec![0.0; 12];
    let e = r
        .ctl
        .step(&[inp, inp], &mut [0.0; 24], None)
        .unwrap_err()
        .to_string();
    assert!(e.contains("appears twice"), "{e}");
    let e = r
        .ctl
        .step(&[inp], &mut [0.0; 5], None)
        .unwrap_err()
        .to_string();
    assert!(e.contains("means") && e.contains("expected 12"), "{e}");
    let e = r.ctl.set_task(id, Some(TaskId(9))).unwrap_err().to_string();
    assert!(e.contains("task") && e.contains("no task 9"), "{e}");
    let e = r
        .ctl
        .step(
            &[CharacterInput {
                task_obs: &[1.0],
                ..inp
            }],
            &mut mu,
            None,
        )
        .unwrap_err()
        .to_string();
    assert!(e.contains("no active task"), "{e}");
    r.ctl.remove_character(id).unwrap();
    let e = r.ctl.step(&[inp], &mut mu, None).unwrap_err().to_string();
    assert!(e.contains("no character 0"), "{e}");
    let short = &bodies[..3];
    let id2 = r.ctl.add_character(&bodies, 0).unwrap();
    assert_eq!(id2, id, "the freed slot is reused");
    let e = r
        .ctl
        .step(
            &[CharacterInput {
                id: id2,
                bodies: short,
                ..inp
            }],
            &mut mu,
            None,
        )
        .unwrap_err()
        .to_string();
    assert!(e.contains("bodies"), "{e}");
    // An encoder for another BFM is refused by add_task.
    let (_, enc) = fixture();
    let mut foreign = enc.clone();
    foreign.config.bfm_hash = "ff".repeat(32);
    let e = r.ctl.add_task(&foreign).unwrap_err().to_string();
    assert!(e.contains("trained for BFM"), "{e}");
}

#[test]
fn saved_character_state_restores_exactly() {
    let mut r = rig();
    let id = r.ctl.add_character(&pose(0, 0.0), 11).unwrap();
    r.ctl.set_task(id, Some(r.b)).unwrap();
    let head = r.ctl.bfm().config.skeleton.body_index("Head").unwrap();
    r.ctl
        .set_prompt(
            id,
            Prompt {
                targets: vec![PromptTarget {
                    time_offset: 0.5,
                    bodies: vec![JointTarget {
                        body: head,
                        position: Some([1.0, 0.0, 1.5]),
                        rotation: Some([0.0, 0.0, 0.0, 1.0]),
                    }],
                    root_heading: None,
                    root_velocity: Some([0.5, 0.0]),
                }],
                text: Some(vec![0.2; 16]),
            },
        )
        .unwrap();
    let a = r.ctl.bfm().config.action_size;
    let run = |ctl: &mut Controller, id: CharacterId, from: usize| -> Vec<Vec<f32>> {
        (from..from + 3)
            .map(|t| {
                let bodies = pose(t, 0.0);
                let (mut mu, mut s) = (vec![0.0; a], vec![0.0; a]);
                ctl.step(
                    &[CharacterInput {
                        id,
                        bodies: &bodies,
                        ground_height: 0.0,
                        task_obs: &TASK_OBS,
                    }],
                    &mut mu,
                    Some(&mut s),
                )
                .unwrap();
                [mu, s].concat()
            })
            .collect()
    };
    run(&mut r.ctl, id, 0);
    let mut buf = vec![0u8; r.ctl.character_state_size()];
    let n = r.ctl.save_character(id, &mut buf).unwrap();
    let first = run(&mut r.ctl, id, 3);
    r.ctl.restore_character(id, &buf[..n]).unwrap();
    assert_eq!(
        run(&mut r.ctl, id, 3),
        first,
        "restore in the same controller"
    );

    // Into another controller with the same BFM and tasks loaded in another order.
    let (bfm, enc) = fixture();
    let mut other = Controller::new(bfm).unwrap();
    other.add_task(&other_encoder(&enc, "b")).unwrap();
    other.add_task(&enc).unwrap();
    let oid = other.add_character(&pose(0, 5.0), 0).unwrap();
    other.restore_character(oid, &buf[..n]).unwrap();
    assert_eq!(
        run(&mut other, oid, 3),
        first,
        "restore in another controller"
    );

    // Damaged buffers are refused and change nothing.
    let e = other
        .restore_character(oid, &buf[..n - 1])
        .unwrap_err()
        .to_string();
    assert!(e.contains("truncated"), "{e}");
    let mut bad = buf[..n].to_vec();
    bad[0] = b'X';
    assert!(other
        .restore_character(oid, &bad)
        .unwrap_err()
        .to_string()
        .contains("not a saved character state"));
    let e = r
        .ctl
        .save_character(id, &mut [0u8; 10])
        .unwrap_err()
        .to_string();
    assert!(e.contains("buffer") && e.contains("too small"), "{e}");
}

/// A saved state is validated as the setters validate their arguments: a prompt that
/// `set_prompt` refuses (here a target on a body that is not a conditioning body) is refused by
/// `restore_character` too, the character is unchanged, and its next step succeeds.
#[test]
fn a_saved_state_with_a_prompt_set_prompt_refuses_is_refused() {
    let mut r = rig();
    let id = r.ctl.add_character(&pose(0, 0.0), 3).unwrap();
    let skeleton = &r.ctl.bfm().config.skeleton;
    let (head, hip) = (
        skeleton.body_index("Head").unwrap(),
        skeleton.body_index("R_Ankle").unwrap(),
    );
    let target = |body| Prompt {
        targets: vec![PromptTarget {
            time_offset: 0.5,
            bodies: vec![JointTarget {
                body,
                position: Some([1.0, 0.0, 1.5]),
                rotation: None,
            }],
            root_heading: None,
            root_velocity: None,
        }],
        text: None,
    };
    let e = r.ctl.set_prompt(id, target(hip)).unwrap_err().to_string();
    assert!(e.contains("not a conditioning body"), "{e}");
    r.ctl.set_prompt(id, target(head)).unwrap();
    let mut buf = vec![0u8; r.ctl.character_state_size()];
    let n = r.ctl.save_character(id, &mut buf).unwrap();
    // The state ends with: body index (u16), position flag + 3 f32, rotation flag, text flag.
    let at = n - 17;
    assert_eq!(&buf[at..at + 2], &(head as u16).to_le_bytes(), "layout");
    let mut bad = buf[..n].to_vec();
    bad[at..at + 2].copy_from_slice(&(hip as u16).to_le_bytes());
    let e = r.ctl.restore_character(id, &bad).unwrap_err().to_string();
    assert!(e.contains("not a conditioning body"), "{e}");
    assert_eq!(r.ctl.save_character(id, &mut buf).unwrap(), n);
    let a = r.ctl.bfm().config.action_size;
    let bodies = pose(1, 0.0);
    let mut mu = vec![0.0; a];
    r.ctl
        .step(
            &[CharacterInput {
                id,
                bodies: &bodies,
                ground_height: 0.0,
                task_obs: &[],
            }],
            &mut mu,
            None,
        )
        .unwrap();
}

/// A saved state names its task by the encoder's content hash: with two different encoders of
/// the same name loaded, a restored character keeps the one it had; without it, the restore is
/// refused. A version-1 state (name only) is still read where the name is unambiguous, and
/// refused where it is not.
#[test]
fn a_saved_task_is_bound_by_encoder_hash_not_by_name() {
    let (bfm, enc) = fixture();
    let twin = other_encoder(&enc, &enc.config.task);
    assert_ne!(enc.content_hash().unwrap(), twin.content_hash().unwrap());
    let mut ctl = Controller::new(bfm.clone()).unwrap();
    let first = ctl.add_task(&enc).unwrap();
    let second = ctl.add_task(&twin).unwrap();
    let id = ctl.add_character(&pose(0, 0.0), 1).unwrap();
    ctl.set_task(id, Some(second)).unwrap();
    step_one(&mut ctl, id, 0, &TASK_OBS);
    let mut buf = vec![0u8; ctl.character_state_size()];
    let n = ctl.save_character(id, &mut buf).unwrap();
    let state = buf[..n].to_vec();

    // Restored into a controller holding both, in the other order: still the twin.
    let mut other = Controller::new(bfm.clone()).unwrap();
    let twin_there = other.add_task(&twin).unwrap();
    other.add_task(&enc).unwrap();
    let oid = other.add_character(&pose(0, 0.0), 2).unwrap();
    other.restore_character(oid, &state).unwrap();
    assert_eq!(other.active_task(oid).unwrap(), Some(twin_there));
    assert_eq!(
        step_one(&mut other, oid, 1, &TASK_OBS),
        step_one(&mut ctl, id, 1, &TASK_OBS)
    );

    // Only the same-named other encoder loaded: refused, naming the task and the encoder.
    let mut only_first = Controller::new(bfm.clone()).unwrap();
    only_first.add_task(&enc).unwrap();
    let fid = only_first.add_character(&pose(0, 0.0), 3).unwrap();
    let e = only_first
        .restore_character(fid, &state)
        .unwrap_err()
        .to_string();
    assert!(e.contains("is not loaded") && e.contains("encoder"), "{e}");
    assert_eq!(only_first.active_task(fid).unwrap(), None, "unchanged");

    // The same state in version 1: 16 hex digits of the BFM hash, the task by name only, no
    // history validity.
    let name_len = state[8 + 64] as usize;
    let task_end = 8 + 64 + 1 + name_len;
    let history_end = task_end + 64 + 32 + 16 + 4 + 4 * history_values(&ctl);
    let mut v1 = b"TTCS".to_vec();
    v1.extend_from_slice(&1u32.to_le_bytes());
    v1.extend_from_slice(&state[8..8 + 16]);
    v1.extend_from_slice(&state[8 + 64..task_end]);
    v1.extend_from_slice(&state[task_end + 64..history_end]);
    v1.extend_from_slice(&state[history_end + 5..]);
    let e = ctl.restore_character(id, &v1).unwrap_err().to_string();
    assert!(e.contains("ambiguous"), "{e}");
    only_first.restore_character(fid, &v1).unwrap();
    assert_eq!(only_first.active_task(fid).unwrap(), Some(first));

    // Bytes after the end are refused.
    let mut long = state.clone();
    long.push(0);
    let e = ctl.restore_character(id, &long).unwrap_err().to_string();
    assert!(e.contains("1 bytes follow the end"), "{e}");
}

/// Prompt time offsets must lie within the model's horizon, `[0, prompt_horizon]` seconds: a
/// target in the past or absurdly far ahead is refused by `set_prompt`, and by
/// `restore_character` for a saved state holding one.
#[test]
fn prompt_time_offsets_outside_the_horizon_are_refused() {
    let mut r = rig();
    let id = r.ctl.add_character(&pose(0, 0.0), 3).unwrap();
    let horizon = r.ctl.bfm().config.prompt_horizon;
    assert_eq!(horizon, tasktokens_runtime::config::DEFAULT_PROMPT_HORIZON);
    let at = |time_offset| Prompt {
        targets: vec![PromptTarget {
            time_offset,
            bodies: vec![],
            root_heading: Some(0.5),
            root_velocity: None,
        }],
        text: None,
    };
    for bad in [-5.0, -1e-3, horizon + 0.5, 1e30] {
        let e = r.ctl.set_prompt(id, at(bad)).unwrap_err().to_string();
        assert!(
            e.contains("targets[0].time_offset") && e.contains("horizon"),
            "{e}"
        );
    }
    for good in [0.0, 1.0, horizon] {
        r.ctl.set_prompt(id, at(good)).unwrap();
    }
    // A saved state whose target lies 1e30 s ahead: the time offset is the first f32 after the
    // history, right behind the target count.
    r.ctl.set_prompt(id, at(1.0)).unwrap();
    let mut buf = vec![0u8; r.ctl.character_state_size()];
    let n = r.ctl.save_character(id, &mut buf).unwrap();
    let one = 1.0f32.to_le_bytes();
    let k = (0..n - 4)
        .rev()
        .find(|&k| buf[k] == 1 && buf[k + 1..k + 5] == one)
        .expect("target count 1, then time offset 1.0");
    let mut bad = buf[..n].to_vec();
    bad[k + 1..k + 5].copy_from_slice(&1e30f32.to_le_bytes());
    let e = r.ctl.restore_character(id, &bad).unwrap_err().to_string();
    assert!(e.contains("horizon"), "{e}");
}

/// Staged input, as a game loop feeds it: `set_input` per character, then one `step_fed` that
/// writes each fed character's row (by id) and equals a direct `step`; an unfed character fails
/// the step by name unless skipped; inputs are consumed by a step that succeeds.
#[test]
fn staged_input_steps_the_fed_characters_into_their_rows() {
    let mut r = rig();
    let mut direct = rig();
    let a = r.ctl.bfm().config.action_size;
    let ids: Vec<CharacterId> = (0..3)
        .map(|k| r.ctl.add_character(&pose(0, k as f32), k as u64).unwrap())
        .collect();
    for (k, &id) in ids.iter().enumerate() {
        assert_eq!(
            direct
                .ctl
                .add_character(&pose(0, k as f32), k as u64)
                .unwrap(),
            id
        );
    }
    r.ctl.set_task(ids[1], Some(r.a)).unwrap();
    direct.ctl.set_task(ids[1], Some(direct.a)).unwrap();
    let obs = |id: CharacterId| -> &[f32] {
        if id == ids[1] {
            &TASK_OBS
        } else {
            &[]
        }
    };

    // Character 2 unfed: the step fails naming it, and nothing is consumed.
    for &id in &ids[..2] {
        r.ctl
            .set_input(id, &pose(1, id.0 as f32), 0.0, obs(id))
            .unwrap();
    }
    let mut means = vec![7.0; 3 * a];
    let e = r.ctl.step_fed(false, &mut means, None).unwrap_err();
    assert_eq!(e.character(), Some(2));
    assert!(e.to_string().contains("no input"), "{e}");
    assert!(means.iter().all(|&v| v == 7.0));

    // Skipping it: rows 0 and 1 written, row 2 untouched; the same values as a direct step.
    let stepped = r.ctl.step_fed(true, &mut means, None).unwrap().to_vec();
    assert_eq!(stepped, &ids[..2]);
    assert!(means[2 * a..].iter().all(|&v| v == 7.0));
    let bodies: Vec<_> = ids[..2].iter().map(|id| pose(1, id.0 as f32)).collect();
    let inputs: Vec<CharacterInput> = ids[..2]
        .iter()
        .zip(&bodies)
        .map(|(&id, b)| CharacterInput {
            id,
            bodies: b,
            ground_height: 0.0,
            task_obs: obs(id),
        })
        .collect();
    let mut want = vec![0.0; 2 * a];
    direct.ctl.step(&inputs, &mut want, None).unwrap();
    assert_eq!(&means[..2 * a], &want[..]);

    // Consumed: the next step needs new input.
    let e = r.ctl.step_fed(false, &mut means, None).unwrap_err();
    assert_eq!(e.character(), Some(0));
    // Checked at set_input: lengths and values.
    assert!(r
        .ctl
        .set_input(ids[0], &pose(2, 0.0)[..4], 0.0, &[])
        .is_err());
    assert!(r
        .ctl
        .set_input(ids[0], &pose(2, 0.0), f32::NAN, &[])
        .is_err());
    assert!(r
        .ctl
        .set_input(ids[0], &pose(2, 0.0), 0.0, &[0.0; 9])
        .is_err());
    // A buffer too small for every slot's row.
    let e = r.ctl.step_fed(true, &mut means[..a], None).unwrap_err();
    assert!(e.to_string().contains("means"), "{e}");
}

/// Stored history values per character (frames x bodies x 7).
fn history_values(ctl: &Controller) -> usize {
    let c = ctl.bfm().config.clone();
    c.history_frames * c.skeleton.num_bodies() * 7
}

/// The golden masks of `tools/reference/history_mask_reference.py`: per model size, the
/// visibility of each history token at the observation of step k after a reset.
fn golden_history_masks() -> Vec<(usize, usize, usize, Vec<Vec<u8>>)> {
    let path =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/history_masks.json");
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    v["sizes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| {
            let n = |k: &str| s[k].as_u64().unwrap() as usize;
            let masks = s["masks_after_steps"]
                .as_array()
                .unwrap()
                .iter()
                .map(|m| {
                    m.as_array()
                        .unwrap()
                        .iter()
                        .map(|b| b.as_u64().unwrap() as u8)
                        .collect()
                })
                .collect();
            (n("frames"), n("stride"), n("tokens"), masks)
        })
        .collect()
}

/// MaskedMimic's rule: after a reset only frames pushed since exist, and a history token is
/// visible once the frame it reads does; the masks equal the reference's after 0..=frames + 10
/// pushes, for v1's sizes and the fixture's. Showing all keeps every token visible.
#[test]
fn history_masks_equal_masked_mimics_after_a_reset() {
    let golden = golden_history_masks();
    assert_eq!(golden.len(), 2);
    let bodies = pose(0, 0.0);
    for (frames, stride, tokens, masks) in &golden {
        let mut h = History::new(5, *frames, *stride, *tokens, 1.0 / 30.0).unwrap();
        let mut vis = vec![9u8; *tokens];
        // Never reset: full.
        h.write_visibility(HistoryMasking::MaskInvalid, &mut vis)
            .unwrap();
        assert!(vis.iter().all(|&v| v == 1));
        h.reset(&bodies).unwrap();
        for (k, expected) in masks.iter().enumerate() {
            h.write_visibility(HistoryMasking::MaskInvalid, &mut vis)
                .unwrap();
            assert_eq!(&vis, expected, "{frames} frames, step {k} after the reset");
            h.write_visibility(HistoryMasking::ShowAll, &mut vis)
                .unwrap();
            assert!(vis.iter().all(|&v| v == 1));
            h.push(&pose(k + 1, 0.0)).unwrap();
        }
    }

    // Through the controller, on the fixture's sizes, with a reset in the middle.
    let (frames, _, tokens, masks) = golden
        .iter()
        .find(|g| g.0 == fixture().0.config.history_frames)
        .cloned()
        .expect("the fixture's sizes are in the golden file");
    let mut r = rig();
    let id = r.ctl.add_character(&pose(0, 0.0), 7).unwrap();
    assert_eq!(r.ctl.history_masking(id).unwrap(), HistoryMasking::ShowAll);
    r.ctl
        .set_history_masking(id, HistoryMasking::MaskInvalid)
        .unwrap();
    let mut vis = vec![0u8; tokens];
    for round in 0..2 {
        for (k, expected) in masks.iter().enumerate().take(frames + 3) {
            r.ctl.history_visibility(id, &mut vis).unwrap();
            assert_eq!(&vis, expected, "round {round}, step {k}");
            step_one(&mut r.ctl, id, k, &[]);
        }
        r.ctl.reset_character(id, &pose(3, 0.5)).unwrap();
    }
}

/// The masks reach the model: right after a reset a masking character acts differently from one
/// showing all; once its history is full, bit for bit the same. A saved state keeps the masking
/// and the valid frames.
#[test]
fn masked_history_tokens_reach_the_model_and_survive_a_save() {
    let mut r = rig();
    let show = r.ctl.add_character(&pose(0, 0.0), 1).unwrap();
    let mask = r.ctl.add_character(&pose(0, 0.0), 1).unwrap();
    r.ctl
        .set_history_masking(mask, HistoryMasking::MaskInvalid)
        .unwrap();
    let frames = r.ctl.bfm().config.history_frames;
    let mut saved = None;
    for t in 0..frames + 2 {
        let a = step_one(&mut r.ctl, show, t, &[]);
        if t == 3 {
            let mut buf = vec![0u8; r.ctl.character_state_size()];
            let n = r.ctl.save_character(mask, &mut buf).unwrap();
            saved = Some(buf[..n].to_vec());
        }
        let b = step_one(&mut r.ctl, mask, t, &[]);
        if t == 0 {
            assert_ne!(a, b, "all history hidden must change the action");
        }
        if t >= frames {
            assert_eq!(a, b, "step {t}: a full history is shown whole");
        }
    }
    // Restored into a fresh character: masking and valid frames come back, so it acts as the
    // original did from step 3 on.
    let mut other = rig();
    let id = other.ctl.add_character(&pose(9, 0.0), 5).unwrap();
    other
        .ctl
        .restore_character(id, saved.as_ref().unwrap())
        .unwrap();
    assert_eq!(
        other.ctl.history_masking(id).unwrap(),
        HistoryMasking::MaskInvalid
    );
    let mut replay = rig();
    let orig = replay.ctl.add_character(&pose(0, 0.0), 1).unwrap();
    replay
        .ctl
        .set_history_masking(orig, HistoryMasking::MaskInvalid)
        .unwrap();
    for t in 0..3 {
        step_one(&mut replay.ctl, orig, t, &[]);
    }
    for t in 3..6 {
        assert_eq!(
            step_one(&mut other.ctl, id, t, &[]),
            step_one(&mut replay.ctl, orig, t, &[]),
            "step {t}"
        );
    }
}
