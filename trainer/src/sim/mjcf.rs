//! A loader for the MuJoCo MJCF subset that describes an SMPL-style humanoid (docs/SIMULATOR.md).
//!
//! Read: `<compiler angle>`, one level of top-level `<default>` for `joint` and `geom`,
//! nested `<body>` elements with `name`, `pos` and `quat`, geoms of type `sphere`, `capsule`
//! (`fromto` or `size` + `pos`/`quat`), `box` and `cylinder` (as a capsule of the same radius
//! and length) with `density` or `mass`, `hinge` joints with `axis`, `range`, `stiffness`,
//! `damping` and `armature`, and one `freejoint` (or `joint type="free"`) on the root body.
//! Everything else inside a body that changes the physics (`inertial`, ellipsoids, meshes,
//! slide or ball joints, `euler` orientations, ...) is an error naming the element and
//! attribute; purely visual or bookkeeping elements (`site`, `camera`, `light`) and top-level
//! sections the simulator has no use for (`asset`, `actuator`, `contact`, `option`, ...) are
//! ignored.

use std::fmt;
use std::path::Path;

use rapier3d::glamx::{Quat, Vec3};

/// An error met while reading an MJCF document: names the element and, where one is at fault,
/// the attribute.
#[derive(Debug, Clone, PartialEq)]
pub struct MjcfError {
    /// The element, e.g. `geom` or `body "L_Knee"`.
    pub element: String,
    /// The attribute at fault, if any.
    pub attribute: Option<String>,
    /// What is wrong.
    pub message: String,
}

impl fmt::Display for MjcfError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match &self.attribute {
            Some(a) => write!(
                f,
                "MJCF <{}> attribute `{}`: {}",
                self.element, a, self.message
            ),
            None => write!(f, "MJCF <{}>: {}", self.element, self.message),
        }
    }
}

impl std::error::Error for MjcfError {}

fn err(element: &str, attribute: Option<&str>, message: impl Into<String>) -> MjcfError {
    MjcfError {
        element: element.to_string(),
        attribute: attribute.map(str::to_string),
        message: message.into(),
    }
}

/// The shape of one collision geom, in the geom's own frame (capsules along local z).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum GeomShape {
    /// A sphere of this radius.
    Sphere {
        /// Radius (m).
        radius: f32,
    },
    /// A capsule along local z: segment of length `2 half_length`, radius `radius`.
    Capsule {
        /// Radius (m).
        radius: f32,
        /// Half the length of the segment between the two cap centres (m).
        half_length: f32,
    },
    /// A box with these half extents.
    Box {
        /// Half extents along local x, y, z (m).
        half_extents: [f32; 3],
    },
}

impl GeomShape {
    /// Volume of the shape (m^3).
    pub fn volume(&self) -> f32 {
        use std::f32::consts::PI;
        match *self {
            GeomShape::Sphere { radius } => 4.0 / 3.0 * PI * radius.powi(3),
            GeomShape::Capsule {
                radius,
                half_length,
            } => PI * radius * radius * 2.0 * half_length + 4.0 / 3.0 * PI * radius.powi(3),
            GeomShape::Box { half_extents: h } => 8.0 * h[0] * h[1] * h[2],
        }
    }
}

/// One collision geom of a body.
#[derive(Debug, Clone, PartialEq)]
pub struct GeomDef {
    /// Shape in the geom frame.
    pub shape: GeomShape,
    /// Geom frame position in the body frame.
    pub pos: Vec3,
    /// Geom frame rotation in the body frame.
    pub quat: Quat,
    /// Density (kg/m^3).
    pub density: f32,
}

/// One hinge degree of freedom.
#[derive(Debug, Clone, PartialEq)]
pub struct HingeDef {
    /// Joint name.
    pub name: String,
    /// Unit axis in the body frame.
    pub axis: Vec3,
    /// Limits in radians, if limited.
    pub range: Option<[f32; 2]>,
    /// PD stiffness kp (N m / rad).
    pub stiffness: f32,
    /// PD damping kd (N m s / rad).
    pub damping: f32,
    /// Armature (kg m^2).
    pub armature: f32,
}

