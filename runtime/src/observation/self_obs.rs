//! The self observation (docs/C_API.md, "Making a character move"): the humanoid's proprioception in its heading frame.

use crate::config::Skeleton;
use crate::error::{Error, Result};

use super::math::{
    body_rotation, check_bodies, check_finite_scalar, check_len, inverse_heading_quat, vec3,
    write_tan_norm, write_vec3,
};
use super::BodyState;

/// Writes the self observation of one character into `out` (`skeleton.self_obs_size()` values,
/// 358 for the 24-body humanoid).
///
/// Layout, with `H^-1` the inverse of the root's heading (its yaw about world z):
/// 1. root height: root z minus `ground_height` (1);
/// 2. every non-root body's position minus the root position, rotated by `H^-1` (3 (n-1));
/// 3. tangent-normal 6-D of `H^-1 * q` for every body, root included (6 n);
/// 4. every body's world linear velocity rotated by `H^-1` (3 n);
/// 5. every body's world angular velocity rotated by `H^-1` (3 n).
///
/// `bodies` holds one state per skeleton body, in skeleton order; rotations are normalised before
/// use. Errors (naming the argument) on a wrong `bodies` or `out` length, non-finite values or an
/// unnormalisable rotation. Does not allocate.
pub fn self_observation(
    skeleton: &Skeleton,
    bodies: &[BodyState],
    ground_height: f32,
    out: &mut [f32],
) -> Result<()> {
    let n = skeleton.num_bodies();
    if n == 0 {
        return Err(Error::argument("skeleton", "has no bodies"));
    }
    check_bodies("bodies", bodies, n, true)?;
    check_finite_scalar("ground_height", ground_height)?;
    check_len("out", out.len(), skeleton.self_obs_size())?;

    let root = &bodies[0];
    let root_pos = vec3(root.position);
    let h_inv = inverse_heading_quat(body_rotation(root));

    out[0] = root.position[2] - ground_height;
    let (pos, rest) = out[1..].split_at_mut(3 * (n - 1));
    let (rot, rest) = rest.split_at_mut(6 * n);
    let (lin, ang) = rest.split_at_mut(3 * n);

    for (i, b) in bodies.iter().enumerate() {
        if i > 0 {
            let p = h_inv.mul_vec3(vec3(b.position) - root_pos);
            write_vec3(p, &mut pos[3 * (i - 1)..]);
        }
        write_tan_norm(h_inv * body_rotation(b), &mut rot[6 * i..]);
        write_vec3(h_inv.mul_vec3(vec3(b.linear_velocity)), &mut lin[3 * i..]);
        write_vec3(h_inv.mul_vec3(vec3(b.angular_velocity)), &mut ang[3 * i..]);
    }
    Ok(())
}
