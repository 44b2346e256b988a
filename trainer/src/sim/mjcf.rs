//! A loader for the MuJoCo MJCF subset that public humanoids use (docs/SIMULATOR.md).
//!
//! Read: `<compiler angle eulerseq inertiafromgeom coordinate="local">`; `<default>` classes,
//! nested, with `class` on elements and `childclass` on bodies (MuJoCo's inheritance: a class
//! starts from its parent's values, an element takes its own `class`, else the nearest
//! enclosing body's `childclass`, else the top-level class); nested `<body>` elements with
//! `name`, `pos` and an orientation (`quat`, `axisangle`, `euler`, `xyaxes` or `zaxis`); geoms
//! of type `sphere`, `capsule` (`fromto` or `size` + `pos`), `box` and `cylinder` (as a capsule
//! of the same radius and length) with `density` or `mass`; `<inertial>` (`mass`, `pos`,
//! `diaginertia` or `fullinertia`, an orientation), which replaces the geoms' densities as
//! MuJoCo's `inertiafromgeom="auto"` does; `hinge` joints with `axis`, `range`, `stiffness`,
//! `damping` and `armature`; one `freejoint` (or `joint type="free"`) on the root body;
//! `<site>` names and positions; `<motor>` (`gear`, `ctrlrange`: the hinge's effort limit)
//! and `<position>` (`kp`, `kv`, `gear`: the hinge's PD gains) actuators on hinges.
//!
//! Everything else inside a body that changes the physics (ellipsoids, meshes, slide or ball
//! joints, other actuator kinds, ...) is an error naming the line, the element and the
//! attribute; purely visual or bookkeeping elements (`camera`, `light`) and top-level sections
//! the simulator has no use for (`asset`, `contact`, `sensor`, `option`, ...) are ignored.

use std::collections::HashMap;
use std::fmt;
use std::path::Path;

use rapier3d::glamx::{Mat3, Quat, Vec3};

/// An error met while reading an MJCF document: names the line, the element and, where one is
/// at fault, the attribute.
#[derive(Debug, Clone, PartialEq)]
pub struct MjcfError {
    /// The element, e.g. `geom` or `body "L_Knee"`.
    pub element: String,
    /// The attribute at fault, if any.
    pub attribute: Option<String>,
    /// What is wrong.
    pub message: String,
    /// The line of the element in the file (1-based), where known.
    pub line: Option<u32>,
}

impl fmt::Display for MjcfError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "MJCF ")?;
        if let Some(line) = self.line {
            write!(f, "line {line} ")?;
        }
        match &self.attribute {
            Some(a) => write!(f, "<{}> attribute `{a}`: {}", self.element, self.message),
            None => write!(f, "<{}>: {}", self.element, self.message),
        }
    }
}

impl std::error::Error for MjcfError {}

impl MjcfError {
    /// An error about `element` (at `line`, where known).
    pub fn new(
        element: &str,
        attribute: Option<&str>,
        line: Option<u32>,
        message: impl Into<String>,
    ) -> Self {
        MjcfError {
            element: element.to_string(),
            attribute: attribute.map(str::to_string),
            message: message.into(),
            line,
        }
    }
}

type Node<'a, 'input> = roxmltree::Node<'a, 'input>;

/// The 1-based line where `node` starts.
fn line_of(node: Node) -> u32 {
    node.document().text_pos_at(node.range().start).row
}

/// An error at `node`.
fn err_at(
    node: Node,
    element: &str,
    attribute: Option<&str>,
    message: impl Into<String>,
) -> MjcfError {
    MjcfError::new(element, attribute, Some(line_of(node)), message)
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
    /// Largest torque an actuator on this hinge may apply (N m): `gear` times the largest
    /// `ctrlrange` of a `<motor>`, or of `forcerange` where limited; `None` when unlimited.
    /// Read and reported; the simulator's PD does not clamp its torque.
    pub effort_limit: Option<f32>,
    /// Line of the `<joint>` element in the file.
    pub line: u32,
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
    /// Mass and inertia from an `<inertial>` element (used instead of the geoms' densities).
    pub inertial: Option<InertialDef>,
    /// Named points on the body (`<site>`), e.g. a head or hand marker.
    pub sites: Vec<SiteDef>,
    /// Line of the `<body>` element in the file.
    pub line: u32,
}

