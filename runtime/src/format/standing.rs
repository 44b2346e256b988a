//! The standing pose a BFM file may carry: the pose its characters should start from (and be
//! reset to) in a physics engine. A BFM distilled from motion capture has seen people stand,
//! never the character file's rest pose (the SMPL humanoid's T-pose), and may fall from it.
//!
//! It lives in the metadata key [`META_STANDING_POSE`], outside the content hash: adding it to a
//! file leaves every task encoder trained for that file compatible.

use serde::{Deserialize, Serialize};

use crate::config::BfmConfig;
use crate::error::{Error, Result};

/// Metadata key of a BFM file's standing pose (JSON, see [`StandingPose`]).
pub const META_STANDING_POSE: &str = "tasktokens.standing_pose";

/// The largest pelvis height a standing pose may name, in metres.
const MAX_PELVIS_HEIGHT: f32 = 10.0;

/// A character at rest, standing: upright, feet on the ground.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StandingPose {
    /// Height of the pelvis (the root body's origin) above the ground, in metres. The pelvis is
    /// upright, as in the character file; its heading is the caller's choice.
    pub pelvis_height: f32,
    /// The joint angles in radians, one per action value in action order: the PD targets that
    /// hold the pose, and the hinge positions that make it (for a body with three hinges x, y, z,
    /// the rotation `Rx(a0) Ry(a1) Rz(a2)`).
    pub joint_angles: Vec<f32>,
}

impl StandingPose {
    /// Checks the pose against the model it is for: one finite angle within a full turn per
    /// action value, and a pelvis height in (0, 10] m.
    pub fn validate(&self, config: &BfmConfig) -> Result<()> {
        let bad = |msg: String| Err(Error::metadata(format!("`{META_STANDING_POSE}`: {msg}")));
        let h = self.pelvis_height;
        if !(h.is_finite() && h > 0.0 && h <= MAX_PELVIS_HEIGHT) {
            return bad(format!(
                "pelvis_height {h} is not in (0, {MAX_PELVIS_HEIGHT}] m"
            ));
        }
        if self.joint_angles.len() != config.action_size {
            return bad(format!(
                "joint_angles has {} values, the model has {} actions",
                self.joint_angles.len(),
                config.action_size
            ));
        }
        let turn = std::f32::consts::TAU;
        if let Some((i, a)) = (self.joint_angles.iter().enumerate())
            .find(|(_, a)| !(a.is_finite() && a.abs() <= turn))
        {
            return bad(format!(
                "joint_angles[{i}] = {a} is not a finite angle within a full turn"
            ));
        }
        Ok(())
    }

    /// Parses the metadata value and validates it for `config`.
    pub(crate) fn from_json(json: &str, config: &BfmConfig) -> Result<Self> {
        let pose: StandingPose = serde_json::from_str(json).map_err(|e| {
            Error::metadata(format!(
                "`{META_STANDING_POSE}` is not a standing pose: {e}"
            ))
        })?;
        pose.validate(config)?;
        Ok(pose)
    }

    /// The metadata value.
    pub(crate) fn to_json(&self) -> Result<String> {
        serde_json::to_string(self).map_err(|e| Error::metadata(e.to_string()))
    }
}
