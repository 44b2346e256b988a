//! Quaternion helpers shared by every observation: the heading (yaw) frame, the tangent-normal
//! 6-D rotation, conversions between the stored `[x, y, z, w]` layout and [`glam::Quat`], and the
//! input checks that every observation function applies.

use glam::{Quat, Vec3};

use crate::error::{Error, Result};

use super::BodyState;

/// Squared quaternion norms below this are treated as unnormalisable.
const MIN_QUAT_NORM_SQUARED: f32 = 1e-12;

/// A [`glam::Quat`] from a quaternion stored `[x, y, z, w]` (not normalised).
pub fn quat_from_xyzw(q: [f32; 4]) -> Quat {
    Quat::from_xyzw(q[0], q[1], q[2], q[3])
}

/// The `[x, y, z, w]` storage of a [`glam::Quat`].
pub fn quat_to_xyzw(q: Quat) -> [f32; 4] {
    [q.x, q.y, q.z, q.w]
}

/// Normalises a stored `[x, y, z, w]` quaternion, or returns `None` when it is non-finite or too
/// close to zero to define a rotation.
pub fn try_normalize_xyzw(q: [f32; 4]) -> Option<Quat> {
    if !q.iter().all(|v| v.is_finite()) {
        return None;
    }
    let n2 = q.iter().map(|v| v * v).sum::<f32>();
    if !n2.is_finite() || n2 < MIN_QUAT_NORM_SQUARED {
        return None;
    }
    Some(quat_from_xyzw(q) * (1.0 / n2.sqrt()))
}

/// Yaw of a rotation about world z, from its rotated x axis: `atan2((R x)_y, (R x)_x)`
/// (the public `calc_heading`). `q` must be a unit quaternion.
pub fn heading_angle(q: Quat) -> f32 {
    let x = q.mul_vec3(Vec3::X);
    x.y.atan2(x.x)
}

/// The yaw-only (heading) part of a unit rotation: a rotation about world z by [`heading_angle`].
pub fn heading_quat(q: Quat) -> Quat {
    Quat::from_rotation_z(heading_angle(q))
}

/// The inverse of [`heading_quat`]: rotating by it expresses world vectors in the heading frame.
pub fn inverse_heading_quat(q: Quat) -> Quat {
    Quat::from_rotation_z(-heading_angle(q))
}

/// Tangent-normal 6-D representation of a unit rotation: `[R (1,0,0), R (0,0,1)]`.
pub fn tan_norm(q: Quat) -> [f32; 6] {
    let t = q.mul_vec3(Vec3::X);
    let n = q.mul_vec3(Vec3::Z);
    [t.x, t.y, t.z, n.x, n.y, n.z]
}

/// Writes [`tan_norm`] of `q` into the first 6 values of `out`.
pub(crate) fn write_tan_norm(q: Quat, out: &mut [f32]) {
    out[..6].copy_from_slice(&tan_norm(q));
}

/// Writes a vector's 3 components into the first 3 values of `out`.
pub(crate) fn write_vec3(v: Vec3, out: &mut [f32]) {
    out[0] = v.x;
    out[1] = v.y;
    out[2] = v.z;
}

/// Checks that `out` holds exactly `expected` values.
pub(crate) fn check_len(name: &str, found: usize, expected: usize) -> Result<()> {
    if found != expected {
        return Err(Error::argument(
            name,
            format!("expected length {expected}, found {found}"),
        ));
    }
    Ok(())
}

/// Checks that a scalar argument is finite.
pub(crate) fn check_finite_scalar(name: &str, v: f32) -> Result<()> {
    if !v.is_finite() {
        return Err(Error::argument(name, format!("must be finite, found {v}")));
    }
    Ok(())
}

/// Checks that every value of a slice argument is finite.
pub(crate) fn check_finite_slice(name: &str, values: &[f32]) -> Result<()> {
    if let Some((i, v)) = values.iter().enumerate().find(|(_, v)| !v.is_finite()) {
        return Err(Error::argument(
            name,
            format!("value {i} must be finite, found {v}"),
        ));
    }
    Ok(())
}

