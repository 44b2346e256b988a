//! The MJCF loader on the default humanoid and on malformed files.

use tasktokens_runtime::config::SMPL_BODY_NAMES;
use tasktokens_trainer::sim::character::{BodyRole, CharacterModel, DEFAULT_HUMANOID_MJCF};
use tasktokens_trainer::sim::mjcf::{GeomShape, MjcfModel};

/// The AMP-style test humanoid (15 bodies, 28 hinges).
const AMP_STYLE: &str = include_str!("data/amp_style_humanoid.xml");

#[test]
fn default_humanoid_loads() {
    let m = MjcfModel::parse(DEFAULT_HUMANOID_MJCF).unwrap();
    let names: Vec<&str> = m.bodies.iter().map(|b| b.name.as_str()).collect();
    assert_eq!(names, SMPL_BODY_NAMES);
    assert_eq!(m.num_dofs(), 69);
    let mass = m.total_mass();
    assert!((60.0..80.0).contains(&mass), "mass {mass}");
    assert_eq!(m.bodies[0].pos.z, 0.89);
    let hip = &m.bodies[1].hinges[0];
    assert_eq!(
        (hip.stiffness, hip.damping, hip.armature),
        (800.0, 80.0, 0.02)
    );
    let r = hip.range.unwrap();
    assert!((r[1] - std::f32::consts::PI).abs() < 1e-6);
    let shoulder = &m.bodies[15].hinges[0];
    assert!((shoulder.range.unwrap()[1] - 4.0 * std::f32::consts::PI).abs() < 1e-5);
    assert!(matches!(m.bodies[0].geoms[0].shape, GeomShape::Box { .. }));
    let c = CharacterModel::from_mjcf(m, &[]).unwrap();
    assert_eq!(c.num_dofs(), 69);
    assert_eq!(c.joints.len(), 23);
    assert!(c.is_foot[3] && c.is_foot[4] && c.is_foot[7] && c.is_foot[8] && !c.is_foot[2]);
    assert_eq!(c.fall_height[13], 0.3);
}

fn wrap(body: &str) -> String {
    format!(
        r#"<mujoco><worldbody><body name="Pelvis" pos="0 0 1"><freejoint/><geom type="sphere" size="0.1"/>{body}</body></worldbody></mujoco>"#
    )
}

const HINGES: &str =
    r#"<joint name="a" axis="1 0 0"/><joint name="b" axis="0 1 0"/><joint name="c" axis="0 0 1"/>"#;

fn expect_err(text: &str, element: &str, attribute: Option<&str>) {
    let e = CharacterModel::from_mjcf_str(text).expect_err("should fail");
    assert!(
        e.element.contains(element),
        "element {:?} in {e}",
        e.element
    );
    assert_eq!(e.attribute.as_deref(), attribute, "{e}");
    let msg = e.to_string();
    assert!(msg.contains(element), "{msg}");
}

