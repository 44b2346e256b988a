//! BVH (Biovision hierarchy) motion files: a writer for [`Recording`]s, a small parser and
//! forward kinematics.
//!
//! Conventions of the files written here:
//! - **Y up, centimetres.** Our world is z up, x forward, y left, in metres; a world point
//!   `(x, y, z)` is written as `100 * (x, z, -y)` (a -90 degree turn about x, so the file stays
//!   right-handed). Blender's BVH importer with its defaults (forward -Z, up Y) maps this back to
//!   our axes exactly, so import with scale 0.01 to get metres.
//! - **Hierarchy from the character model:** one joint per body, named as the body, `OFFSET` the
//!   body's rest offset in its parent's frame; an `End Site` on each leaf.
//! - **Channels:** the root has `Xposition Yposition Zposition Zrotation Xrotation Yrotation`
//!   and its `OFFSET` is zero (its position channels are its world position); every other joint
//!   has `Zrotation Xrotation Yrotation`. Rotations are each body's rotation relative to its
//!   parent, `parent_world^-1 * child_world` (taken from the world rotations, not from the hinge
//!   angles), as Euler angles in degrees with `R = Rz * Rx * Ry`; successive frames pick the
//!   equivalent angles nearest the previous frame's, so curves do not jump by 360 degrees.
//!
//! The positions of non-root bodies are implied by the rest offsets, so [`Bvh::forward_kinematics`]
//! reproduces a recorded body position to within the simulator's joint separation.

use std::fmt::{self, Write as _};
use std::path::Path;

use anyhow::{bail, Context, Result};
use glam::{DMat3, DQuat, DVec3};
use tasktokens_runtime::format::write_atomically;

use super::recording::Recording;

/// BVH length units per metre (the files are in centimetres).
pub const BVH_UNITS_PER_METRE: f64 = 100.0;

/// Our world frame (z up, metres) to the BVH frame (Y up, centimetres): `100 * (x, z, -y)`.
pub fn world_to_bvh(p: [f64; 3]) -> [f64; 3] {
    let s = BVH_UNITS_PER_METRE;
    [s * p[0], s * p[2], -s * p[1]]
}

/// The BVH frame (Y up, centimetres) back to our world frame (z up, metres).
pub fn bvh_to_world(p: [f64; 3]) -> [f64; 3] {
    let s = 1.0 / BVH_UNITS_PER_METRE;
    [s * p[0], -s * p[2], s * p[1]]
}

/// The axis change from our world to the BVH frame as a rotation (-90 degrees about x).
fn axis_change() -> DQuat {
    DQuat::from_rotation_x(-std::f64::consts::FRAC_PI_2)
}

fn quat_xyzw(q: [f32; 4]) -> DQuat {
    DQuat::from_xyzw(q[0] as f64, q[1] as f64, q[2] as f64, q[3] as f64).normalize()
}

/// Euler angles (radians) `(z, x, y)` with `R = Rz(z) Rx(x) Ry(y)`.
fn euler_zxy(q: DQuat) -> [f64; 3] {
    let m = DMat3::from_quat(q);
    // Row r, column c of the matrix.
    let r = |row: usize, col: usize| m.col(col)[row];
    let sx = r(2, 1).clamp(-1.0, 1.0);
    let x = sx.asin();
    if sx.abs() < 1.0 - 1e-12 {
        [(-r(0, 1)).atan2(r(1, 1)), x, (-r(2, 0)).atan2(r(2, 2))]
    } else {
        // Gimbal lock (x = +-90 degrees): z and y turn about the same axis; put it all in z.
        [r(1, 0).atan2(r(0, 0)), x, 0.0]
    }
}

/// Of the two Euler triples of the same rotation, shifted by whole turns, the one nearest `prev`.
fn nearest_euler(e: [f64; 3], prev: Option<[f64; 3]>) -> [f64; 3] {
    use std::f64::consts::{PI, TAU};
    let Some(prev) = prev else { return e };
    let unwrap = |v: f64, p: f64| v - TAU * ((v - p) / TAU).round();
    let candidates = [e, [e[0] + PI, PI - e[1], e[2] + PI]];
    let mut best = e;
    let mut best_d = f64::INFINITY;
    for c in candidates {
        let u = [0, 1, 2].map(|k| unwrap(c[k], prev[k]));
        let d: f64 = (0..3).map(|k| (u[k] - prev[k]).powi(2)).sum();
        if d < best_d {
            best_d = d;
            best = u;
        }
    }
    best
}