/// A body's mass properties from `<inertial>`.
#[derive(Debug, Clone, PartialEq)]
pub struct InertialDef {
    /// Mass (kg).
    pub mass: f32,
    /// Centre of mass in the body frame (m).
    pub pos: Vec3,
    /// Inertia tensor about the centre of mass, in body-frame axes (kg m^2).
    pub inertia: Mat3,
}

/// A named point of a body (`<site>`).
#[derive(Debug, Clone, PartialEq)]
pub struct SiteDef {
    /// Site name (empty when unnamed).
    pub name: String,
    /// Position in the body frame (m).
    pub pos: Vec3,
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
            MjcfError::new(
                "mujoco",
                None,
                None,
                format!("cannot read {}: {e}", path.display()),
            )
        })?;
        Self::parse(&text)
    }

    /// Parses an MJCF document.
    pub fn parse(text: &str) -> Result<Self, MjcfError> {
        let doc = roxmltree::Document::parse(text).map_err(|e| {
            MjcfError::new(
                "mujoco",
                None,
                Some(e.pos().row),
                format!("not well-formed XML: {e}"),
            )
        })?;
        let root = doc.root_element();
        if root.tag_name().name() != "mujoco" {
            return Err(err_at(
                root,
                root.tag_name().name(),
                None,
                "the document element must be <mujoco>",
            ));
        }
        let mut ctx = Context {
            angle_scale: std::f32::consts::PI / 180.0,
            eulerseq: *b"xyz",
            inertia_from_geom: InertiaFromGeom::Auto,
            classes: HashMap::new(),
        };
        for child in root.children().filter(|n| n.is_element()) {
            match child.tag_name().name() {
                "compiler" => read_compiler(child, &mut ctx)?,
                "default" => read_default(child, None, &mut ctx.classes)?,
                _ => {}
            }
        }
        let worldbody = root
            .children()
            .find(|n| n.has_tag_name("worldbody"))
            .ok_or_else(|| err_at(root, "mujoco", None, "no <worldbody>"))?;
        let mut bodies = Vec::new();
        for child in worldbody.children().filter(|n| n.is_element()) {
            if child.tag_name().name() == "body" {
                if !bodies.is_empty() {
                    return Err(err_at(
                        child,
                        &body_label(child),
                        None,
                        "a second top-level body; the simulator reads one character per file",
                    ));
                }
                read_body(child, None, None, &ctx, &mut bodies)?;
            }
        }
        if bodies.is_empty() {
            return Err(err_at(worldbody, "worldbody", None, "no <body>"));
        }
        let mut model = MjcfModel { bodies };
        for section in root.children().filter(|n| n.has_tag_name("actuator")) {
            for child in section.children().filter(|n| n.is_element()) {
                read_actuator(child, &ctx, &mut model)?;
            }
        }
        Ok(model)
    }

    /// Index of the body called `name`.
    pub fn body_index(&self, name: &str) -> Option<usize> {
        self.bodies.iter().position(|b| b.name == name)
    }

    /// Total number of hinge degrees of freedom.
    pub fn num_dofs(&self) -> usize {
        self.bodies.iter().map(|b| b.hinges.len()).sum()
    }

    /// Mass of one body (kg): its `<inertial>` mass, else its geoms' volumes times densities.
    pub fn body_mass(&self, body: usize) -> f32 {
        let b = &self.bodies[body];
        match &b.inertial {
            Some(i) => i.mass,
            None => b.geoms.iter().map(|g| g.shape.volume() * g.density).sum(),
        }
    }

    /// Total mass (kg).
    pub fn total_mass(&self) -> f32 {
        (0..self.bodies.len()).map(|i| self.body_mass(i)).sum()
    }
}

#[derive(Clone, Copy, PartialEq)]
enum InertiaFromGeom {
    /// `<inertial>` where present, else the geoms (MuJoCo's default).
    Auto,
    /// Always the geoms.
    True,
    /// Always `<inertial>`; a body without one is an error.
    False,
}