#[test]
fn malformed_files_name_element_and_attribute() {
    expect_err("<mujoco><worldbody>", "mujoco", None);
    expect_err("<robot/>", "robot", None);
    expect_err("<mujoco></mujoco>", "mujoco", None);
    expect_err(
        &wrap(&format!(
            r#"<body name="L_Hip">{HINGES}<geom type="mesh" mesh="m"/></body>"#
        )),
        "geom in body \"L_Hip\"",
        Some("type"),
    );
    expect_err(
        &wrap(&format!(
            r#"<body name="L_Hip">{HINGES}<geom type="box" size="0.1 0.1"/></body>"#
        )),
        "geom",
        Some("size"),
    );
    expect_err(
        &wrap(&format!(
            r#"<body name="L_Hip">{HINGES}<geom type="capsule" fromto="0 0 0 0 0 x" size="0.1"/></body>"#
        )),
        "geom",
        Some("fromto"),
    );
    expect_err(
        &wrap(r#"<body name="L_Hip"><joint name="a" type="slide"/><geom size="0.1"/></body>"#),
        "joint",
        Some("type"),
    );
    expect_err(
        &wrap(&format!(
            r#"<body name="L_Hip" euler="0 0 90" quat="1 0 0 0">{HINGES}<geom size="0.1"/></body>"#
        )),
        "body \"L_Hip\"",
        Some("euler"),
    );
    expect_err(
        &wrap(
            r#"<body name="L_Hip"><joint name="a" axis="1 0 0" range="10"/><joint name="b" axis="0 1 0"/><joint name="c" axis="0 0 1"/><geom size="0.1"/></body>"#,
        ),
        "joint \"a\"",
        Some("range"),
    );
    expect_err(
        &wrap(
            r#"<body name="L_Hip"><joint name="a" axis="1 0 0"/><joint name="b" axis="0 1 0"/><geom size="0.1"/></body>"#,
        ),
        "body \"L_Hip\"",
        None,
    );
    expect_err(
        &wrap(
            r#"<body name="L_Hip"><joint name="a" axis="1 0 0"/><joint name="b" axis="1 1 0"/><joint name="c" axis="0 0 1"/><geom size="0.1"/></body>"#,
        ),
        "body \"L_Hip\"",
        None,
    );
    expect_err(
        &wrap(&format!(
            r#"<body name="L_Hip">{HINGES}<inertial mass="1"/><geom size="0.1"/></body>"#
        )),
        "inertial",
        Some("diaginertia"),
    );
    expect_err(
        &wrap(&format!(
            r#"<body name="L_Hip">{HINGES}<inertial mass="1" diaginertia="1 1 3"/><geom size="0.1"/></body>"#
        )),
        "inertial",
        None,
    );
    expect_err(
        &wrap(&format!(
            r#"<body name="L_Hip">{HINGES}<geom class="missing" size="0.1"/></body>"#
        )),
        "geom",
        Some("class"),
    );
    let with_actuator = |actuator: &str| {
        format!(
            r#"<mujoco><worldbody><body name="Pelvis"><freejoint/><geom size="0.1"/><body name="L_Hip">{HINGES}<geom size="0.1"/></body></body></worldbody><actuator>{actuator}</actuator></mujoco>"#
        )
    };
    expect_err(&with_actuator(r#"<velocity joint="a"/>"#), "velocity", None);
    expect_err(
        &with_actuator(r#"<motor joint="nope"/>"#),
        "motor",
        Some("joint"),
    );
    expect_err(
        &with_actuator(r#"<motor tendon="t"/>"#),
        "motor",
        Some("joint"),
    );
    expect_err(
        &wrap(&format!(
            r#"<body name="L_Hip">{HINGES}<geom size="0.1" density="-3"/></body>"#
        )),
        "geom",
        Some("density"),
    );
    expect_err(
        r#"<mujoco><worldbody><body name="Pelvis"><geom size="0.1"/></body></worldbody></mujoco>"#,
        "body \"Pelvis\"",
        None,
    );
    expect_err(
        r#"<mujoco><compiler angle="grad"/><worldbody/></mujoco>"#,
        "compiler",
        Some("angle"),
    );
}

#[test]
fn defaults_radians_and_mass_are_read() {
    let text = r#"<mujoco><compiler angle="radian"/>
      <default><joint stiffness="5" damping="0.5" armature="0.01"/><geom density="500"/></default>
      <worldbody><body name="Pelvis"><freejoint/><geom type="box" size="0.1 0.1 0.1"/>
        <body name="L_Hip" pos="0 0.1 0"><joint name="a" axis="1 0 0" range="-1 1"/><joint name="b" axis="0 1 0"/>
          <joint name="c" axis="0 0 -1"/><geom type="capsule" size="0.05 0.2" mass="2"/></body>
      </body></worldbody></mujoco>"#;
    let m = MjcfModel::parse(text).unwrap();
    assert_eq!(m.bodies.len(), 2);
    let h = &m.bodies[1].hinges;
    assert_eq!(h[0].range, Some([-1.0, 1.0]));
    assert_eq!(
        (h[1].stiffness, h[1].damping, h[1].armature),
        (5.0, 0.5, 0.01)
    );
    assert_eq!(m.bodies[0].geoms[0].density, 500.0);
    let g = &m.bodies[1].geoms[0];
    assert!((g.shape.volume() * g.density - 2.0).abs() < 1e-4);
    // No body to be the feet, the head or the hands: the character refuses it, naming the
    // first role and how to give it.
    let e = CharacterModel::from_mjcf(m, &[]).unwrap_err();
    assert!(
        e.to_string().contains("left_foot") && e.to_string().contains("--body-roles"),
        "{e}"
    );
}

/// The spawn height comes from the model: a file whose root sits at another height (as
/// ProtoMotions' `smpl_humanoid.xml`, root at z 0.028 in its own frame) is raised or lowered so
/// that its lowest foot geom touches the ground, and stands; the shipped file is left as placed.
#[test]
fn the_spawn_height_puts_the_feet_on_the_ground() {
    use tasktokens_trainer::sim::{SimConfig, World};

    let lowest_foot = |c: &CharacterModel| c.lowest_foot_point(&c.rest_poses);
    let shipped = CharacterModel::from_mjcf_str(DEFAULT_HUMANOID_MJCF).unwrap();
    assert_eq!(
        shipped.rest_poses[0].translation.z, 0.89,
        "the file's own placement"
    );
    assert!(lowest_foot(&shipped).abs() <= 1e-3);
    let root = r#"<body name="Pelvis" pos="0 0 0.89">"#;
    assert!(DEFAULT_HUMANOID_MJCF.contains(root));
    for z in ["0.028", "1.5"] {
        let text =
            DEFAULT_HUMANOID_MJCF.replace(root, &format!(r#"<body name="Pelvis" pos="0 0 {z}">"#));
        let c = std::sync::Arc::new(CharacterModel::from_mjcf_str(&text).unwrap());
        assert!(
            lowest_foot(&c).abs() < 1e-5,
            "root at {z}: feet at {}",
            lowest_foot(&c)
        );
        assert!(
            (c.rest_poses[0].translation.z - shipped.rest_poses[0].translation.z).abs() < 1e-3,
            "root at {z}: pelvis spawns at {}",
            c.rest_poses[0].translation.z
        );
        let mut world = World::new(c, SimConfig::default(), &[]);
        world.reset([0.0, 0.0], 0.0);
        for _ in 0..60 {
            world.step_control(&[0.0; 69]);
            assert!(!world.has_fallen(), "root at {z}: fell");
        }
        assert!(world.body_states()[0].position[2] > 0.85);
    }
}

/// Every error carries the line of the element at fault, and prints it.
#[test]
fn errors_name_the_line() {
    let text = "<mujoco>\n<worldbody>\n<body name=\"Pelvis\">\n<freejoint/>\n<geom type=\"ellipsoid\" size=\"1 1 1\"/>\n</body>\n</worldbody>\n</mujoco>";
    let e = MjcfModel::parse(text).unwrap_err();
    assert_eq!(e.line, Some(5), "{e}");
    assert!(
        e.to_string()
            .starts_with("MJCF line 5 <geom in body \"Pelvis\"> attribute `type`"),
        "{e}"
    );
    let e = MjcfModel::parse("<mujoco>\n<worldbody>\n<body>").unwrap_err();
    assert!(e.line.is_some(), "{e}");
}

/// Nested default classes as MuJoCo reads them: a class starts from its parent's values; an
/// element takes its own `class`, else the enclosing body's `childclass` (inherited by the
/// bodies inside it), else the top-level class.
#[test]
fn nested_default_classes_and_childclass() {
    let text = r#"<mujoco>
      <default>
        <joint damping="1" stiffness="2"/>
        <geom density="100"/>
        <default class="body">
          <geom density="500"/>
          <joint stiffness="5"/>
          <default class="stiff"><joint stiffness="100" armature="0.5"/></default>
        </default>
      </default>
      <worldbody>
        <body name="root" childclass="body"><freejoint/><geom size="0.1"/>
          <body name="a">
            <joint name="a1" axis="1 0 0"/><joint name="a2" axis="0 1 0" class="stiff"/>
            <joint name="a3" axis="0 0 1" stiffness="7"/>
            <geom size="0.1"/><geom size="0.1" class="main"/>
          </body>
        </body>
      </worldbody></mujoco>"#;
    let m = MjcfModel::parse(text).unwrap();
    assert_eq!(
        m.bodies[0].geoms[0].density, 500.0,
        "childclass on the root's own geom"
    );
    let a = &m.bodies[1];
    assert_eq!(
        a.geoms[0].density, 500.0,
        "childclass inherited by the child body"
    );
    assert_eq!(a.geoms[1].density, 100.0, "an element's own class wins");
    let h: Vec<(f32, f32, f32)> = a
        .hinges
        .iter()
        .map(|h| (h.stiffness, h.damping, h.armature))
        .collect();
    assert_eq!(
        h,
        [(5.0, 1.0, 0.0), (100.0, 1.0, 0.5), (7.0, 1.0, 0.0)],
        "class values over inherited ones, the element's own attributes over both"
    );
}

fn body_quat(orientation: &str, compiler: &str) -> rapier3d::glamx::Quat {
    let text = format!(
        r#"<mujoco><compiler {compiler}/><worldbody><body name="r" {orientation}><freejoint/><geom size="0.1"/></body></worldbody></mujoco>"#
    );
    MjcfModel::parse(&text).unwrap().bodies[0].quat
}

/// `quat`, `axisangle`, `euler` (with `eulerseq`, degrees or radians), `xyaxes` and `zaxis` give
/// the same frame for the same rotation.
#[test]
fn every_orientation_form_agrees() {
    use rapier3d::glamx::{Quat, Vec3};
    let close = |a: Quat, b: Quat, what: &str| {
        assert!(a.dot(b).abs() > 1.0 - 1e-6, "{what}: {a:?} vs {b:?}");
    };
    let z90 = Quat::from_axis_angle(Vec3::Z, std::f32::consts::FRAC_PI_2);
    let s = std::f32::consts::FRAC_1_SQRT_2;
    close(
        body_quat(&format!(r#"quat="{s} 0 0 {s}""#), ""),
        z90,
        "quat",
    );
    close(body_quat(r#"axisangle="0 0 2 90""#, ""), z90, "axisangle");
    close(
        body_quat(r#"axisangle="0 0 1 1.5707963""#, r#"angle="radian""#),
        z90,
        "radian",
    );
    close(body_quat(r#"euler="0 0 90""#, ""), z90, "euler");
    close(body_quat(r#"xyaxes="0 1 0 -1 0.3 0""#, ""), z90, "xyaxes");
    let x90 = Quat::from_axis_angle(Vec3::X, std::f32::consts::FRAC_PI_2);
    close(body_quat(r#"zaxis="0 -1 0""#, ""), x90, "zaxis");
    // Two rotations: intrinsic x then y is Rx * Ry; extrinsic X then Y is Ry * Rx.
    let (rx, ry) = (
        Quat::from_axis_angle(Vec3::X, 0.5),
        Quat::from_axis_angle(Vec3::Y, 0.3),
    );
    let r = r#"angle="radian""#;
    close(body_quat(r#"euler="0.5 0.3 0""#, r), rx * ry, "xyz");
    close(
        body_quat(r#"euler="0.5 0.3 0""#, &format!(r#"{r} eulerseq="XYZ""#)),
        ry * rx,
        "XYZ",
    );
}

/// `<inertial>` replaces the geoms' mass: the body weighs what the file says, in the
/// simulator too.
#[test]
fn inertial_gives_the_body_its_mass() {
    use tasktokens_trainer::sim::{SimConfig, World};
    let hip = r#"<body name="L_Hip" pos="-0.005 0.09 -0.08">"#;
    assert!(DEFAULT_HUMANOID_MJCF.contains(hip));
    let text = DEFAULT_HUMANOID_MJCF.replace(
        hip,
        &format!(r#"{hip}<inertial pos="0 0 -0.18" mass="7.5" diaginertia="0.1 0.1 0.02" quat="1 0 0 0"/>"#),
    );
    let m = MjcfModel::parse(&text).unwrap();
    assert_eq!(m.body_mass(1), 7.5);
    let shipped = MjcfModel::parse(DEFAULT_HUMANOID_MJCF).unwrap();
    assert!((m.total_mass() - (shipped.total_mass() - shipped.body_mass(1) + 7.5)).abs() < 1e-3);
    let c = std::sync::Arc::new(CharacterModel::from_mjcf(m, &[]).unwrap());
    let world = World::new(c, SimConfig::default(), &[]);
    let rb = &world.rigid_bodies()[world.character.bodies[1]];
    assert!(
        (rb.mass() - 7.5).abs() < 1e-4,
        "simulated mass {}",
        rb.mass()
    );
    let com = rb.center_of_mass() - rb.translation();
    assert!((com.z + 0.18).abs() < 1e-4, "centre of mass {com:?}");
}

/// `<position>` sets the hinge's PD gains (kp gear^2, kv gear^2); `<motor>` its effort limit
/// (gear times the largest control); sites are kept by name.
#[test]
fn actuators_and_sites_are_read() {
    let text = r#"<mujoco><worldbody><body name="Pelvis"><freejoint/><geom size="0.1"/><site name="root" pos="0 0 0.2" zaxis="0 1 0"/>
          <body name="L_Hip"><joint name="a" axis="1 0 0"/><joint name="b" axis="0 1 0" damping="3"/><joint name="c" axis="0 0 1" stiffness="9"/><geom size="0.1"/></body></body></worldbody>
        <actuator><position joint="b" kp="300" kv="2" gear="2"/><motor joint="a" gear="200 0 0 0 0 0" ctrlrange="-1 0.5"/></actuator></mujoco>"#;
    let m = MjcfModel::parse(text).unwrap();
    let h = &m.bodies[1].hinges;
    assert_eq!(h[0].effort_limit, Some(200.0));
    assert_eq!((h[1].stiffness, h[1].damping), (1200.0, 3.0 + 8.0));
    assert_eq!(h[1].effort_limit, None);
    assert_eq!(m.bodies[0].sites[0].name, "root");
    assert_eq!(m.bodies[0].sites[0].pos.z, 0.2);
    // A position actuator on a joint that already has a stiffness: two gains for one PD.
    let e = MjcfModel::parse(&text.replace(r#"joint="b" kp"#, r#"joint="c" kp"#)).unwrap_err();
    assert_eq!(e.attribute.as_deref(), Some("kp"), "{e}");
    assert!(e.to_string().contains("stiffness 9"), "{e}");
}

/// A 15-body humanoid in the style of the AMP humanoid (`tests/data/amp_style_humanoid.xml`:
/// nested default classes, `childclass`, sites with `zaxis`, cameras with `xyaxes`, one-hinge
/// knees and elbows, hinge-less hands, `<motor>` actuators): the file loads, its joints are
/// built as spherical, revolute and welded ones, and its roles are found by name.
#[test]
fn an_amp_style_humanoid_loads_with_revolute_and_welded_joints() {
    let text = AMP_STYLE;
    let m = MjcfModel::parse(text).unwrap();
    assert_eq!(m.bodies.len(), 15);
    assert_eq!(m.num_dofs(), 28);
    let knee = m
        .bodies
        .iter()
        .flat_map(|b| &b.hinges)
        .find(|h| h.name == "right_knee")
        .unwrap();
    assert_eq!(knee.effort_limit, Some(150.0));
    assert_eq!((knee.stiffness, knee.damping), (300.0, 30.0));
    let head = m.body_index("head").unwrap();
    assert_eq!(m.bodies[head].sites[0].name, "head");

    let c = CharacterModel::from_mjcf(m.clone(), &[]).unwrap();
    assert_eq!(c.num_dofs(), 28);
    let dofs: Vec<usize> = c.joints.iter().map(|j| j.dofs).collect();
    let at = |name: &str| c.mjcf.body_index(name).unwrap();
    assert_eq!(dofs[at("right_shin") - 1], 1);
    assert_eq!(dofs[at("right_hand") - 1], 0);
    assert_eq!(dofs[at("right_thigh") - 1], 3);
    let s = c.skeleton();
    assert_eq!(
        s.conditioning_bodies,
        [
            "left_foot",
            "right_foot",
            "pelvis",
            "head",
            "left_hand",
            "right_hand"
        ]
    );
    assert_eq!(s.head, "head");
    assert_eq!(s.num_dofs(), 28);
    let feet: Vec<&str> = (0..c.num_bodies())
        .filter(|&b| c.is_foot[b])
        .map(|b| c.mjcf.bodies[b].name.as_str())
        .collect();
    assert_eq!(feet, ["right_foot", "left_foot"]);
    assert!(!c.is_smpl());
    // Roles named by the user win over names, and a wrong name is reported.
    let c2 = CharacterModel::from_mjcf(
        m.clone(),
        &[(BodyRole::RightHand, "right_lower_arm".to_string())],
    )
    .unwrap();
    assert_eq!(c2.body_of(BodyRole::RightHand), at("right_lower_arm"));
    let e = CharacterModel::from_mjcf(m.clone(), &[(BodyRole::Head, "skull".into())]).unwrap_err();
    assert!(e.to_string().contains("no body \"skull\""), "{e}");
    // A site named for a role marks its body.
    let renamed = text
        .replace(r#"<body name="head""#, r#"<body name="cranium""#)
        .replace(r#"<site name="head""#, r#"<site name="crown""#)
        .replace(
            r#"<body name="torso" pos="0 0 0.24">"#,
            r#"<body name="torso" pos="0 0 0.24"><site name="head"/>"#,
        );
    let c3 = CharacterModel::from_mjcf(MjcfModel::parse(&renamed).unwrap(), &[]).unwrap();
    assert_eq!(
        c3.body_of(BodyRole::Head),
        c3.mjcf.body_index("torso").unwrap()
    );
    // Without a usual name or a site, the role is an error that says how to name it.
    let anonymous = text.replace(r#"name="left_hand""#, r#"name="left_paw""#);
    let e = CharacterModel::from_mjcf(MjcfModel::parse(&anonymous).unwrap(), &[]).unwrap_err();
    assert!(
        e.to_string().contains("left_hand") && e.to_string().contains("--body-roles"),
        "{e}"
    );
    // Two hinges on one body are refused, naming the body and its line.
    let two = text.replace(r#"<joint name="neck_z" axis="0 0 1" range="-60 60"/>"#, "");
    let e = CharacterModel::from_mjcf(MjcfModel::parse(&two).unwrap(), &[]).unwrap_err();
    assert!(e.element.contains("head") && e.line.is_some(), "{e}");
    assert!(e.to_string().contains("2 hinge joints"), "{e}");
}

/// The AMP-style humanoid in the simulator: its revolute knees turn about their hinge only,
/// its welded hands stay put, and the PD tracks a pose on every hinge.
#[test]
fn revolute_and_welded_joints_move_as_their_hinges_allow() {
    use std::sync::Arc;
    use tasktokens_trainer::sim::{SimConfig, World};
    let c = Arc::new(CharacterModel::from_mjcf_str(AMP_STYLE).unwrap());
    let pose = tasktokens_trainer::sim::bench::second_pose(&c);
    let worst =
        tasktokens_trainer::sim::bench::hold_pose(&c, &SimConfig::default(), &pose, 1.0, 1.0);
    assert!(worst < 0.06, "worst hold error {worst} rad");
    let mut w = World::new(
        c.clone(),
        SimConfig {
            pin_root: true,
            ..SimConfig::default()
        },
        &[],
    );
    w.lift(0.5);
    let mut target = vec![0.0; c.num_dofs()];
    let knee = c
        .joints
        .iter()
        .find(|j| c.mjcf.bodies[j.child].name == "right_shin")
        .unwrap();
    target[knee.dof_offset] = 1.0;
    w.character.set_target_angles(&c, &target);
    for _ in 0..30 {
        w.step_control_with_targets();
    }
    let angles = w.joint_angles();
    assert!(
        (angles[knee.dof_offset] - 1.0).abs() < 0.1,
        "knee at {}",
        angles[knee.dof_offset]
    );
    // Each joint's rotation against its PD target (an x rotation for the knee, none for the
    // hand): no rotation off the hinge, none at all for the welded hand.
    let errors = w.tracking_errors();
    assert!(
        errors[knee.child - 1] < 0.1,
        "knee off its target: {}",
        errors[knee.child - 1]
    );
    let hand = c.mjcf.body_index("right_hand").unwrap();
    assert!(
        errors[hand - 1] < 0.02,
        "the welded hand turned: {}",
        errors[hand - 1]
    );
    assert!(
        w.max_joint_separation() < 0.01,
        "{}",
        w.max_joint_separation()
    );
}

/// A motor's effort limit caps the PD: with the AMP-style knee's `gear="150"` the pinned
/// character holds its shin lifted back; with `gear="0.5"` (0.5 N m) gravity wins and the shin
/// hangs, far from its target.
#[test]
fn effort_limits_cap_the_pd_torque() {
    use std::sync::Arc;
    use tasktokens_trainer::sim::{SimConfig, World};
    let knee_error = |text: &str| {
        let c = Arc::new(CharacterModel::from_mjcf_str(text).unwrap());
        let knee = c
            .joints
            .iter()
            .find(|j| c.mjcf.bodies[j.child].name == "right_shin")
            .unwrap()
            .clone();
        let cfg = SimConfig {
            pin_root: true,
            ..SimConfig::default()
        };
        let mut w = World::new(c.clone(), cfg, &[]);
        w.lift(0.5);
        let mut target = vec![0.0; c.num_dofs()];
        target[knee.dof_offset] = 1.5;
        w.character.set_target_angles(&c, &target);
        for _ in 0..60 {
            w.step_control_with_targets();
        }
        (knee.effort_limit[0], w.tracking_errors()[knee.child - 1])
    };
    let (limit, held) = knee_error(AMP_STYLE);
    assert_eq!(limit, 150.0);
    assert!(held < 0.1, "the knee with 150 N m misses by {held} rad");
    let (limit, hanging) = knee_error(&AMP_STYLE.replace(r#"gear="150""#, r#"gear="0.5""#));
    assert_eq!(limit, 0.5);
    assert!(
        hanging > 0.8,
        "the knee with 0.5 N m misses by only {hanging} rad"
    );
}