fn fmt_num(out: &mut String, v: f64) {
    // Six decimals: 1e-8 m for positions in centimetres, 2e-8 rad for angles in degrees.
    let v = if v == 0.0 { 0.0 } else { v };
    let _ = write!(out, "{v:.6}");
}

/// The recording as BVH text (conventions in the module documentation).
pub fn to_bvh_string(rec: &Recording) -> Result<String> {
    rec.validate()?;
    if rec.is_empty() {
        bail!("the recording has no frames; a BVH file needs at least one");
    }
    let sk = &rec.skeleton;
    let n = sk.num_bodies();
    let children: Vec<Vec<usize>> = (0..n)
        .map(|i| (0..n).filter(|&c| sk.parents[c] == Some(i)).collect())
        .collect();
    let mut out = String::new();
    out.push_str("HIERARCHY\n");
    // Depth-first joint order of the file (channel order of the frames).
    let mut order = Vec::with_capacity(n);
    fn write_joint(
        out: &mut String,
        rec: &Recording,
        children: &[Vec<usize>],
        order: &mut Vec<usize>,
        i: usize,
        depth: usize,
    ) {
        let sk = &rec.skeleton;
        let pad = "\t".repeat(depth);
        order.push(i);
        let kind = if depth == 0 { "ROOT" } else { "JOINT" };
        let _ = writeln!(out, "{pad}{kind} {}", sk.names[i]);
        let _ = writeln!(out, "{pad}{{");
        let offset = if depth == 0 {
            [0.0; 3]
        } else {
            world_to_bvh(sk.rest_offsets[i].map(f64::from))
        };
        let write_offset = |out: &mut String, pad: &str, o: [f64; 3]| {
            let _ = write!(out, "{pad}\tOFFSET");
            for v in o {
                out.push(' ');
                fmt_num(out, v);
            }
            out.push('\n');
        };
        write_offset(out, &pad, offset);
        if depth == 0 {
            let _ = writeln!(
                out,
                "{pad}\tCHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation"
            );
        } else {
            let _ = writeln!(out, "{pad}\tCHANNELS 3 Zrotation Xrotation Yrotation");
        }
        for &c in &children[i] {
            write_joint(out, rec, children, order, c, depth + 1);
        }
        if children[i].is_empty() {
            let tip = sk.end_sites[i].unwrap_or([0.0, 0.0, 0.05]);
            let _ = writeln!(out, "{pad}\tEnd Site");
            let _ = writeln!(out, "{pad}\t{{");
            write_offset(out, &format!("{pad}\t"), world_to_bvh(tip.map(f64::from)));
            let _ = writeln!(out, "{pad}\t}}");
        }
        let _ = writeln!(out, "{pad}}}");
    }
    write_joint(&mut out, rec, &children, &mut order, 0, 0);
    let _ = writeln!(out, "MOTION");
    let _ = writeln!(out, "Frames: {}", rec.num_frames());
    let _ = writeln!(out, "Frame Time: {:.8}", rec.frame_time);
    let c = axis_change();
    let ci = c.inverse();
    let mut prev: Vec<Option<[f64; 3]>> = vec![None; n];
    for frame in &rec.frames {
        let world: Vec<DQuat> = frame
            .iter()
            .map(|s| c * quat_xyzw(s.rotation) * ci)
            .collect();
        let mut first = true;
        let mut sep = |out: &mut String| {
            if !first {
                out.push(' ');
            }
            first = false;
        };
        for &i in &order {
            let local = match sk.parents[i] {
                None => {
                    for v in world_to_bvh(frame[i].position.map(f64::from)) {
                        sep(&mut out);
                        fmt_num(&mut out, v);
                    }
                    world[i]
                }
                Some(p) => world[p].inverse() * world[i],
            };
            let e = nearest_euler(euler_zxy(local.normalize()), prev[i]);
            prev[i] = Some(e);
            for v in e {
                sep(&mut out);
                fmt_num(&mut out, v.to_degrees());
            }
        }
        out.push('\n');
    }
    Ok(out)
}

/// Writes the recording as a BVH file (through a temporary file and a rename).
pub fn write_bvh(rec: &Recording, path: impl AsRef<Path>) -> Result<()> {
    let path = path.as_ref();
    let text = to_bvh_string(rec).with_context(|| format!("BVH {}", path.display()))?;
    write_atomically(path, text.as_bytes())?;
    Ok(())
}