struct Context {
    /// Radians per unit of the file's angles.
    angle_scale: f32,
    /// Axes of `euler` (lower case: rotating axes; upper case: fixed axes).
    eulerseq: [u8; 3],
    inertia_from_geom: InertiaFromGeom,
    /// Default classes by name (the top-level `<default>` is `main`).
    classes: HashMap<String, Class>,
}

/// One default class: per element tag, its attributes (inherited ones first).
#[derive(Clone, Default)]
struct Class {
    elements: HashMap<String, Vec<(String, String)>>,
}

impl Context {
    /// The default attributes for an element with tag `tag` at `node`, from its own `class`,
    /// else `childclass` (the enclosing body's), else `main`.
    fn defaults(
        &self,
        node: Node,
        tag: &str,
        childclass: Option<&str>,
    ) -> Result<&[(String, String)], MjcfError> {
        let name = node.attribute("class").or(childclass).unwrap_or("main");
        let class = match self.classes.get(name) {
            Some(c) => c,
            None if name == "main" => return Ok(&[]),
            None => {
                return Err(err_at(
                    node,
                    tag,
                    Some(if node.attribute("class").is_some() {
                        "class"
                    } else {
                        "childclass"
                    }),
                    format!("no default class {name:?}"),
                ))
            }
        };
        Ok(class.elements.get(tag).map_or(&[], |v| v.as_slice()))
    }
}

fn read_compiler(node: Node, ctx: &mut Context) -> Result<(), MjcfError> {
    if let Some(a) = node.attribute("angle") {
        ctx.angle_scale = match a {
            "radian" => 1.0,
            "degree" => std::f32::consts::PI / 180.0,
            _ => {
                return Err(err_at(
                    node,
                    "compiler",
                    Some("angle"),
                    format!("expected \"radian\" or \"degree\", found {a:?}"),
                ))
            }
        };
    }
    if let Some(seq) = node.attribute("eulerseq") {
        let bytes = seq.as_bytes();
        if bytes.len() != 3 || !bytes.iter().all(|c| b"xyzXYZ".contains(c)) {
            return Err(err_at(
                node,
                "compiler",
                Some("eulerseq"),
                format!("expected three of x, y, z, X, Y, Z, found {seq:?}"),
            ));
        }
        ctx.eulerseq = [bytes[0], bytes[1], bytes[2]];
    }
    if let Some(v) = node.attribute("inertiafromgeom") {
        ctx.inertia_from_geom = match v {
            "auto" => InertiaFromGeom::Auto,
            "true" => InertiaFromGeom::True,
            "false" => InertiaFromGeom::False,
            _ => {
                return Err(err_at(
                    node,
                    "compiler",
                    Some("inertiafromgeom"),
                    format!("expected \"auto\", \"true\" or \"false\", found {v:?}"),
                ))
            }
        };
    }
    if let Some(v) = node.attribute("coordinate") {
        if v != "local" {
            return Err(err_at(
                node,
                "compiler",
                Some("coordinate"),
                format!("only local coordinates are supported, found {v:?}"),
            ));
        }
    }
    for unsupported in ["settotalmass", "balanceinertia", "fitaabb", "fusestatic"] {
        if node.attribute(unsupported).is_some_and(|v| v != "false") {
            return Err(err_at(
                node,
                "compiler",
                Some(unsupported),
                "changes the model's physics and is not supported",
            ));
        }
    }
    Ok(())
}

/// Reads a `<default>` element and its nested classes: each class starts from a copy of its
/// parent's attributes and overrides them element by element.
fn read_default(
    node: Node,
    parent: Option<&Class>,
    classes: &mut HashMap<String, Class>,
) -> Result<(), MjcfError> {
    let name = match (node.attribute("class"), parent) {
        (Some(c), _) => c.to_string(),
        (None, None) => "main".to_string(),
        (None, Some(_)) => {
            return Err(err_at(
                node,
                "default",
                Some("class"),
                "a nested default needs a class name",
            ))
        }
    };
    if classes.contains_key(&name) {
        return Err(err_at(
            node,
            "default",
            Some("class"),
            format!("default class {name:?} is defined twice"),
        ));
    }
    let mut class = parent.cloned().unwrap_or_default();
    for child in node.children().filter(|n| n.is_element()) {
        let tag = child.tag_name().name();
        if tag == "default" {
            continue;
        }
        let attrs = class.elements.entry(tag.to_string()).or_default();
        for a in child.attributes() {
            attrs.push((a.name().to_string(), a.value().to_string()));
        }
    }
    classes.insert(name.clone(), class.clone());
    for child in node.children().filter(|n| n.has_tag_name("default")) {
        read_default(child, Some(&class), classes)?;
    }
    Ok(())
}

