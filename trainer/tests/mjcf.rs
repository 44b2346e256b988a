//! The MJCF loader on the default humanoid and on malformed files.

use tasktokens_runtime::config::SMPL_BODY_NAMES;
use tasktokens_trainer::sim::character::{CharacterModel, DEFAULT_HUMANOID_MJCF};
use tasktokens_trainer::sim::mjcf::{GeomShape, MjcfModel};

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
    let c = CharacterModel::from_mjcf(m).unwrap();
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
    let e = MjcfModel::parse(text).expect_err("should fail");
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
            r#"<body name="L_Hip" euler="0 0 90">{HINGES}<geom size="0.1"/></body>"#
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
        &wrap(r#"<body name="L_Hip"><joint name="a" axis="1 0 0"/><geom size="0.1"/></body>"#),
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
        None,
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
    // Not the SMPL body list: the character refuses it with a clear error.
    let e = CharacterModel::from_mjcf(m).unwrap_err();
    assert!(e.to_string().contains("SMPL"), "{e}");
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
