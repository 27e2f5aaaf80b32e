//! Writes the multi-image fixture `fixtures/metrics/synthetic_subsets.jsonl` (seeded; the
//! test `fixture::committed_fixture_is_regenerated_exactly` checks the committed file).
//!
//! `cargo run --release -p d3g-metrics --example make_fixture`

#[path = "../tests/d3g_metrics/common/mod.rs"]
mod common;

use std::path::PathBuf;

fn main() -> std::io::Result<()> {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../..")
        .join(common::FIXTURE);
    let tmp = path.with_extension("jsonl.tmp");
    std::fs::write(&tmp, common::to_jsonl(&common::fixture_records()))?;
    std::fs::rename(&tmp, &path)?;
    println!("wrote {}", path.display());
    Ok(())
}
