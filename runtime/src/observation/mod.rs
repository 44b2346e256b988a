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

pub mod history;
pub mod math;
pub mod self_obs;
pub mod target_pose;
pub mod task_input;

pub use history::{History, HistoryMasking, HISTORY_VALUES_PER_BODY};
pub use math::{heading_angle, heading_quat, inverse_heading_quat, tan_norm};
pub use self_obs::self_observation;
pub use target_pose::{write_target_pose_token, JointTarget, PoseTarget, TargetPoseLayout};
pub use task_input::{
    task_encoder_input, write_flat_terrain, write_object_token, write_text_token, ObjectBox,
    OBJECT_CLASSES, OBJECT_TOKEN_SIZE,
};