fn body_label(node: Node) -> String {
    match node.attribute("name") {
        Some(n) => format!("body \"{n}\""),
        None => "body".to_string(),
    }
}

/// Attribute lookup with the element's default class as fallback.
struct Attrs<'a, 'input> {
    node: Node<'a, 'input>,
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

    fn error(&self, attribute: Option<&str>, message: impl Into<String>) -> MjcfError {
        err_at(self.node, &self.label, attribute, message)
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
                    .ok_or_else(|| self.error(Some(name), format!("{t:?} is not a finite number")))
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
            Some(v) => Err(self.error(
                Some(name),
                format!("expected {N} numbers, found {}", v.len()),
            )),
        }
    }

    fn scalar(&self, name: &str, default: f32) -> Result<f32, MjcfError> {
        Ok(self.fixed::<1>(name)?.map_or(default, |v| v[0]))
    }

    /// The first number of an attribute that may hold several (MuJoCo's `gear` holds six).
    fn first(&self, name: &str, default: f32) -> Result<f32, MjcfError> {
        Ok(self
            .floats(name)?
            .and_then(|v| v.first().copied())
            .unwrap_or(default))
    }

    /// The `[low, high]` of attribute `range` where the element is limited: attribute `flag` is
    /// `true`, or `auto` / absent and `range` is given (MuJoCo's `autolimits`); `missing` is the
    /// error when it is limited without a range.
    fn limits(
        &self,
        flag: &str,
        range: &str,
        missing: &str,
    ) -> Result<Option<[f32; 2]>, MjcfError> {
        let limited = match self.get(flag) {
            None | Some("auto") => self.get(range).is_some(),
            Some("true") => true,
            Some("false") => false,
            Some(v) => return Err(self.error(Some(flag), format!("unexpected value {v:?}"))),
        };
        if !limited {
            return Ok(None);
        }
        let r = self
            .fixed::<2>(range)?
            .ok_or_else(|| self.error(Some(range), missing))?;
        Ok(Some(r))
    }

    fn vec3(&self, name: &str) -> Result<Vec3, MjcfError> {
        Ok(self.fixed::<3>(name)?.map_or(Vec3::ZERO, Vec3::from_array))
    }

    fn nonzero_axis(&self, name: &str, v: Vec3) -> Result<Vec3, MjcfError> {
        if v.length() < 1e-9 {
            return Err(self.error(Some(name), "zero vector"));
        }
        Ok(v.normalize())
    }

    /// The frame orientation: at most one of `quat` (w x y z), `axisangle`, `euler`, `xyaxes`
    /// and `zaxis`, as MuJoCo defines them; identity when none is given.
    fn orientation(&self, ctx: &Context) -> Result<Quat, MjcfError> {
        let given: Vec<&str> = ["quat", "axisangle", "euler", "xyaxes", "zaxis"]
            .into_iter()
            .filter(|k| self.get(k).is_some())
            .collect();
        if given.len() > 1 {
            return Err(self.error(
                Some(given[1]),
                format!("gives a second orientation beside `{}`", given[0]),
            ));
        }
        let Some(&kind) = given.first() else {
            return Ok(Quat::IDENTITY);
        };
        let q = match kind {
            "quat" => {
                let [w, x, y, z] = self.fixed::<4>("quat")?.expect("present");
                let q = Quat::from_xyzw(x, y, z, w);
                if q.length() < 1e-6 {
                    return Err(self.error(Some("quat"), "zero quaternion"));
                }
                q
            }
            "axisangle" => {
                let [x, y, z, angle] = self.fixed::<4>("axisangle")?.expect("present");
                let axis = self.nonzero_axis("axisangle", Vec3::new(x, y, z))?;
                Quat::from_axis_angle(axis, angle * ctx.angle_scale)
            }
            "euler" => {
                let angles = self.fixed::<3>("euler")?.expect("present");
                let mut q = Quat::IDENTITY;
                for (axis, angle) in ctx.eulerseq.iter().zip(angles) {
                    let unit = match axis.to_ascii_lowercase() {
                        b'x' => Vec3::X,
                        b'y' => Vec3::Y,
                        _ => Vec3::Z,
                    };
                    let r = Quat::from_axis_angle(unit, angle * ctx.angle_scale);
                    // Lower case: about the rotated frame's axis; upper case: the fixed one.
                    q = if axis.is_ascii_lowercase() {
                        q * r
                    } else {
                        r * q
                    };
                }
                q
            }
            "xyaxes" => {
                let v = self.fixed::<6>("xyaxes")?.expect("present");
                let x = self.nonzero_axis("xyaxes", Vec3::new(v[0], v[1], v[2]))?;
                let y = Vec3::new(v[3], v[4], v[5]);
                let y = self.nonzero_axis("xyaxes", y - x * x.dot(y))?;
                Quat::from_mat3(&Mat3::from_cols(x, y, x.cross(y)))
            }
            _ => {
                let z = self.nonzero_axis("zaxis", self.vec3("zaxis")?)?;
                Quat::from_rotation_arc(Vec3::Z, z)
            }
        };
        Ok(q.normalize())
    }
}

