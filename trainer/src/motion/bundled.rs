//! The clips bundled with the trainer (`trainer/assets/motions`, provenance in its
//! `NOTICE.md`), compiled into the binary so that training needs no files beside it.

use anyhow::{bail, Context, Result};

use super::MotionClip;

/// Name and file bytes of every bundled clip.
const BUNDLED: [(&str, &[u8]); 19] = [
    (
        "backflip",
        include_bytes!("../../assets/motions/backflip.motion.safetensors"),
    ),
    (
        "cartwheel",
        include_bytes!("../../assets/motions/cartwheel.motion.safetensors"),
    ),
    (
        "crawl",
        include_bytes!("../../assets/motions/crawl.motion.safetensors"),
    ),
    (
        "dance_a",
        include_bytes!("../../assets/motions/dance_a.motion.safetensors"),
    ),
    (
        "dance_b",
        include_bytes!("../../assets/motions/dance_b.motion.safetensors"),
    ),
    (
        "getup_facedown",
        include_bytes!("../../assets/motions/getup_facedown.motion.safetensors"),
    ),
    (
        "getup_faceup",
        include_bytes!("../../assets/motions/getup_faceup.motion.safetensors"),
    ),
    (
        "jump",
        include_bytes!("../../assets/motions/jump.motion.safetensors"),
    ),
    (
        "kick",
        include_bytes!("../../assets/motions/kick.motion.safetensors"),
    ),
    (
        "punch",
        include_bytes!("../../assets/motions/punch.motion.safetensors"),
    ),
    (
        "roll",
        include_bytes!("../../assets/motions/roll.motion.safetensors"),
    ),
    (
        "run",
        include_bytes!("../../assets/motions/run.motion.safetensors"),
    ),
    (
        "spin",
        include_bytes!("../../assets/motions/spin.motion.safetensors"),
    ),
    (
        "spinkick",
        include_bytes!("../../assets/motions/spinkick.motion.safetensors"),
    ),
    (
        "turn_left0",
        include_bytes!("../../assets/motions/turn_left0.motion.safetensors"),
    ),
    (
        "turn_left1",
        include_bytes!("../../assets/motions/turn_left1.motion.safetensors"),
    ),
    (
        "turn_right0",
        include_bytes!("../../assets/motions/turn_right0.motion.safetensors"),
    ),
    (
        "turn_right1",
        include_bytes!("../../assets/motions/turn_right1.motion.safetensors"),
    ),
    (
        "walk",
        include_bytes!("../../assets/motions/walk.motion.safetensors"),
    ),
];

/// The names of the bundled clips, and of the generated standing clip
/// ([`super::standing::STAND`]).
pub fn bundled_names() -> impl Iterator<Item = &'static str> {
    BUNDLED
        .iter()
        .map(|(n, _)| *n)
        .chain(std::iter::once(super::standing::STAND))
}

/// The bundled clip `name` (`stand` is generated for the default humanoid).
pub fn bundled(name: &str) -> Result<MotionClip> {
    if name == super::standing::STAND {
        let model = crate::sim::CharacterModel::default_humanoid();
        return Ok(super::standing::standing_clip(&model));
    }
    let Some((_, bytes)) = BUNDLED.iter().find(|(n, _)| *n == name) else {
        bail!(
            "no bundled motion clip `{name}`; the bundled ones are {}",
            bundled_names().collect::<Vec<_>>().join(", ")
        );
    };
    MotionClip::from_bytes(bytes).with_context(|| format!("the bundled clip `{name}`"))
}
