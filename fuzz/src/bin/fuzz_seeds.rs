//! Writes the seed corpus of the fuzz targets: `fuzz_seeds [DIR]` (default `fuzz/seeds`)
//! writes `DIR/<target>/<seed>` for each seed of `tasktokens_fuzz::seeds`, each file written
//! to a temporary name and renamed.

use std::path::PathBuf;

fn main() -> std::io::Result<()> {
    let dir = std::env::args_os()
        .nth(1)
        .map_or_else(|| PathBuf::from("fuzz/seeds"), PathBuf::from);
    for (target, name, bytes) in tasktokens_fuzz::seeds() {
        let d = dir.join(target);
        std::fs::create_dir_all(&d)?;
        let tmp = d.join(format!(".{name}.tmp"));
        std::fs::write(&tmp, &bytes)?;
        std::fs::rename(&tmp, d.join(&name))?;
        println!("{}/{name}: {} bytes", d.display(), bytes.len());
    }
    Ok(())
}
