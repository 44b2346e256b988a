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

/// What every importer does to a clip once its frames are on our skeleton: its first frame
/// above the origin of the ground plane, the legs spread where they pass through each other,
/// the clip put on the ground, its standing feet kept from sliding, then the clip checked.
pub(crate) fn finish_retargeting(
    model: &crate::sim::CharacterModel,
    mut clip: MotionClip,
) -> anyhow::Result<MotionClip> {
    let start = clip.root_position[0];
    for p in &mut clip.root_position {
        *p -= rapier3d::glamx::Vec3::new(start.x, start.y, 0.0);
    }
    legs::separate_legs(model, &mut clip);
    ground::settle_on_ground(model, &mut clip);
    stance::lock_stance_feet(model, &mut clip);
    clip.validate(Some(model))?;
    Ok(clip)
}

#[cfg(test)]
mod tests;