/// A BVH parse error at a line (1-based).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct BvhError {
    /// The line at fault (1-based; the last line for an unexpected end of file).
    pub line: usize,
    /// What is wrong.
    pub message: String,
}

impl fmt::Display for BvhError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "BVH line {}: {}", self.line, self.message)
    }
}

impl std::error::Error for BvhError {}

/// One channel of a BVH joint.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BvhChannel {
    /// Translation along X.
    Xposition,
    /// Translation along Y.
    Yposition,
    /// Translation along Z.
    Zposition,
    /// Rotation about X (degrees).
    Xrotation,
    /// Rotation about Y (degrees).
    Yrotation,
    /// Rotation about Z (degrees).
    Zrotation,
}

impl BvhChannel {
    fn parse(s: &str) -> Option<Self> {
        Some(match s {
            "Xposition" => Self::Xposition,
            "Yposition" => Self::Yposition,
            "Zposition" => Self::Zposition,
            "Xrotation" => Self::Xrotation,
            "Yrotation" => Self::Yrotation,
            "Zrotation" => Self::Zrotation,
            _ => return None,
        })
    }

    fn axis(self) -> DVec3 {
        match self {
            Self::Xposition | Self::Xrotation => DVec3::X,
            Self::Yposition | Self::Yrotation => DVec3::Y,
            Self::Zposition | Self::Zrotation => DVec3::Z,
        }
    }

    fn is_rotation(self) -> bool {
        matches!(self, Self::Xrotation | Self::Yrotation | Self::Zrotation)
    }
}

/// One joint of a parsed BVH hierarchy.
#[derive(Clone, Debug, PartialEq)]
pub struct BvhJoint {
    /// Joint name.
    pub name: String,
    /// Parent joint index (`None` for the root); parents come before children.
    pub parent: Option<usize>,
    /// Offset from the parent joint in the parent's frame (file units).
    pub offset: [f64; 3],
    /// Channels in file order.
    pub channels: Vec<BvhChannel>,
    /// Index of this joint's first channel within a frame's values.
    pub first_channel: usize,
    /// End site offset, for joints that end in one.
    pub end_site: Option<[f64; 3]>,
}

/// A parsed BVH file: hierarchy and motion.
#[derive(Clone, Debug, PartialEq)]
pub struct Bvh {
    /// Joints in file (depth-first) order.
    pub joints: Vec<BvhJoint>,
    /// Seconds per frame.
    pub frame_time: f64,
    /// Channel values per frame (all joints' channels in file order).
    pub frames: Vec<Vec<f64>>,
}

/// World pose of a joint from [`Bvh::forward_kinematics`] (BVH frame and units).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct JointPose {
    /// Joint position.
    pub position: DVec3,
    /// Joint rotation.
    pub rotation: DQuat,
}

struct Tokens<'a> {
    toks: Vec<(usize, &'a str)>,
    pos: usize,
    last_line: usize,
}

impl<'a> Tokens<'a> {
    fn err(&self, line: usize, message: impl Into<String>) -> BvhError {
        BvhError {
            line,
            message: message.into(),
        }
    }

    fn next(&mut self, what: &str) -> Result<(usize, &'a str), BvhError> {
        let t = self.toks.get(self.pos).copied().ok_or_else(|| {
            self.err(
                self.last_line,
                format!("unexpected end of file, expected {what}"),
            )
        })?;
        self.pos += 1;
        Ok(t)
    }

    fn expect(&mut self, word: &str) -> Result<usize, BvhError> {
        let (line, t) = self.next(&format!("`{word}`"))?;
        if t != word {
            return Err(self.err(line, format!("expected `{word}`, found `{t}`")));
        }
        Ok(line)
    }

    fn number(&mut self, what: &str) -> Result<f64, BvhError> {
        let (line, t) = self.next(what)?;
        let v: f64 = t
            .parse()
            .map_err(|_| self.err(line, format!("expected {what}, found `{t}`")))?;
        if !v.is_finite() {
            return Err(self.err(line, format!("{what} `{t}` is not finite")));
        }
        Ok(v)
    }