/// One body of the model.
#[derive(Debug, Clone, PartialEq)]
pub struct BodyDef {
    /// Body name.
    pub name: String,
    /// Index of the parent body in [`MjcfModel::bodies`], `None` for the root.
    pub parent: Option<usize>,
    /// Body frame position in the parent frame (world frame for the root).
    pub pos: Vec3,
    /// Body frame rotation in the parent frame.
    pub quat: Quat,
    /// Collision geoms.
    pub geoms: Vec<GeomDef>,
    /// Hinge joints to the parent, in file order (applied in that order).
    pub hinges: Vec<HingeDef>,
}

/// The bodies of an MJCF model in depth-first file order.
#[derive(Debug, Clone, PartialEq)]
pub struct MjcfModel {
    /// Bodies, depth-first; body 0 is the free root.
    pub bodies: Vec<BodyDef>,
}

impl MjcfModel {
    /// Reads an MJCF file.
    pub fn from_file(path: impl AsRef<Path>) -> Result<Self, MjcfError> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|e| {
            err(
                "mujoco",
                None,
                format!("cannot read {}: {e}", path.display()),
            )
        })?;
        Self::parse(&text)
    }

    /// Parses an MJCF document.
    pub fn parse(text: &str) -> Result<Self, MjcfError> {
        let doc = roxmltree::Document::parse(text)
            .map_err(|e| err("mujoco", None, format!("not well-formed XML: {e}")))?;
        let root = doc.root_element();
        if root.tag_name().name() != "mujoco" {
            return Err(err(
                root.tag_name().name(),
                None,
                "the document element must be <mujoco>",
            ));
        }
        let mut ctx = Context {
            radians: false,
            joint_default: Vec::new(),
            geom_default: Vec::new(),
        };
        for child in root.children().filter(|n| n.is_element()) {
            match child.tag_name().name() {
                "compiler" => {
                    if let Some(a) = child.attribute("angle") {
                        ctx.radians = match a {
                            "radian" => true,
                            "degree" => false,
                            _ => {
                                return Err(err(
                                    "compiler",
                                    Some("angle"),
                                    format!("expected \"radian\" or \"degree\", found {a:?}"),
                                ))
                            }
                        };
                    }
                    if child.attribute("eulerseq").is_some() {
                        return Err(err(
                            "compiler",
                            Some("eulerseq"),
                            "euler angles are not supported",
                        ));
                    }
                }
                "default" => read_default(child, &mut ctx)?,
                _ => {}
            }
        }
        let worldbody = root
            .children()
            .find(|n| n.has_tag_name("worldbody"))
            .ok_or_else(|| err("mujoco", None, "no <worldbody>"))?;
        let mut bodies = Vec::new();
        for child in worldbody.children().filter(|n| n.is_element()) {
            if child.tag_name().name() == "body" {
                if !bodies.is_empty() {
                    return Err(err(
                        &body_label(child),
                        None,
                        "a second top-level body; the simulator reads one character per file",
                    ));
                }
                read_body(child, None, &ctx, &mut bodies)?;
            }
        }
        if bodies.is_empty() {
            return Err(err("worldbody", None, "no <body>"));
        }
        Ok(MjcfModel { bodies })
    }

    /// Index of the body called `name`.
    pub fn body_index(&self, name: &str) -> Option<usize> {
        self.bodies.iter().position(|b| b.name == name)
    }

    /// Total number of hinge degrees of freedom.
    pub fn num_dofs(&self) -> usize {
        self.bodies.iter().map(|b| b.hinges.len()).sum()
    }

    /// Total mass from the geoms' volumes and densities (kg).
    pub fn total_mass(&self) -> f32 {
        self.bodies
            .iter()
            .flat_map(|b| b.geoms.iter())
            .map(|g| g.shape.volume() * g.density)
            .sum()
    }
}

struct Context {
    radians: bool,
    joint_default: Vec<(String, String)>,
    geom_default: Vec<(String, String)>,
}

