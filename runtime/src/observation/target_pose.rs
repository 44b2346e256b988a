//! The joint-conditioning (target-pose) token of docs/FORMAT.md.

use glam::{Quat, Vec3};

use crate::config::Skeleton;
use crate::error::{Error, Result};

use super::math::{
    body_rotation, check_bodies, check_finite_scalar, check_len, heading_angle,
    inverse_heading_quat, try_normalize_xyzw, vec3, write_tan_norm, write_vec3,
};
use super::BodyState;

/// Features of one slot (translation or rotation) before its mask bit.
pub const SLOT_FEATURES: usize = 12;
/// Values of one entry: two slots of 12 features + 1 mask bit.
pub const ENTRY_SIZE: usize = 2 * (SLOT_FEATURES + 1);

/// The desired world pose of one body at the token's time.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct JointTarget {
    /// Skeleton index of the body; it must be one of the skeleton's conditioning bodies.
    pub body: usize,
    /// Target world position, if the position is constrained.
    pub position: Option<[f32; 3]>,
    /// Target world rotation (`[x, y, z, w]`, normalised before use), if constrained.
    pub rotation: Option<[f32; 4]>,
}

/// The desired pose at one future time: what one target-pose token describes.
///
/// Borrows its body targets, so a caller can keep them in a fixed array and build a `PoseTarget`
/// per step without allocating.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct PoseTarget<'a> {
    /// Seconds from now until the pose should be reached (e.g. `k * dt` for a near step).
    pub time_offset: f32,
    /// Per-body targets; each body at most once.
    pub bodies: &'a [JointTarget],
    /// Target root heading (yaw about world z, radians), if constrained.
    pub root_heading: Option<f32>,
    /// Target root velocity in the world xy plane (m/s), if constrained.
    pub root_velocity: Option<[f32; 2]>,
}

impl PoseTarget<'_> {
    /// Whether anything at all is constrained (a token with nothing set is masked).
    pub fn is_empty(&self) -> bool {
        self.root_heading.is_none()
            && self.root_velocity.is_none()
            && self
                .bodies
                .iter()
                .all(|b| b.position.is_none() && b.rotation.is_none())
    }
}

/// The skeleton-derived layout of the target-pose token: which bodies its entries describe.
/// Built once (it allocates); writing tokens does not allocate.
#[derive(Clone, Debug, PartialEq)]
pub struct TargetPoseLayout {
    /// Skeleton indices of the conditioning bodies, in token order.
    conditioning: Vec<usize>,
    /// Skeleton body names, for error messages.
    names: Vec<String>,
}

impl TargetPoseLayout {
    /// The layout of `skeleton` (its `conditioning_bodies`, in order). Errors when a conditioning
    /// body is not a body of the skeleton.
    pub fn new(skeleton: &Skeleton) -> Result<Self> {
        Ok(TargetPoseLayout {
            conditioning: skeleton.conditioning_indices()?,
            names: skeleton.bodies.iter().map(|b| b.name.clone()).collect(),
        })
    }

    /// Skeleton indices of the conditioning bodies, in token order.
    pub fn conditioning_indices(&self) -> &[usize] {
        &self.conditioning
    }

    /// Number of skeleton bodies that the current pose must have.
    pub fn num_bodies(&self) -> usize {
        self.names.len()
    }

    /// Values of one token: `(conditioning bodies + 1) * 26 + 2` (184 for v1).
    pub fn token_size(&self) -> usize {
        (self.conditioning.len() + 1) * ENTRY_SIZE + 2
    }

    /// Writes one target-pose token; see [`write_target_pose_token`].
    pub fn write(
        &self,
        current: &[BodyState],
        target: &PoseTarget<'_>,
        out: &mut [f32],
    ) -> Result<bool> {
        write_target_pose_token(self, current, target, out)
    }

    fn name(&self, body: usize) -> &str {
        self.names.get(body).map_or("?", |s| s.as_str())
    }
}

