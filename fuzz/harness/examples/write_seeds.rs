//! Writes the hand-written seeds to `fuzz/corpus/<target>/seed-<name>`.
//!
//! `cargo run -p qbatch-fuzz-harness --example write_seeds`

use std::path::Path;

fn main() -> std::io::Result<()> {
    let corpus = Path::new(env!("CARGO_MANIFEST_DIR")).join("../corpus");
    for seed in qbatch_fuzz_harness::seeds::all() {
        let dir = corpus.join(seed.target);
        std::fs::create_dir_all(&dir)?;
        std::fs::write(dir.join(format!("seed-{}", seed.name)), &seed.bytes)?;
    }
    println!("seeds written under {}", corpus.display());
    Ok(())
}