fn read_body(
    node: Node,
    parent: Option<usize>,
    childclass: Option<&str>,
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
        .ok_or_else(|| err_at(node, "body", Some("name"), "every body needs a name"))?
        .to_string();
    if bodies.iter().any(|b: &BodyDef| b.name == name) {
        return Err(attrs.error(Some("name"), "body name appears twice"));
    }
    let childclass = node.attribute("childclass").or(childclass);
    if let Some(c) = childclass {
        if c != "main" && !ctx.classes.contains_key(c) {
            return Err(attrs.error(Some("childclass"), format!("no default class {c:?}")));
        }
    }
    let index = bodies.len();
    let mut body = BodyDef {
        name,
        parent,
        pos: attrs.vec3("pos")?,
        quat: attrs.orientation(ctx)?,
        geoms: Vec::new(),
        hinges: Vec::new(),
        inertial: None,
        sites: Vec::new(),
        line: line_of(node),
    };
    let mut free = false;
    let mut children = Vec::new();
    for child in node.children().filter(|n| n.is_element()) {
        let tag = child.tag_name().name();
        match tag {
            "geom" => body.geoms.push(read_geom(child, &label, childclass, ctx)?),
            "freejoint" => free = true,
            "joint" => {
                let a = Attrs {
                    node: child,
                    defaults: ctx.defaults(child, "joint", childclass)?,
                    label: match child.attribute("name") {
                        Some(n) => format!("joint \"{n}\""),
                        None => format!("joint in {label}"),
                    },
                };
                match a.get("type").unwrap_or("hinge") {
                    "free" => free = true,
                    "hinge" => body.hinges.push(read_hinge(&a, ctx)?),
                    other => {
                        return Err(a.error(
                            Some("type"),
                            format!("joint type {other:?} is not supported (hinge or free only)"),
                        ))
                    }
                }
            }
            "inertial" => {
                if body.inertial.is_some() {
                    return Err(err_at(
                        child,
                        &format!("inertial in {label}"),
                        None,
                        "a second <inertial>",
                    ));
                }
                body.inertial = Some(read_inertial(child, &label, ctx)?);
            }
            "site" => {
                let a = Attrs {
                    node: child,
                    defaults: ctx.defaults(child, "site", childclass)?,
                    label: format!("site in {label}"),
                };
                body.sites.push(SiteDef {
                    name: child.attribute("name").unwrap_or("").to_string(),
                    pos: a.vec3("pos")?,
                });
            }
            "body" => children.push(child),
            "camera" | "light" => {}
            other => {
                return Err(err_at(
                    child,
                    other,
                    None,
                    format!("element <{other}> inside {label} is not supported"),
                ))
            }
        }
    }
    match (parent, free) {
        (None, false) => return Err(attrs.error(None, "the root body needs a <freejoint/>")),
        (Some(_), true) => {
            return Err(attrs.error(None, "only the root body may have a free joint"));
        }
        (None, true) if !body.hinges.is_empty() => {
            return Err(attrs.error(None, "the root body may not have hinge joints"));
        }
        _ => {}
    }
    match ctx.inertia_from_geom {
        InertiaFromGeom::True => body.inertial = None,
        InertiaFromGeom::False if body.inertial.is_none() => {
            return Err(attrs.error(
                None,
                "no <inertial>, and the compiler's inertiafromgeom=\"false\" asks for one",
            ));
        }
        _ => {}
    }
    if body.geoms.is_empty() && body.inertial.is_none() {
        return Err(attrs.error(
            None,
            "a body needs a geom or an <inertial> (its mass comes from one of them)",
        ));
    }
    bodies.push(body);
    for child in children {
        read_body(child, Some(index), childclass, ctx, bodies)?;
    }
    Ok(())
}

