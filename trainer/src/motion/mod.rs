//! Motion data: clips retargeted to our humanoid ([`MotionClip`], stored as safetensors), the
//! DeepMimic importer ([`deepmimic`]), kinematics without a physics world ([`kinematics`]) and
//! the legs spread where they pass through each other ([`legs`]), the kinematic checks of a
//! clip ([`check`]), the standing feet kept from sliding ([`stance`]) and the motion quality of
//! a rollout ([`quality`]).

pub mod bundled;
pub mod bvh_import;
pub mod check;
pub mod clip;
pub mod command;
pub mod deepmimic;
pub mod ground;
pub mod kinematics;
pub mod legs;
pub mod quality;
pub mod stance;
pub mod standing;

pub use bundled::{bundled, bundled_names};
pub use clip::MotionClip;

#[cfg(test)]
mod tests;
