//! PD quality: pendulum sag, pose holding with the root pinned, random-action stress.

use rapier3d::glamx::Quat;
use tasktokens_trainer::sim::bench::{
    hold_pose, pendulum, random_actions, second_pose, POSE_ERROR_LIMIT, SEPARATION_LIMIT,
    STRESS_SPEED_LIMIT,
};
use tasktokens_trainer::sim::character::{CharacterModel, JointModel, SimConfig};

#[test]
fn pendulum_sag_is_close_to_ideal() {
    let cfg = SimConfig::default();
    for (kp, kd) in [(100.0, 10.0), (300.0, 30.0), (100.0, 0.0)] {
        let p = pendulum(&cfg, kp, kd, 5.0);
        assert!(
            p.ratio() > 0.9 && p.ratio() <= 1.5,
            "kp {kp} kd {kd}: sag {} ideal {}",
            p.sag,
            p.ideal
        );
    }
}

#[test]
fn holds_rest_pose_with_root_pinned() {
    let model = CharacterModel::default_humanoid();
    let e = hold_pose(&model, &SimConfig::default(), &vec![0.0; 69], 0.0, 10.0);
    assert!(e <= POSE_ERROR_LIMIT, "worst joint error {e}");
}

#[test]
fn holds_second_pose_with_root_pinned() {
    let model = CharacterModel::default_humanoid();
    let e = hold_pose(
        &model,
        &SimConfig::default(),
        &second_pose(&model),
        1.0,
        10.0,
    );
    assert!(e <= POSE_ERROR_LIMIT, "worst joint error {e}");
}

#[test]
fn random_actions_keep_joints_together_and_speeds_bounded() {
    let model = CharacterModel::default_humanoid();
    let r = random_actions(&model, &SimConfig::default(), 1.5, 10.0, 1);
    assert!(
        r.max_separation <= SEPARATION_LIMIT,
        "separation {} m",
        r.max_separation
    );
    assert!(
        r.max_speed <= STRESS_SPEED_LIMIT,
        "speed {} m/s",
        r.max_speed
    );
    // The bound tells divergence from physics for any character; the shipped humanoid's own
    // figure (19.2 m/s, docs/SIMULATOR.md) is held closer, so that a change of the PD or the
    // solver that speeds its limbs up shows here.
    assert!(r.max_speed <= 25.0, "speed {} m/s (was 19.2)", r.max_speed);
}

#[test]
fn joint_angles_round_trip() {
    let model = CharacterModel::default_humanoid();
    let j: &JointModel = &model.joints[0];
    let q = [0.3, -0.7, 1.1];
    let r = j.rotation_from_angles(q);
    let back = j.angles_from_rotation(r);
    for k in 0..3 {
        assert!((back[k] - q[k]).abs() < 1e-5, "{back:?}");
    }
    // Intrinsic x, then y, then z.
    let manual =
        Quat::from_rotation_x(q[0]) * Quat::from_rotation_y(q[1]) * Quat::from_rotation_z(q[2]);
    assert!(r.dot(manual).abs() > 1.0 - 1e-6);
}
