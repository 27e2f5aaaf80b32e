//! Writes the evaluator benchmark's seeded data set as interchange JSON Lines on stdout:
//! `common::dataset(42, 2000, 35, 100, 20)` (the records of `benches/evaluator.rs`), cut
//! to its first `N` images (default 1,000). 100 prediction slots per image with a full
//! 100×100 edge-probability matrix, 1–35 GT objects, 20 classes, subsets easy/medium/hard.
//!
//! `cargo run --release -p d3g-metrics --example bench_dataset -- [N] > bench1000.jsonl`

#[path = "../tests/d3g_metrics/common/mod.rs"]
mod common;

use std::io::Write;

fn main() -> std::io::Result<()> {
    let n: usize = match std::env::args().nth(1) {
        Some(a) => a.parse().map_err(|e| {
            std::io::Error::new(std::io::ErrorKind::InvalidInput, format!("N: {e}"))
        })?,
        None => 1000,
    };
    let mut records = common::dataset(42, 2000, 35, 100, 20);
    records.truncate(n);
    let out = std::io::stdout();
    let mut out = std::io::BufWriter::new(out.lock());
    out.write_all(common::to_jsonl(&records).as_bytes())?;
    out.flush()
}
