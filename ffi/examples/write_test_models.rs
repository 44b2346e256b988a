//! Writes the small untrained test models the C example loads: a compact SMPL BFM and two task
//! encoders (`direction`, `reach`), with freshly initialised weights.
//!
//! Run: `cargo run -p tasktokens-ffi --example write_test_models -- DIR`

use tasktokens_runtime::config::BfmConfig;
use tasktokens_runtime::{BfmFile, TaskEncoderFile};

fn main() -> tasktokens_runtime::Result<()> {
    let dir = std::env::args().nth(1).unwrap_or_else(|| ".".into());
    std::fs::create_dir_all(&dir).map_err(|e| tasktokens_runtime::Error::Io {
        path: dir.clone(),
        source: e,
    })?;
    let bfm = BfmFile::random(BfmConfig::compact_smpl(), 7)?;
    bfm.save(format!("{dir}/bfm.safetensors"))?;
    for (task, seed) in [("direction", 1), ("reach", 2)] {
        TaskEncoderFile::random(&bfm, task, 3 + 6, &[64, 64], seed)?
            .save(format!("{dir}/{task}.safetensors"))?;
    }
    println!("wrote {dir}/bfm.safetensors, {dir}/direction.safetensors, {dir}/reach.safetensors");
    Ok(())
}