/// Checks a body-state slice: its length, finite positions and rotations (and velocities when
/// `velocities` is set), and normalisable rotations.
pub(crate) fn check_bodies(
    name: &str,
    bodies: &[BodyState],
    expected: usize,
    velocities: bool,
) -> Result<()> {
    if bodies.len() != expected {
        return Err(Error::argument(
            name,
            format!(
                "expected {expected} bodies (one per skeleton body), found {}",
                bodies.len()
            ),
        ));
    }
    for (i, b) in bodies.iter().enumerate() {
        if !b.position.iter().all(|v| v.is_finite()) {
            return Err(Error::argument(
                name,
                format!("body {i}: position {:?} is not finite", b.position),
            ));
        }
        if try_normalize_xyzw(b.rotation).is_none() {
            return Err(Error::argument(
                name,
                format!(
                    "body {i}: rotation {:?} is not a finite, normalisable quaternion",
                    b.rotation
                ),
            ));
        }
        if velocities {
            if !b.linear_velocity.iter().all(|v| v.is_finite()) {
                return Err(Error::argument(
                    name,
                    format!(
                        "body {i}: linear velocity {:?} is not finite",
                        b.linear_velocity
                    ),
                ));
            }
            if !b.angular_velocity.iter().all(|v| v.is_finite()) {
                return Err(Error::argument(
                    name,
                    format!(
                        "body {i}: angular velocity {:?} is not finite",
                        b.angular_velocity
                    ),
                ));
            }
        }
    }
    Ok(())
}

/// The unit rotation of an already checked body.
pub(crate) fn body_rotation(b: &BodyState) -> Quat {
    try_normalize_xyzw(b.rotation).unwrap_or(Quat::IDENTITY)
}

/// Position of a body as a [`Vec3`].
pub(crate) fn vec3(v: [f32; 3]) -> Vec3 {
    Vec3::from_array(v)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f32::consts::FRAC_PI_2;

    fn close(a: &[f32], b: &[f32]) -> bool {
        a.len() == b.len() && a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-6)
    }

    #[test]
    fn tan_norm_of_identity_and_yaw_90() {
        assert!(close(
            &tan_norm(Quat::IDENTITY),
            &[1.0, 0.0, 0.0, 0.0, 0.0, 1.0]
        ));
        let q = Quat::from_rotation_z(FRAC_PI_2);
        assert!(close(&tan_norm(q), &[0.0, 1.0, 0.0, 0.0, 0.0, 1.0]));
        // 90 deg about x: x stays, z goes to -y.
        let q = Quat::from_rotation_x(FRAC_PI_2);
        assert!(close(&tan_norm(q), &[1.0, 0.0, 0.0, 0.0, -1.0, 0.0]));
    }

    #[test]
    fn heading_ignores_tilt() {
        let yaw = 0.7_f32;
        let q =
            Quat::from_rotation_z(yaw) * Quat::from_rotation_y(0.3) * Quat::from_rotation_x(-0.2);
        // The rotated x axis projected on the ground plane: with a pitch about y its direction stays
        // at the yaw; a roll about x does not move x at all.
        assert!((heading_angle(q) - yaw).abs() < 1e-6);
        let h = inverse_heading_quat(q) * heading_quat(q);
        assert!(h.abs_diff_eq(Quat::IDENTITY, 1e-6));
    }

    #[test]
    fn normalisation() {
        let q = try_normalize_xyzw([0.0, 0.0, 0.0, 2.0]).unwrap();
        assert!(q.abs_diff_eq(Quat::IDENTITY, 1e-7));
        assert!(try_normalize_xyzw([0.0; 4]).is_none());
        assert!(try_normalize_xyzw([f32::NAN, 0.0, 0.0, 1.0]).is_none());
        assert!(try_normalize_xyzw([f32::INFINITY, 0.0, 0.0, 1.0]).is_none());
        assert_eq!(
            quat_to_xyzw(quat_from_xyzw([1.0, 2.0, 3.0, 4.0])),
            [1.0, 2.0, 3.0, 4.0]
        );
    }
}
