//! The evaluator on 2,000 seeded images with 100 prediction slots and up to 35 GT objects
//! each (single thread): scoring records already in memory, and the whole JSONL path
//! (parsing included), for both protocols.
//!
//! `cargo bench -p d3g-metrics --bench evaluator -- --warm-up-time 1 --measurement-time 3`

#[path = "../tests/common/mod.rs"]
mod common;

use criterion::{criterion_group, criterion_main, Criterion};
use d3g_metrics::{evaluate_jsonl, EvalConfig, Evaluator, ImageRecord, Protocol};

const IMAGES: usize = 2000;

fn records() -> Vec<ImageRecord> {
    common::dataset(42, IMAGES, 35, 100, 20)
}

fn bench(c: &mut Criterion) {
    let records = records();
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("bench.jsonl");
    std::fs::write(&path, common::to_jsonl(&records)).expect("write bench file");
    let mut g = c.benchmark_group("evaluator_2000_images");
    g.sample_size(10);
    for protocol in [Protocol::D3g, Protocol::Clean] {
        let cfg = EvalConfig::new(protocol);
        g.bench_function(format!("{protocol}/in_memory"), |b| {
            b.iter(|| {
                let mut ev = Evaluator::new(cfg.clone());
                for r in &records {
                    ev.add(r).expect("valid record");
                }
                ev.finish().expect("report")
            })
        });
        g.bench_function(format!("{protocol}/jsonl"), |b| {
            b.iter(|| evaluate_jsonl(&path, &cfg).expect("report"))
        });
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