fn read_inertial(node: Node, body_label: &str, ctx: &Context) -> Result<InertialDef, MjcfError> {
    let a = Attrs {
        node,
        defaults: &[],
        label: format!("inertial in {body_label}"),
    };
    let mass = a
        .fixed::<1>("mass")?
        .ok_or_else(|| a.error(Some("mass"), "required"))?[0];
    if mass <= 0.0 {
        return Err(a.error(Some("mass"), "must be positive"));
    }
    let local = match (a.fixed::<3>("diaginertia")?, a.fixed::<6>("fullinertia")?) {
        (Some(d), None) => Mat3::from_diagonal(Vec3::from_array(d)),
        (None, Some([xx, yy, zz, xy, xz, yz])) => Mat3::from_cols(
            Vec3::new(xx, xy, xz),
            Vec3::new(xy, yy, yz),
            Vec3::new(xz, yz, zz),
        ),
        (Some(_), Some(_)) => {
            return Err(a.error(
                Some("fullinertia"),
                "give `diaginertia` or `fullinertia`, not both",
            ))
        }
        (None, None) => {
            return Err(a.error(
                Some("diaginertia"),
                "`diaginertia` or `fullinertia` required",
            ))
        }
    };
    let r = Mat3::from_quat(a.orientation(ctx)?);
    let inertia = r * local * r.transpose();
    let d = [inertia.x_axis.x, inertia.y_axis.y, inertia.z_axis.z];
    if d.iter().any(|v| *v <= 0.0)
        || d[0] + d[1] < d[2] * 0.999
        || d[0] + d[2] < d[1] * 0.999
        || d[1] + d[2] < d[0] * 0.999
    {
        return Err(a.error(
            None,
            format!("inertia {d:?} is not a physical inertia (positive, triangle inequality)"),
        ));
    }
    Ok(InertialDef {
        mass,
        pos: a.vec3("pos")?,
        inertia,
    })
}

fn read_hinge(a: &Attrs, ctx: &Context) -> Result<HingeDef, MjcfError> {
    if a.vec3("pos")?.length() > 1e-6 {
        return Err(a.error(
            Some("pos"),
            "hinges must sit at the body origin (pos 0 0 0)",
        ));
    }
    let axis = a.fixed::<3>("axis")?.map_or(Vec3::Z, Vec3::from_array);
    let axis = a.nonzero_axis("axis", axis)?;
    let range = match a.limits("limited", "range", "limited joint without a range")? {
        Some([lo, hi]) if lo > hi => {
            return Err(a.error(Some("range"), "lower limit above upper limit"));
        }
        Some([lo, hi]) => Some([lo * ctx.angle_scale, hi * ctx.angle_scale]),
        None => None,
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
            return Err(a.error(Some(n), "must not be negative"));
        }
    }
    Ok(HingeDef {
        name: a.node.attribute("name").unwrap_or("").to_string(),
        axis,
        range,
        stiffness,
        damping,
        armature,
        effort_limit: None,
        line: line_of(a.node),
    })
}