fn read_default(node: roxmltree::Node, ctx: &mut Context) -> Result<(), MjcfError> {
    if node.attribute("class").is_some()
        && node.parent_element().map(|p| p.has_tag_name("default")) == Some(true)
    {
        return Err(err(
            "default",
            Some("class"),
            "nested default classes are not supported",
        ));
    }
    for child in node.children().filter(|n| n.is_element()) {
        let target = match child.tag_name().name() {
            "joint" => &mut ctx.joint_default,
            "geom" => &mut ctx.geom_default,
            "default" => {
                return Err(err(
                    "default",
                    Some("class"),
                    "nested default classes are not supported",
                ))
            }
            _ => continue,
        };
        for a in child.attributes() {
            target.push((a.name().to_string(), a.value().to_string()));
        }
    }
    Ok(())
}

fn body_label(node: roxmltree::Node) -> String {
    match node.attribute("name") {
        Some(n) => format!("body \"{n}\""),
        None => "body".to_string(),
    }
}

/// Attribute lookup with the top-level defaults as fallback.
struct Attrs<'a, 'input> {
    node: roxmltree::Node<'a, 'input>,
    defaults: &'a [(String, String)],
    label: String,
}

impl Attrs<'_, '_> {
    fn get(&self, name: &str) -> Option<&str> {
        self.node.attribute(name).or_else(|| {
            self.defaults
                .iter()
                .rev()
                .find(|(k, _)| k == name)
                .map(|(_, v)| v.as_str())
        })
    }

    fn floats(&self, name: &str) -> Result<Option<Vec<f32>>, MjcfError> {
        let Some(v) = self.get(name) else {
            return Ok(None);
        };
        v.split_whitespace()
            .map(|t| {
                t.parse::<f32>()
                    .ok()
                    .filter(|x| x.is_finite())
                    .ok_or_else(|| {
                        err(
                            &self.label,
                            Some(name),
                            format!("{t:?} is not a finite number"),
                        )
                    })
            })
            .collect::<Result<Vec<_>, _>>()
            .map(Some)
    }

    fn fixed<const N: usize>(&self, name: &str) -> Result<Option<[f32; N]>, MjcfError> {
        match self.floats(name)? {
            None => Ok(None),
            Some(v) if v.len() == N => {
                let mut out = [0.0; N];
                out.copy_from_slice(&v);
                Ok(Some(out))
            }
            Some(v) => Err(err(
                &self.label,
                Some(name),
                format!("expected {N} numbers, found {}", v.len()),
            )),
        }
    }

    fn scalar(&self, name: &str, default: f32) -> Result<f32, MjcfError> {
        Ok(self.fixed::<1>(name)?.map_or(default, |v| v[0]))
    }

    fn quat(&self) -> Result<Quat, MjcfError> {
        for unsupported in ["euler", "axisangle", "xyaxes", "zaxis"] {
            if self.node.attribute(unsupported).is_some() {
                return Err(err(
                    &self.label,
                    Some(unsupported),
                    "orientations other than `quat` are not supported",
                ));
            }
        }
        match self.fixed::<4>("quat")? {
            None => Ok(Quat::IDENTITY),
            Some([w, x, y, z]) => {
                let q = Quat::from_xyzw(x, y, z, w);
                let n = q.length();
                if n < 1e-6 {
                    return Err(err(&self.label, Some("quat"), "zero quaternion"));
                }
                Ok(q / n)
            }
        }
    }

    fn vec3(&self, name: &str) -> Result<Vec3, MjcfError> {
        Ok(self.fixed::<3>(name)?.map_or(Vec3::ZERO, Vec3::from_array))
    }
}

