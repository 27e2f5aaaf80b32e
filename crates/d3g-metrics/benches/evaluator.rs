//! The evaluator on seeded images with 100 prediction slots and up to 35 GT objects each
//! (2,000 images, and the first 1,000 of them), for both protocols: scoring records
//! already in memory one `add` at a time (`in_memory`; one thread, apart from `finish`),
//! with `add_batch` (`in_memory_batch`, images scored in parallel), and the whole JSONL
//! path (`jsonl`: parsing included, lines parsed and scored in parallel); and one crowded
//! image of 1,000 GT objects and 1,000 prediction slots, about 90 % of one class, with a
//! dense edge-probability matrix (`evaluator_1000_objects`).
//!
//! `cargo bench -p d3g-metrics --bench evaluator -- --warm-up-time 1 --measurement-time 3`

#[path = "../tests/d3g_metrics/common/mod.rs"]
mod common;

use criterion::{criterion_group, criterion_main, Criterion};
use d3g_metrics::{evaluate_jsonl, EvalConfig, Evaluator, ImageRecord, Protocol};

const IMAGES: usize = 2000;

fn records() -> Vec<ImageRecord> {
    common::dataset(42, IMAGES, 35, 100, 20)
}

fn score(cfg: &EvalConfig, records: &[ImageRecord]) -> d3g_metrics::Report {
    let mut ev = Evaluator::new(cfg.clone());
    for r in records {
        ev.add(r).expect("valid record");
    }
    ev.finish().expect("report")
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
            b.iter(|| score(&cfg, &records))
        });
        g.bench_function(format!("{protocol}/jsonl"), |b| {
            b.iter(|| evaluate_jsonl(&path, &cfg).expect("report"))
        });
    }
    g.finish();

    // The first 1,000 images of the same data set.
    let first = &records[..1000];
    let mut g = c.benchmark_group("evaluator_1000_images");
    g.sample_size(10);
    for protocol in [Protocol::D3g, Protocol::Clean] {
        let cfg = EvalConfig::new(protocol);
        g.bench_function(format!("{protocol}/in_memory"), |b| {
            b.iter(|| score(&cfg, first))
        });
        g.bench_function(format!("{protocol}/in_memory_batch"), |b| {
            b.iter(|| {
                let mut ev = Evaluator::new(cfg.clone());
                ev.add_batch(first).expect("valid records");
                ev.finish().expect("report")
            })
        });
    }
    g.finish();

    let crowded = [common::crowded_image(7, 1000, 0.6, 0.5)];
    let mut g = c.benchmark_group("evaluator_1000_objects");
    g.sample_size(10);
    for protocol in [Protocol::D3g, Protocol::Clean] {
        let cfg = EvalConfig::new(protocol);
        g.bench_function(format!("{protocol}/one_image"), |b| {
            b.iter(|| score(&cfg, &crowded))
        });
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
