//! The state-dict names of a ProtoMotions MaskedMimic v1 actor, and the hints an error gives when
//! a name is not there.
//!
//! The names follow the v1 module definitions (`phys_anim/agents/models/transformer.py`,
//! `mlp.py`, `actor.py`) and the keys of the prior's `extra_inputs` in the MaskedMimic
//! experiment configuration (`historical_pose_obs`, `masked_mimic_target_poses`,
//! `motion_text_embeddings`, `object_bounding_box_obs`, `terrain`; Task Tokens adds
//! `inversion_obs`). The prior sorts its extra inputs by these names, which gives the runtime's
//! sequence order.

use tasktokens_runtime::config::TokenKind;
use tasktokens_runtime::format::Weights;

/// Where the prior's token encoders live.
pub const PRIOR_TRUNK: &str = "vae_prior.trunk";
/// The parent of the prior's extra token encoders.
pub const EXTRA_INPUTS: &str = "vae_prior.trunk.extra_input_models";
/// The prior's type embedding (a Linear of width 0 in v1).
pub const TYPE_EMBEDDING: &str = "vae_prior.trunk.type_embedding.projection.weight";

/// The v1 name of each token group's encoder under [`EXTRA_INPUTS`] (the state token is
/// `vae_prior.trunk.obs_encoder`).
pub fn v1_input_name(kind: TokenKind) -> &'static str {
    match kind {
        TokenKind::State => "obs_encoder",
        TokenKind::History => "historical_pose_obs",
        TokenKind::Task => "inversion_obs",
        TokenKind::TargetPose => "masked_mimic_target_poses",
        TokenKind::Text => "motion_text_embeddings",
        TokenKind::Object => "object_bounding_box_obs",
        TokenKind::Terrain => "terrain",
    }
}

/// The token kinds a v1 prior can have besides the state token, in sequence order.
pub const EXTRA_KINDS: [TokenKind; 6] = [
    TokenKind::History,
    TokenKind::Task,
    TokenKind::TargetPose,
    TokenKind::Text,
    TokenKind::Object,
    TokenKind::Terrain,
];

/// The kind whose v1 encoder is called `name`.
pub fn kind_of_input(name: &str) -> Option<TokenKind> {
    EXTRA_KINDS.into_iter().find(|&k| v1_input_name(k) == name)
}

/// The checkpoint prefix of a token group's encoder.
pub fn v1_prefix(kind: TokenKind) -> String {
    match kind {
        TokenKind::State => format!("{PRIOR_TRUNK}.obs_encoder"),
        k => format!("{EXTRA_INPUTS}.{}", v1_input_name(k)),
    }
}

/// The names of the extra inputs a checkpoint has (the first path element under
/// [`EXTRA_INPUTS`]), sorted.
pub fn extra_inputs_in(state: &Weights) -> Vec<String> {
    let prefix = format!("{EXTRA_INPUTS}.");
    let mut names: Vec<String> = state
        .iter()
        .filter_map(|(n, _)| n.strip_prefix(&prefix))
        .filter_map(|rest| rest.split('.').next())
        .map(String::from)
        .collect();
    names.sort();
    names.dedup();
    names
}

/// Up to `n` names of `candidates` closest to `name` (edit distance), closest first; names
/// sharing nothing with `name` (distance at least its length) are left out.
pub fn closest<'a>(
    name: &str,
    candidates: impl IntoIterator<Item = &'a str>,
    n: usize,
) -> Vec<&'a str> {
    let mut scored: Vec<(usize, &str)> = candidates
        .into_iter()
        .map(|c| (strsim::levenshtein(name, c), c))
        .filter(|&(d, _)| d < name.len().max(1))
        .collect();
    scored.sort();
    scored.dedup();
    scored.into_iter().take(n).map(|(_, c)| c).collect()
}

/// The error for the tensor `name` that `state` lacks, with the closest names it has.
pub fn missing(name: &str, state: &Weights) -> crate::error::Error {
    let hint = missing_hint(name, state);
    crate::error::Error::tensor(name, format!("missing from the checkpoint{hint}"))
}

/// "; closest names in the checkpoint: `a`, `b`, `c`" (or a note that the checkpoint has
/// nothing like it), for an error about the missing tensor `name`.
fn missing_hint(name: &str, state: &Weights) -> String {
    let near = closest(name, state.iter().map(|(n, _)| n), 3);
    if near.is_empty() {
        return format!(
            "; the checkpoint has nothing like it ({} tensors)",
            state.len()
        );
    }
    let list: Vec<String> = near.iter().map(|n| format!("`{n}`")).collect();
    format!("; closest names in the checkpoint: {}", list.join(", "))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_old_object_name_is_closest_to_the_real_one() {
        let known = EXTRA_KINDS.map(v1_input_name);
        assert_eq!(
            closest("object_bounding_box", known, 1),
            ["object_bounding_box_obs"]
        );
        assert!(closest("zzzz", known, 3).is_empty());
    }

    #[test]
    fn every_extra_input_name_maps_back_to_its_kind() {
        for k in EXTRA_KINDS {
            assert_eq!(kind_of_input(v1_input_name(k)), Some(k));
        }
        // The v1 prior sorts its inputs by name: that is the runtime's sequence order.
        let names = EXTRA_KINDS.map(v1_input_name);
        let mut sorted = names;
        sorted.sort();
        assert_eq!(names, sorted);
    }
}