fn read_body(
    node: roxmltree::Node,
    parent: Option<usize>,
    ctx: &Context,
    bodies: &mut Vec<BodyDef>,
) -> Result<(), MjcfError> {
    let label = body_label(node);
    let attrs = Attrs {
        node,
        defaults: &[],
        label: label.clone(),
    };
    let name = node
        .attribute("name")
        .ok_or_else(|| err("body", Some("name"), "every body needs a name"))?
        .to_string();
    if bodies.iter().any(|b: &BodyDef| b.name == name) {
        return Err(err(&label, Some("name"), "body name appears twice"));
    }
    if node.attribute("childclass").is_some() {
        return Err(err(
            &label,
            Some("childclass"),
            "default classes are not supported",
        ));
    }
    let index = bodies.len();
    let mut body = BodyDef {
        name,
        parent,
        pos: attrs.vec3("pos")?,
        quat: attrs.quat()?,
        geoms: Vec::new(),
        hinges: Vec::new(),
    };
    let mut free = false;
    let mut children = Vec::new();
    for child in node.children().filter(|n| n.is_element()) {
        match child.tag_name().name() {
            "geom" => body.geoms.push(read_geom(child, &label, ctx)?),
            "freejoint" => free = true,
            "joint" => {
                let a = Attrs {
                    node: child,
                    defaults: &ctx.joint_default,
                    label: format!("joint in {label}"),
                };
                match a.get("type").unwrap_or("hinge") {
                    "free" => free = true,
                    "hinge" => body.hinges.push(read_hinge(&a, ctx)?),
                    other => {
                        return Err(err(
                            &a.label,
                            Some("type"),
                            format!("joint type {other:?} is not supported (hinge or free only)"),
                        ))
                    }
                }
            }
            "body" => children.push(child),
            "site" | "camera" | "light" => {}
            other => {
                return Err(err(
                    other,
                    None,
                    format!("element <{other}> inside {label} is not supported"),
                ))
            }
        }
    }
    match (parent, free) {
        (None, false) => {
            return Err(err(&label, None, "the root body needs a <freejoint/>"));
        }
        (Some(_), true) => {
            return Err(err(
                &label,
                None,
                "only the root body may have a free joint",
            ));
        }
        (None, true) if !body.hinges.is_empty() => {
            return Err(err(&label, None, "the root body may not have hinge joints"));
        }
        _ => {}
    }
    if parent.is_some() && body.hinges.len() != 3 {
        return Err(err(
            &label,
            None,
            format!(
                "has {} hinge joints; the simulator needs exactly 3 mutually orthogonal hinges per non-root body",
                body.hinges.len()
            ),
        ));
    }
    if body.hinges.len() == 3 {
        let [a, b, c] = [
            body.hinges[0].axis,
            body.hinges[1].axis,
            body.hinges[2].axis,
        ];
        if a.dot(b).abs() > 1e-3 || a.dot(c).abs() > 1e-3 || b.dot(c).abs() > 1e-3 {
            return Err(err(
                &label,
                None,
                "the 3 hinge axes must be mutually orthogonal",
            ));
        }
    }
    if body.geoms.is_empty() {
        return Err(err(
            &label,
            None,
            "a body needs at least one geom (its mass comes from geoms)",
        ));
    }
    bodies.push(body);
    for child in children {
        read_body(child, Some(index), ctx, bodies)?;
    }
    Ok(())
}

