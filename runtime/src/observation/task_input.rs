//! Small token inputs: text embedding, task-encoder input, object bounding box, flat terrain.

use glam::Vec3;

use crate::config::PoseInput;
use crate::error::{Error, Result};

use super::math::{
    body_rotation, check_bodies, check_finite_scalar, check_finite_slice, check_len,
    inverse_heading_quat, try_normalize_xyzw, vec3, write_tan_norm, write_vec3,
};
use super::BodyState;

/// Number of object classes in the object token's one-hot part (v1: 7).
pub const OBJECT_CLASSES: usize = 7;
/// Size of the object token: 8 corners (24), 6-D rotation (6), one-hot class (7) = 37.
pub const OBJECT_TOKEN_SIZE: usize = 24 + 6 + OBJECT_CLASSES;

/// Copies an externally computed text embedding (v1: 512 values) into the text token input.
/// Errors when the lengths differ or a value is not finite.
pub fn write_text_token(embedding: &[f32], out: &mut [f32]) -> Result<()> {
    check_len("embedding", embedding.len(), out.len())?;
    check_finite_slice("embedding", embedding)?;
    out.copy_from_slice(embedding);
    Ok(())
}

/// Writes the task encoder's input: `task_obs` followed by the current-pose part `pose` of the
/// root (body 0) and the head body `head_index` (`task_obs.len() + pose.size()` values):
/// world xyz of both ([`PoseInput::RootHeadCoords`], the paper's), their world z
/// ([`PoseInput::RootHeadHeights`]), or the root's z and the head minus the root in the root's
/// heading frame ([`PoseInput::HeadingCoords`]).
///
/// Errors when `out` has another length, `bodies` is empty, `head_index` is out of range, or a
/// used value is not finite.
pub fn task_encoder_input(
    task_obs: &[f32],
    bodies: &[BodyState],
    head_index: usize,
    pose: PoseInput,
    out: &mut [f32],
) -> Result<()> {
    check_len("out", out.len(), task_obs.len() + pose.size())?;
    check_finite_slice("task_obs", task_obs)?;
    if bodies.is_empty() {
        return Err(Error::argument(
            "bodies",
            "expected at least 1 body, found 0",
        ));
    }
    if head_index >= bodies.len() {
        return Err(Error::argument(
            "head_index",
            format!(
                "must be below the body count {}, found {head_index}",
                bodies.len()
            ),
        ));
    }
    let root = bodies[0].position;
    let head = bodies[head_index].position;
    check_finite_slice("bodies[0].position", &root)?;
    check_finite_slice("bodies[head_index].position", &head)?;
    let m = task_obs.len();
    out[..m].copy_from_slice(task_obs);
    let tail = &mut out[m..];
    match pose {
        PoseInput::RootHeadCoords => {
            tail[..3].copy_from_slice(&root);
            tail[3..].copy_from_slice(&head);
        }
        PoseInput::RootHeadHeights => {
            tail[0] = root[2];
            tail[1] = head[2];
        }
        PoseInput::HeadingCoords => {
            check_bodies("bodies", &bodies[..1], 1, false)?;
            let h_inv = inverse_heading_quat(body_rotation(&bodies[0]));
            tail[0] = root[2];
            write_vec3(h_inv.mul_vec3(vec3(head) - vec3(root)), &mut tail[1..]);
        }
    }
    Ok(())
}

/// An object described by its oriented bounding box, for the object token.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ObjectBox {
    /// World position of the box centre.
    pub position: [f32; 3],
    /// World rotation of the box (`[x, y, z, w]`, normalised before use).
    pub rotation: [f32; 4],
    /// Half sizes of the box along its own x, y, z axes.
    pub half_extents: [f32; 3],
    /// Object class, below [`OBJECT_CLASSES`].
    pub class: usize,
}

/// Writes the object token (37 values, docs/FORMAT.md) relative to the root body of `bodies`:
/// the 8 box corners minus the root position, rotated by the root's inverse heading `H^-1` (24),
/// then the 6-D rotation of `H^-1 * q_object` (6), then the one-hot `class` (7).
///
/// Corner `c` (0..8) is `centre + R (sx hx, sy hy, sz hz)` with `sx = -1` if bit 0 of `c` is 0
/// else `+1`, `sy` from bit 1, `sz` from bit 2 (x varies fastest).
pub fn write_object_token(bodies: &[BodyState], object: &ObjectBox, out: &mut [f32]) -> Result<()> {
    check_len("out", out.len(), OBJECT_TOKEN_SIZE)?;
    if bodies.is_empty() {
        return Err(Error::argument(
            "bodies",
            "expected at least 1 body, found 0",
        ));
    }
    check_bodies("bodies", &bodies[..1], 1, false)?;
    check_finite_slice("object.position", &object.position)?;
    check_finite_slice("object.half_extents", &object.half_extents)?;
    let Some(q) = try_normalize_xyzw(object.rotation) else {
        return Err(Error::argument(
            "object.rotation",
            format!(
                "{:?} is not a finite, normalisable quaternion",
                object.rotation
            ),
        ));
    };
    if object.class >= OBJECT_CLASSES {
        return Err(Error::argument(
            "object.class",
            format!("must be below {OBJECT_CLASSES}, found {}", object.class),
        ));
    }
    let root = &bodies[0];
    let h_inv = inverse_heading_quat(body_rotation(root));
    let rel = vec3(object.position) - vec3(root.position);
    let h = vec3(object.half_extents);
    for c in 0..8 {
        let sign = |bit: usize| if c & (1 << bit) == 0 { -1.0 } else { 1.0 };
        let local = Vec3::new(sign(0) * h.x, sign(1) * h.y, sign(2) * h.z);
        write_vec3(h_inv.mul_vec3(rel + q.mul_vec3(local)), &mut out[3 * c..]);
    }
    write_tan_norm(h_inv * q, &mut out[24..]);
    out[30..].fill(0.0);
    out[30 + object.class] = 1.0;
    Ok(())
}

/// Writes the terrain token for flat ground: every entry is the root height above the ground,
/// root z minus `ground_height` (`out` has the terrain token's size, v1: 256).
pub fn write_flat_terrain(bodies: &[BodyState], ground_height: f32, out: &mut [f32]) -> Result<()> {
    if bodies.is_empty() {
        return Err(Error::argument(
            "bodies",
            "expected at least 1 body, found 0",
        ));
    }
    check_finite_slice("bodies[0].position", &bodies[0].position)?;
    check_finite_scalar("ground_height", ground_height)?;
    out.fill(bodies[0].position[2] - ground_height);
    Ok(())
}