/// Writes the target-pose token for `target`, relative to the `current` pose, into `out`
/// (`layout.token_size()` values, 184 for v1), and returns whether the token is visible (`false`
/// when nothing is constrained; the token must then be masked).
///
/// With `H^-1` the current inverse heading, there is one 26-value entry per conditioning body (in
/// the skeleton's `conditioning_bodies` order) and then one for the root pseudo-body, each
/// `[translation slot (12), translation mask, rotation slot (12), rotation mask]`:
/// - real body, translation: `H^-1 (p_target - p_body)`, three zeros, `H^-1 (p_target - p_root)`,
///   three zeros; rotation: 6-D of `q_body^-1 * q_target`, then 6-D of `H^-1 * q_target`;
/// - root pseudo-body, translation: 6-D of the yaw rotation by `root_heading - current yaw`,
///   twice; rotation: `H^-1 (vx, vy, 0)`, three zeros, twice.
///
/// A slot's features are zero when its mask bit is 0. The token ends with `[time_offset, 1.0]`.
///
/// Errors (naming the argument) on a wrong `current` or `out` length, non-finite values,
/// unnormalisable rotations, and a target body that is not a conditioning body or appears twice.
pub fn write_target_pose_token(
    layout: &TargetPoseLayout,
    current: &[BodyState],
    target: &PoseTarget<'_>,
    out: &mut [f32],
) -> Result<bool> {
    check_bodies("current", current, layout.num_bodies(), false)?;
    check_len("out", out.len(), layout.token_size())?;
    check_finite_scalar("target.time_offset", target.time_offset)?;
    if let Some(h) = target.root_heading {
        check_finite_scalar("target.root_heading", h)?;
    }
    if let Some(v) = target.root_velocity {
        if !v.iter().all(|x| x.is_finite()) {
            return Err(Error::argument(
                "target.root_velocity",
                format!("must be finite, found {v:?}"),
            ));
        }
    }
    for (k, jt) in target.bodies.iter().enumerate() {
        if !layout.conditioning.contains(&jt.body) {
            return Err(Error::argument(
                "target.bodies",
                format!(
                    "body {} ({:?}) is not a conditioning body; the token describes {:?}",
                    jt.body,
                    layout.name(jt.body),
                    layout
                        .conditioning
                        .iter()
                        .map(|&i| layout.name(i))
                        .collect::<Vec<_>>()
                ),
            ));
        }
        if target.bodies[..k].iter().any(|o| o.body == jt.body) {
            return Err(Error::argument(
                "target.bodies",
                format!(
                    "body {} ({:?}) appears more than once",
                    jt.body,
                    layout.name(jt.body)
                ),
            ));
        }
        if let Some(p) = jt.position {
            if !p.iter().all(|x| x.is_finite()) {
                return Err(Error::argument(
                    "target.bodies",
                    format!(
                        "body {:?}: position {p:?} is not finite",
                        layout.name(jt.body)
                    ),
                ));
            }
        }
        if let Some(q) = jt.rotation {
            if try_normalize_xyzw(q).is_none() {
                return Err(Error::argument(
                    "target.bodies",
                    format!(
                        "body {:?}: rotation {q:?} is not a finite, normalisable quaternion",
                        layout.name(jt.body)
                    ),
                ));
            }
        }
    }

    out.fill(0.0);
    let root = &current[0];
    let root_pos = vec3(root.position);
    let root_rot = body_rotation(root);
    let h_inv = inverse_heading_quat(root_rot);
    let mut visible = false;

    for (e, &body) in layout.conditioning.iter().enumerate() {
        let entry = &mut out[e * ENTRY_SIZE..(e + 1) * ENTRY_SIZE];
        let Some(jt) = target.bodies.iter().find(|t| t.body == body) else {
            continue;
        };
        let cur = &current[body];
        if let Some(p) = jt.position {
            let p = vec3(p);
            write_vec3(h_inv.mul_vec3(p - vec3(cur.position)), &mut entry[0..]);
            write_vec3(h_inv.mul_vec3(p - root_pos), &mut entry[6..]);
            entry[SLOT_FEATURES] = 1.0;
            visible = true;
        }
        if let Some(q) = jt.rotation {
            let q = try_normalize_xyzw(q).unwrap_or(Quat::IDENTITY);
            let r = SLOT_FEATURES + 1;
            write_tan_norm(body_rotation(cur).conjugate() * q, &mut entry[r..]);
            write_tan_norm(h_inv * q, &mut entry[r + 6..]);
            entry[r + SLOT_FEATURES] = 1.0;
            visible = true;
        }
    }

    let e = layout.conditioning.len();
    let entry = &mut out[e * ENTRY_SIZE..(e + 1) * ENTRY_SIZE];
    if let Some(yaw) = target.root_heading {
        let rel = Quat::from_rotation_z(yaw - heading_angle(root_rot));
        write_tan_norm(rel, &mut entry[0..]);
        write_tan_norm(rel, &mut entry[6..]);
        entry[SLOT_FEATURES] = 1.0;
        visible = true;
    }
    if let Some([vx, vy]) = target.root_velocity {
        let r = SLOT_FEATURES + 1;
        let v = h_inv.mul_vec3(Vec3::new(vx, vy, 0.0));
        write_vec3(v, &mut entry[r..]);
        write_vec3(v, &mut entry[r + 6..]);
        entry[r + SLOT_FEATURES] = 1.0;
        visible = true;
    }

    let tail = e * ENTRY_SIZE + ENTRY_SIZE;
    out[tail] = target.time_offset;
    out[tail + 1] = 1.0;
    Ok(visible)
}