fn read_hinge(a: &Attrs, ctx: &Context) -> Result<HingeDef, MjcfError> {
    let name = a.node.attribute("name").unwrap_or("").to_string();
    let label = format!("joint \"{name}\"");
    let a = Attrs {
        node: a.node,
        defaults: a.defaults,
        label,
    };
    if a.vec3("pos")?.length() > 1e-6 {
        return Err(err(
            &a.label,
            Some("pos"),
            "hinges must sit at the body origin (pos 0 0 0)",
        ));
    }
    let axis = a.fixed::<3>("axis")?.map_or(Vec3::Z, Vec3::from_array);
    if axis.length() < 1e-6 {
        return Err(err(&a.label, Some("axis"), "zero axis"));
    }
    let limited = match a.get("limited") {
        None | Some("auto") => a.get("range").is_some(),
        Some("true") => true,
        Some("false") => false,
        Some(v) => {
            return Err(err(
                &a.label,
                Some("limited"),
                format!("unexpected value {v:?}"),
            ))
        }
    };
    let scale = if ctx.radians {
        1.0
    } else {
        std::f32::consts::PI / 180.0
    };
    let range = if limited {
        let r = a
            .fixed::<2>("range")?
            .ok_or_else(|| err(&a.label, Some("range"), "limited joint without a range"))?;
        if r[0] > r[1] {
            return Err(err(
                &a.label,
                Some("range"),
                "lower limit above upper limit",
            ));
        }
        Some([r[0] * scale, r[1] * scale])
    } else {
        None
    };
    let stiffness = a.scalar("stiffness", 0.0)?;
    let damping = a.scalar("damping", 0.0)?;
    let armature = a.scalar("armature", 0.0)?;
    for (n, v) in [
        ("stiffness", stiffness),
        ("damping", damping),
        ("armature", armature),
    ] {
        if v < 0.0 {
            return Err(err(&a.label, Some(n), "must not be negative"));
        }
    }
    Ok(HingeDef {
        name: a
            .label
            .trim_start_matches("joint ")
            .trim_matches('"')
            .to_string(),
        axis: axis.normalize(),
        range,
        stiffness,
        damping,
        armature,
    })
}

fn read_geom(node: roxmltree::Node, body_label: &str, ctx: &Context) -> Result<GeomDef, MjcfError> {
    let label = match node.attribute("name") {
        Some(n) => format!("geom \"{n}\" in {body_label}"),
        None => format!("geom in {body_label}"),
    };
    let a = Attrs {
        node,
        defaults: &ctx.geom_default,
        label,
    };
    let size = a.floats("size")?.unwrap_or_default();
    let need = |n: usize| -> Result<(), MjcfError> {
        if size.len() < n {
            Err(err(
                &a.label,
                Some("size"),
                format!("expected at least {n} numbers, found {}", size.len()),
            ))
        } else if size[..n].iter().any(|s| *s <= 0.0) {
            Err(err(&a.label, Some("size"), "sizes must be positive"))
        } else {
            Ok(())
        }
    };
    let fromto = a.fixed::<6>("fromto")?;
    let mut pos = a.vec3("pos")?;
    let mut quat = a.quat()?;
    let ty = a.get("type").unwrap_or("sphere");
    let shape = match (ty, fromto) {
        ("sphere", _) => {
            need(1)?;
            GeomShape::Sphere { radius: size[0] }
        }
        ("capsule" | "cylinder", Some(ft)) => {
            need(1)?;
            let p0 = Vec3::new(ft[0], ft[1], ft[2]);
            let p1 = Vec3::new(ft[3], ft[4], ft[5]);
            let d = p1 - p0;
            if d.length() < 1e-6 {
                return Err(err(&a.label, Some("fromto"), "the two end points coincide"));
            }
            pos = (p0 + p1) * 0.5;
            quat = Quat::from_rotation_arc(Vec3::Z, d.normalize());
            GeomShape::Capsule {
                radius: size[0],
                half_length: d.length() * 0.5,
            }
        }
        ("capsule" | "cylinder", None) => {
            need(2)?;
            GeomShape::Capsule {
                radius: size[0],
                half_length: size[1],
            }
        }
        ("box", _) => {
            need(3)?;
            GeomShape::Box {
                half_extents: [size[0], size[1], size[2]],
            }
        }
        (other, _) => {
            return Err(err(
                &a.label,
                Some("type"),
                format!("geom type {other:?} is not supported (sphere, capsule, cylinder, box)"),
            ))
        }
    };
    let density = match a.fixed::<1>("mass")? {
        Some([m]) if node.attribute("mass").is_some() => {
            if m <= 0.0 {
                return Err(err(&a.label, Some("mass"), "must be positive"));
            }
            m / shape.volume()
        }
        _ => {
            let d = a.scalar("density", 1000.0)?;
            if d <= 0.0 {
                return Err(err(&a.label, Some("density"), "must be positive"));
            }
            d
        }
    };
    Ok(GeomDef {
        shape,
        pos,
        quat,
        density,
    })
}
