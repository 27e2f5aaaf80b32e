//! `plan` on seeded 1,000-object images (single thread), with a target: every object
//! blocking every other (one strongly connected component of 999,000 edges), a random
//! dense graph (half of all pairs an edge), and a realistic sparse acyclic bin (each object
//! under at most three others, small probabilities everywhere else).
//!
//! `cargo bench -p d3g-plan --bench plan -- --warm-up-time 1 --measurement-time 3`

#[path = "../tests/d3g_plan/common/mod.rs"]
mod common;

use criterion::{criterion_group, criterion_main, Criterion};
use d3g_plan::plan;

const N: usize = 1000;

fn bench(c: &mut Criterion) {
    let scores = vec![0.9; N];
    let cases = [
        ("all_blocking", common::all_blocking(N, 1)),
        ("random_dense", common::random_dense(N, 0.5, 3)),
        ("sparse_acyclic", common::sparse_acyclic(N, 4)),
    ];
    let mut g = c.benchmark_group("plan_1000_objects");
    g.sample_size(10);
    for (name, prob) in &cases {
        g.bench_function(*name, |b| {
            b.iter(|| plan(&scores, prob, &common::CFG, Some(0)).expect("valid input"))
        });
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