/// Reads one actuator: `<motor>` gives its hinge an effort limit, `<position>` its PD gains.
fn read_actuator(node: Node, ctx: &Context, model: &mut MjcfModel) -> Result<(), MjcfError> {
    let tag = node.tag_name().name();
    let a = Attrs {
        node,
        defaults: ctx.defaults(node, tag, None)?,
        label: match node.attribute("name") {
            Some(n) => format!("{tag} \"{n}\""),
            None => tag.to_string(),
        },
    };
    if !matches!(tag, "motor" | "position") {
        return Err(a.error(
            None,
            format!("actuator <{tag}> is not supported (motor or position on a hinge)"),
        ));
    }
    let joint = a.get("joint").ok_or_else(|| {
        a.error(
            Some("joint"),
            "the actuator must drive a hinge joint (tendons, sites and bodies are not supported)",
        )
    })?;
    let hinge = model
        .bodies
        .iter_mut()
        .flat_map(|b| b.hinges.iter_mut())
        .find(|h| h.name == joint)
        .ok_or_else(|| a.error(Some("joint"), format!("no hinge joint named {joint:?}")))?;
    let gear = a.first("gear", 1.0)?;
    if gear <= 0.0 {
        return Err(a.error(Some("gear"), "must be positive"));
    }
    let limit = |range: &str, limited: &str| -> Result<Option<f32>, MjcfError> {
        Ok(a.limits(limited, range, "limited without a range")?
            .map(|[lo, hi]| gear * lo.abs().max(hi.abs())))
    };
    let force = limit("forcerange", "forcelimited")?;
    if tag == "motor" {
        let ctrl = limit("ctrlrange", "ctrllimited")?;
        hinge.effort_limit = match (ctrl, force) {
            (Some(c), Some(f)) => Some(c.min(f)),
            (c, f) => c.or(f),
        };
        return Ok(());
    }
    // <position>: torque = gear * kp * (ctrl - gear * q) - gear * kv * gear * qdot, the PD on
    // the target ctrl / gear with gains kp gear^2 and kv gear^2.
    if hinge.stiffness > 0.0 {
        return Err(a.error(
            Some("kp"),
            format!(
                "joint {joint:?} has its own stiffness {} (the PD gain this simulator reads) \
                 beside this position actuator; keep one of the two",
                hinge.stiffness
            ),
        ));
    }
    let kp = a.scalar("kp", 1.0)?;
    let kv = a.scalar("kv", 0.0)?;
    if kp <= 0.0 || kv < 0.0 {
        return Err(a.error(Some("kp"), "kp must be positive and kv not negative"));
    }
    hinge.stiffness = kp * gear * gear;
    hinge.damping += kv * gear * gear;
    hinge.effort_limit = force;
    Ok(())
}

fn read_geom(
    node: Node,
    body_label: &str,
    childclass: Option<&str>,
    ctx: &Context,
) -> Result<GeomDef, MjcfError> {
    let a = Attrs {
        node,
        defaults: ctx.defaults(node, "geom", childclass)?,
        label: match node.attribute("name") {
            Some(n) => format!("geom \"{n}\" in {body_label}"),
            None => format!("geom in {body_label}"),
        },
    };
    let size = a.floats("size")?.unwrap_or_default();
    let need = |n: usize| -> Result<(), MjcfError> {
        if size.len() < n {
            Err(a.error(
                Some("size"),
                format!("expected at least {n} numbers, found {}", size.len()),
            ))
        } else if size[..n].iter().any(|s| *s <= 0.0) {
            Err(a.error(Some("size"), "sizes must be positive"))
        } else {
            Ok(())
        }
    };
    let fromto = a.fixed::<6>("fromto")?;
    let mut pos = a.vec3("pos")?;
    let mut quat = a.orientation(ctx)?;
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
                return Err(a.error(Some("fromto"), "the two end points coincide"));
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
            return Err(a.error(
                Some("type"),
                format!("geom type {other:?} is not supported (sphere, capsule, cylinder, box)"),
            ))
        }
    };
    let density = match a.fixed::<1>("mass")? {
        Some([m]) => {
            if m <= 0.0 {
                return Err(a.error(Some("mass"), "must be positive"));
            }
            m / shape.volume()
        }
        None => {
            let d = a.scalar("density", 1000.0)?;
            if d <= 0.0 {
                return Err(a.error(Some("density"), "must be positive"));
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
