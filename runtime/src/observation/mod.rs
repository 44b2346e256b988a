//! Observations and tokens, the one implementation shared by the trainer, the runtime and the C ABI.
//!
//! Everything here writes into caller-provided slices and never allocates per call, so that it can
//! run inside the 30 Hz hot loop.

/// World-frame state of one rigid body, as an engine's physics reports it (z up).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct BodyState {
    /// World position (m).
    pub position: [f32; 3],
    /// World rotation as a unit quaternion, stored x, y, z, w.
    pub rotation: [f32; 4],
    /// World linear velocity (m/s).
    pub linear_velocity: [f32; 3],
    /// World angular velocity (rad/s).
    pub angular_velocity: [f32; 3],
}
