//! Criterion benches of the dense graph-transformer layer and of the whole graph head.
//!
//! Ids: `graph_layer/{forward,forward_backward}/B{b}_N{n}_F{f}_S{s}` and
//! `graph_head/{forward,forward_backward}/L{l}_B{b}_N{n}_F{f}`. Inputs are random tensors
//! without gradients (as a PyTorch `torch.rand` input), parameters are trainable; the
//! backward pass starts from `sum(h) + sum(e)` (layer) or `sum(logits)` (head).
//!
//! Run with `RAYON_NUM_THREADS=2 CANDLE_NUM_THREADS=1 cargo bench -p d3g-model --bench
//! graph_layer -- --warm-up-time 1 --measurement-time 3`.

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use d3g_model::graph_head::{EdgeInit, GraphHead, GraphHeadConfig, GraphTransformerLayer};

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn head_cfg(f: usize, s: usize, layers: usize) -> GraphHeadConfig {
    GraphHeadConfig {
        in_dim: f,
        hidden_dim: f,
        num_heads: s,
        num_layers: layers,
        edge_init: EdgeInit::Concat,
        layer_norm: true,
        dropout: 0.0,
        pair_features: Default::default(),
    }
}

fn bench_layer(c: &mut Criterion) {
    let dev = Device::Cpu;
    let mut group = c.benchmark_group("graph_layer");
    group.sample_size(10);
    for (b, n, f, s) in [(1, 100, 256, 2), (8, 100, 256, 2), (8, 16, 128, 2)] {
        let vm = VarMap::new();
        let layer = GraphTransformerLayer::new(
            &head_cfg(f, s, 1),
            VarBuilder::from_varmap(&vm, DType::F32, &dev),
        )
        .expect("layer builds");
        let h = Tensor::rand(0f32, 1.0, (b, n, f), &dev).expect("rand");
        let e = Tensor::rand(0f32, 1.0, (b, n, n, f), &dev).expect("rand");
        let id = format!("B{b}_N{n}_F{f}_S{s}");
        group.bench_function(BenchmarkId::new("forward", &id), |bench| {
            bench.iter(|| layer.forward(&h, &e, false).expect("forward"))
        });
        group.bench_function(BenchmarkId::new("forward_backward", &id), |bench| {
            bench.iter(|| {
                let (ho, eo) = layer.forward(&h, &e, true).expect("forward");
                let loss = (ho.sum_all().expect("sum") + eo.sum_all().expect("sum")).expect("add");
                loss.backward().expect("backward")
            })
        });
    }
    group.finish();
}

fn bench_head(c: &mut Criterion) {
    let dev = Device::Cpu;
    let mut group = c.benchmark_group("graph_head");
    group.sample_size(10);
    // (L decoder layers, B, N queries, F, graph layers): the CPU training preset and the
    // paper's head at batch 1 (L = 6, B = 8 would need ~10 GB for one backward pass).
    for (l, b, n, f, layers) in [(2, 8, 16, 128, 2), (6, 1, 100, 256, 2)] {
        let vm = VarMap::new();
        let head = GraphHead::new(
            &head_cfg(f, 2, layers),
            VarBuilder::from_varmap(&vm, DType::F32, &dev),
        )
        .expect("head builds");
        let hs = Tensor::rand(0f32, 1.0, (l, b, n, f), &dev).expect("rand");
        let id = format!("L{l}_B{b}_N{n}_F{f}");
        group.bench_function(BenchmarkId::new("forward", &id), |bench| {
            bench.iter(|| head.forward(&hs, false).expect("forward"))
        });
        group.bench_function(BenchmarkId::new("forward_backward", &id), |bench| {
            bench.iter(|| {
                let out = head.forward(&hs, true).expect("forward");
                out.sum_all().expect("sum").backward().expect("backward")
            })
        });
    }
    group.finish();
}

criterion_group!(benches, bench_layer, bench_head);
criterion_main!(benches);
