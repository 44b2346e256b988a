//! JSON-lines files the trainer writes and reads back: training logs (`log.jsonl`) and
//! learning curves (`curve.jsonl`).

use std::path::Path;

use anyhow::{anyhow, Context, Result};
use serde::de::DeserializeOwned;

/// Reads one `T` per line of `path` (blank lines skipped). `what` names the file in errors
/// ("training log"), `expected` what a line should hold.
pub fn read_json_lines<T: DeserializeOwned>(
    path: impl AsRef<Path>,
    what: &str,
    expected: &str,
) -> Result<Vec<T>> {
    let path = path.as_ref();
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("cannot read {what} {}", path.display()))?;
    text.lines()
        .enumerate()
        .filter(|(_, line)| !line.trim().is_empty())
        .map(|(i, line)| {
            serde_json::from_str(line).map_err(|e| {
                anyhow!(
                    "{what} {} line {}: not {expected}: {e}",
                    path.display(),
                    i + 1
                )
            })
        })
        .collect()
}
