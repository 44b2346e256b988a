//! The ProtoMotions run configuration (`config.yaml`) that sits beside every saved checkpoint:
//! what a state dict's shapes cannot tell (the number of attention heads, the observation clamp).
//!
//! ProtoMotions' training script saves the Hydra configuration unresolved next to `last.ckpt`, so
//! values may be interpolations such as `${algo.config.obs_clamp_value}`; absolute ones are
//! followed here.

use std::path::{Path, PathBuf};

use yaml_rust2::{Yaml, YamlLoader};

use crate::error::{Error, Result};

/// Where the transformer prior's settings live in the configuration.
pub const PRIOR_CONFIG: &str = "algo.config.models.prior_pre_processor.config";
/// The observation clamp of every normalised input (`null` in v1).
pub const OBS_CLAMP: &str = "algo.config.obs_clamp_value";

/// File name of the configuration Hydra saves beside a checkpoint.
pub const FILE_NAME: &str = "config.yaml";

/// A parsed `config.yaml`.
#[derive(Clone, Debug)]
pub struct ProtoMotionsConfig {
    root: Yaml,
    origin: String,
}

/// The transformer settings the configuration states (each `None` where it is absent).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct TransformerSettings {
    /// `num_heads`.
    pub heads: Option<usize>,
    /// `latent_dim` (the token width).
    pub d_model: Option<usize>,
    /// `ff_size`.
    pub feed_forward: Option<usize>,
    /// `num_layers`.
    pub layers: Option<usize>,
    /// `type_embedding_dim` (0 in v1).
    pub type_embedding: Option<usize>,
}

impl ProtoMotionsConfig {
    /// Reads and parses `path`.
    pub fn read(path: &Path) -> Result<Self> {
        let text =
            std::fs::read_to_string(path).map_err(|source| tasktokens_runtime::Error::Io {
                path: path.display().to_string(),
                source,
            })?;
        Self::parse(&text, &path.display().to_string())
    }

    /// Parses YAML text; `origin` names it in errors.
    pub fn parse(text: &str, origin: &str) -> Result<Self> {
        let mut docs = YamlLoader::load_from_str(text)
            .map_err(|e| Error::config(format!("{origin}: not valid YAML: {e}")))?;
        if docs.is_empty() {
            return Err(Error::config(format!("{origin}: empty YAML file")));
        }
        Ok(ProtoMotionsConfig {
            root: docs.swap_remove(0),
            origin: origin.to_string(),
        })
    }

    /// The configuration ProtoMotions saved with `checkpoint`: `config.yaml` in its folder, else
    /// in the folder above (where ProtoMotions' evaluation script looks too).
    pub fn find_beside(checkpoint: &Path) -> Option<PathBuf> {
        let dir = checkpoint.parent()?;
        [Some(dir), dir.parent()]
            .into_iter()
            .flatten()
            .map(|d| d.join(FILE_NAME))
            .find(|p| p.is_file())
    }

    /// Where the configuration came from.
    pub fn origin(&self) -> &str {
        &self.origin
    }

    /// The value at the dotted `path`, interpolations followed; `None` where a key is absent.
    pub fn get(&self, path: &str) -> Result<Option<&Yaml>> {
        let mut path = path.to_string();
        for _ in 0..16 {
            let mut node = &self.root;
            for key in path.split('.') {
                match node {
                    Yaml::Hash(h) => match h.get(&Yaml::String(key.to_string())) {
                        Some(v) => node = v,
                        None => return Ok(None),
                    },
                    _ => return Ok(None),
                }
            }
            match node {
                Yaml::String(s) if s.contains("${") => {
                    path = interpolation_target(s).ok_or_else(|| {
                        Error::config(format!(
                            "{}: `{path}` is `{s}`, an interpolation this converter cannot \
                             follow (only whole-value absolute ones like `${{a.b.c}}`); give \
                             the value on the command line instead",
                            self.origin
                        ))
                    })?;
                }
                v => return Ok(Some(v)),
            }
        }
        Err(Error::config(format!(
            "{}: interpolations starting at `{path}` do not end",
            self.origin
        )))
    }

    /// A non-negative integer at `path`, if present.
    pub fn usize_at(&self, path: &str) -> Result<Option<usize>> {
        match self.get(path)? {
            None | Some(Yaml::Null) => Ok(None),
            Some(Yaml::Integer(i)) if *i >= 0 => Ok(Some(*i as usize)),
            Some(v) => Err(Error::config(format!(
                "{}: `{path}` should be a non-negative integer, found {v:?}",
                self.origin
            ))),
        }
    }

    /// The transformer prior's settings.
    pub fn transformer(&self) -> Result<TransformerSettings> {
        let at = |key: &str| self.usize_at(&format!("{PRIOR_CONFIG}.{key}"));
        Ok(TransformerSettings {
            heads: at("num_heads")?,
            d_model: at("latent_dim")?,
            feed_forward: at("ff_size")?,
            layers: at("num_layers")?,
            type_embedding: at("type_embedding_dim")?,
        })
    }

    /// The observation clamp: `None` where the key is absent, `Some(None)` for `null`.
    pub fn obs_clamp(&self) -> Result<Option<Option<f32>>> {
        match self.get(OBS_CLAMP)? {
            None => Ok(None),
            Some(Yaml::Null) => Ok(Some(None)),
            Some(Yaml::Integer(i)) => Ok(Some(Some(*i as f32))),
            Some(Yaml::Real(r)) => r
                .parse::<f32>()
                .map(|v| Some(Some(v)))
                .map_err(|_| Error::config(format!("{}: `{OBS_CLAMP}` is `{r}`", self.origin))),
            Some(v) => Err(Error::config(format!(
                "{}: `{OBS_CLAMP}` should be a number or null, found {v:?}",
                self.origin
            ))),
        }
    }
}

/// `a.b.c` for the whole-value interpolation `${a.b.c}`; `None` for anything else (relative
/// `${.x}`, resolvers `${oc.env:X}`, text around the braces).
fn interpolation_target(s: &str) -> Option<String> {
    let inner = s.trim().strip_prefix("${")?.strip_suffix('}')?;
    let ok = !inner.is_empty()
        && !inner.starts_with('.')
        && inner
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '.');
    ok.then(|| inner.to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    const SAVED: &str = "\
algo:
  config:
    obs_clamp_value: null
    models:
      transformer_heads: 2
      prior_pre_processor:
        config:
          latent_dim: 64
          num_heads: ${algo.config.models.transformer_heads}
          ff_size: 96
          num_layers: 2
          type_embedding_dim: 0
          dropout: 0
          relative: ${.latent_dim}
";

    #[test]
    fn reads_the_transformer_settings_through_interpolations() {
        let c = ProtoMotionsConfig::parse(SAVED, "config.yaml").unwrap();
        assert_eq!(
            c.transformer().unwrap(),
            TransformerSettings {
                heads: Some(2),
                d_model: Some(64),
                feed_forward: Some(96),
                layers: Some(2),
                type_embedding: Some(0),
            }
        );
        assert_eq!(c.obs_clamp().unwrap(), Some(None));
        assert_eq!(c.usize_at("algo.config.nothing.here").unwrap(), None);
    }

    #[test]
    fn an_interpolation_it_cannot_follow_is_named() {
        let c = ProtoMotionsConfig::parse(SAVED, "config.yaml").unwrap();
        let e = c
            .usize_at(&format!("{PRIOR_CONFIG}.relative"))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("${.latent_dim}") && e.contains("relative"),
            "{e}"
        );
        assert!(ProtoMotionsConfig::parse("a: [", "x.yaml").is_err());
    }
}