    fn offset(&mut self) -> Result<[f64; 3], BvhError> {
        self.expect("OFFSET")?;
        Ok([
            self.number("an OFFSET x value")?,
            self.number("an OFFSET y value")?,
            self.number("an OFFSET z value")?,
        ])
    }
}

impl Bvh {
    /// Reads and parses a BVH file.
    pub fn from_file(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("cannot read {}", path.display()))?;
        Self::parse(&text).with_context(|| format!("BVH {}", path.display()))
    }

    /// Parses BVH text (one `ROOT`; each frame of motion on its own line).
    pub fn parse(text: &str) -> Result<Self, BvhError> {
        let lines: Vec<&str> = text.lines().collect();
        let motion_line = lines
            .iter()
            .position(|l| l.split_whitespace().next() == Some("MOTION"));
        let hierarchy_end = motion_line.unwrap_or(lines.len());
        let mut toks = Tokens {
            toks: lines[..hierarchy_end]
                .iter()
                .enumerate()
                .flat_map(|(i, l)| l.split_whitespace().map(move |t| (i + 1, t)))
                .collect(),
            pos: 0,
            last_line: hierarchy_end.max(1),
        };
        toks.expect("HIERARCHY")?;
        let mut joints: Vec<BvhJoint> = Vec::new();
        let mut num_channels = 0usize;
        let (line, t) = toks.next("`ROOT`")?;
        if t != "ROOT" {
            return Err(toks.err(line, format!("expected `ROOT`, found `{t}`")));
        }
        Self::parse_joint(&mut toks, &mut joints, &mut num_channels, None)?;
        if let Some(&(line, t)) = toks.toks.get(toks.pos) {
            return Err(toks.err(
                line,
                format!("expected `MOTION` after the root joint, found `{t}` (one ROOT only)"),
            ));
        }
        let Some(motion_line) = motion_line else {
            return Err(toks.err(lines.len().max(1), "no `MOTION` section"));
        };
        if lines[motion_line].split_whitespace().count() != 1 {
            return Err(toks.err(motion_line + 1, "`MOTION` must stand alone on its line"));
        }
        // Motion: `Frames: N`, `Frame Time: t`, then one line per frame.
        let mut rest = lines
            .iter()
            .enumerate()
            .skip(motion_line + 1)
            .map(|(i, l)| (i + 1, l.split_whitespace().collect::<Vec<_>>()))
            .filter(|(_, t)| !t.is_empty());
        let eof = lines.len().max(1);
        let (line, t) = rest
            .next()
            .ok_or_else(|| toks.err(eof, "unexpected end of file, expected `Frames:`"))?;
        let num_frames: usize = match t.as_slice() {
            ["Frames:", n] => n
                .parse()
                .map_err(|_| toks.err(line, format!("`Frames:` count `{n}` is not a count")))?,
            _ => {
                return Err(toks.err(
                    line,
                    format!("expected `Frames: N`, found `{}`", t.join(" ")),
                ))
            }
        };
        let (line, t) = rest
            .next()
            .ok_or_else(|| toks.err(eof, "unexpected end of file, expected `Frame Time:`"))?;
        let frame_time: f64 = match t.as_slice() {
            ["Frame", "Time:", v] => v
                .parse()
                .ok()
                .filter(|v: &f64| v.is_finite() && *v > 0.0)
                .ok_or_else(|| {
                    toks.err(line, format!("frame time `{v}` is not a positive number"))
                })?,
            _ => {
                return Err(toks.err(
                    line,
                    format!("expected `Frame Time: seconds`, found `{}`", t.join(" ")),
                ))
            }
        };
        let mut frames = Vec::with_capacity(num_frames);
        let mut last = line;
        for (line, t) in rest {
            last = line;
            if frames.len() == num_frames {
                return Err(toks.err(
                    line,
                    format!("more frames than the {num_frames} that `Frames:` announces"),
                ));
            }
            if t.len() != num_channels {
                return Err(toks.err(
                    line,
                    format!(
                        "frame {} has {} values, the hierarchy has {num_channels} channels",
                        frames.len(),
                        t.len()
                    ),
                ));
            }
            let mut values = Vec::with_capacity(num_channels);
            for v in t {
                let x: f64 = v
                    .parse()
                    .ok()
                    .filter(|x: &f64| x.is_finite())
                    .ok_or_else(|| toks.err(line, format!("`{v}` is not a finite number")))?;
                values.push(x);
            }
            frames.push(values);
        }
        if frames.len() != num_frames {
            return Err(toks.err(
                last,
                format!(
                    "`Frames:` announces {num_frames} frames, the file has {}",
                    frames.len()
                ),
            ));
        }
        Ok(Bvh {
            joints,
            frame_time,
            frames,
        })
    }

    /// Parses a joint after its `ROOT`/`JOINT` keyword: name, `{`, body, `}`.
    fn parse_joint(
        toks: &mut Tokens<'_>,
        joints: &mut Vec<BvhJoint>,
        num_channels: &mut usize,
        parent: Option<usize>,
    ) -> Result<(), BvhError> {
        let (line, name) = toks.next("a joint name")?;
        if name == "{" || name == "}" {
            return Err(toks.err(line, "expected a joint name"));
        }
        if joints.iter().any(|j| j.name == name) {
            return Err(toks.err(line, format!("a second joint named `{name}`")));
        }
        toks.expect("{")?;
        let offset = toks.offset()?;
        toks.expect("CHANNELS")?;
        let (line, n) = toks.next("a channel count")?;
        let n: usize = n
            .parse()
            .map_err(|_| toks.err(line, format!("channel count `{n}` is not a count")))?;
        if n > 6 {
            return Err(toks.err(line, format!("{n} channels; a joint has at most 6")));
        }
        let mut channels = Vec::with_capacity(n);
        for _ in 0..n {
            let (line, c) = toks.next("a channel name")?;
            let ch = BvhChannel::parse(c).ok_or_else(|| {
                toks.err(
                    line,
                    format!(
                        "unknown channel `{c}` (expected X/Y/Z followed by position or rotation)"
                    ),
                )
            })?;
            if channels.contains(&ch) {
                return Err(toks.err(line, format!("channel `{c}` appears twice")));
            }
            channels.push(ch);
        }
        let index = joints.len();
        joints.push(BvhJoint {
            name: name.to_string(),
            parent,
            offset,
            channels,
            first_channel: *num_channels,
            end_site: None,
        });
        *num_channels += n;
        loop {
            let (line, t) = toks.next("`JOINT`, `End Site` or `}`")?;
            match t {
                "JOINT" => Self::parse_joint(toks, joints, num_channels, Some(index))?,
                "End" => {
                    toks.expect("Site")?;
                    toks.expect("{")?;
                    let o = toks.offset()?;
                    toks.expect("}")?;
                    if joints[index].end_site.is_some() {
                        return Err(toks.err(line, "a second `End Site` in one joint"));
                    }
                    joints[index].end_site = Some(o);
                }
                "}" => return Ok(()),
                _ => {
                    return Err(toks.err(
                        line,
                        format!("expected `JOINT`, `End Site` or `}}`, found `{t}`"),
                    ))
                }
            }
        }
    }

    /// Total channels per frame.
    pub fn num_channels(&self) -> usize {
        self.joints.iter().map(|j| j.channels.len()).sum()
    }

    /// Index of the joint called `name`.
    pub fn joint_index(&self, name: &str) -> Option<usize> {
        self.joints.iter().position(|j| j.name == name)
    }

    /// World pose of every joint at `frame` (BVH frame and units): a joint sits at its parent's
    /// position plus the parent's rotation applied to `OFFSET` plus its position channels, and
    /// turns by its rotation channels composed in file order.
    ///
    /// # Panics
    /// When `frame` is out of range.
    pub fn forward_kinematics(&self, frame: usize) -> Vec<JointPose> {
        let values = &self.frames[frame];
        let mut out: Vec<JointPose> = Vec::with_capacity(self.joints.len());
        for j in &self.joints {
            let mut t = DVec3::from_array(j.offset);
            let mut r = DQuat::IDENTITY;
            for (k, ch) in j.channels.iter().enumerate() {
                let v = values[j.first_channel + k];
                if ch.is_rotation() {
                    r *= DQuat::from_axis_angle(ch.axis(), v.to_radians());
                } else {
                    t += ch.axis() * v;
                }
            }
            let pose = match j.parent {
                None => JointPose {
                    position: t,
                    rotation: r,
                },
                Some(p) => {
                    let pp = out[p];
                    JointPose {
                        position: pp.position + pp.rotation * t,
                        rotation: (pp.rotation * r).normalize(),
                    }
                }
            };
            out.push(pose);
        }
        out
    }
}
