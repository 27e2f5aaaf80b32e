//! Detector speed: the paper's `detr_r50` + graph head forward at 512², batch 1 (and the
//! detector alone), and the `cpu_small` training step (forward + backward, surrogate loss
//! over every head) at batch 8, 128² (also at stride 8, and without the graph head). Run with `RAYON_NUM_THREADS=2 CANDLE_NUM_THREADS=1 cargo bench -p d3g-model
//! --bench detr -- --warm-up-time 1 --measurement-time 3`.

use candle_core::{DType, Device, Result, Tensor};
use candle_nn::{VarBuilder, VarMap};
use criterion::{criterion_group, criterion_main, Criterion};
use d3g_model::backbone::Backbone;
use d3g_model::backbone::{BackboneConfig, BackboneKind};
use d3g_model::config::{D3gConfig, QuerySelection};
use d3g_model::d3g::{D3g, D3gOutput, ForwardOptions};

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn build(cfg: &D3gConfig) -> D3g {
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
    D3g::new(cfg, vb).expect("model builds")
}

/// Touches every output so that backward reaches every parameter (the real loss lives in
/// `d3g-loss`; matching costs are negligible next to the network).
fn surrogate_loss(out: &D3gOutput) -> Result<Tensor> {
    let mut terms = vec![
        out.detr.pred_logits.sqr()?.mean_all()?,
        out.detr.pred_boxes.mean_all()?,
    ];
    if let Some(g) = &out.graph_logits {
        terms.push(g.sqr()?.mean_all()?);
    }
    for (l, b) in &out.detr.aux_outputs {
        terms.push(l.sqr()?.mean_all()?);
        terms.push(b.mean_all()?);
    }
    if let Some((l, b)) = &out.detr.enc_outputs {
        terms.push(l.sqr()?.mean_all()?);
        terms.push(b.mean_all()?);
    }
    Tensor::stack(&terms, 0)?.sum_all()
}

fn bench_detr(c: &mut Criterion) {
    let mut group = c.benchmark_group("detr");
    group.sample_size(10);

    let cfg = D3gConfig::cpu_small();
    let model = build(&cfg);
    let s = cfg.detr.image_size;
    let x = Tensor::randn(0f32, 1.0, (8, 3, s, s), &Device::Cpu).unwrap();
    group.bench_function("cpu_small/forward/B8_128", |b| {
        b.iter(|| model.forward(&x, ForwardOptions::training()).unwrap())
    });
    group.bench_function("cpu_small/forward_backward/B8_128", |b| {
        b.iter(|| {
            let out = model.forward(&x, ForwardOptions::training()).unwrap();
            surrogate_loss(&out).unwrap().backward().unwrap()
        })
    });
    let mut stride8 = cfg.clone();
    stride8.detr.backbone.stride16 = false;
    let model8 = build(&stride8);
    group.bench_function("cpu_small_stride8/forward_backward/B8_128", |b| {
        b.iter(|| {
            let out = model8.forward(&x, ForwardOptions::training()).unwrap();
            surrogate_loss(&out).unwrap().backward().unwrap()
        })
    });
    // breakdown: the backbone alone (same config, fresh weights)
    let bb_vm = VarMap::new();
    let bb_vb = VarBuilder::from_varmap(&bb_vm, DType::F32, &Device::Cpu);
    let backbone = Backbone::new(&cfg.detr.backbone, bb_vb).unwrap();
    group.bench_function("cpu_small/backbone_forward_backward/B8_128", |b| {
        b.iter(|| {
            let f = backbone.forward(&x, true).unwrap();
            f.sqr().unwrap().mean_all().unwrap().backward().unwrap()
        })
    });
    group.bench_function("cpu_small/detector_forward_backward/B8_128", |b| {
        b.iter(|| {
            let out = model
                .forward(&x, ForwardOptions::training().without_graph())
                .unwrap();
            surrogate_loss(&out).unwrap().backward().unwrap()
        })
    });
    drop((model, model8, backbone));

    // The small ResNet-18 D3G of the CPU speed goal, as `scripts/torch_small_detr_bench.py`
    // builds it in PyTorch: ResNet-18 to layer3 (stride 16, trainable batch norm), d=128,
    // 8 heads, FFN 512, 2+2 layers, 16 learned queries, graph head F=128 S=2 L=2 on both
    // decoder layers.
    let mut resnet18 = D3gConfig::cpu_small();
    resnet18.detr.backbone = BackboneConfig {
        kind: BackboneKind::ResNet18,
        stride16: true,
        frozen_bn: false,
        input_channels: 3,
        small_stride: None,
    };
    resnet18.detr.num_queries = 16;
    resnet18.detr.query_selection = QuerySelection::Learned;
    let model = build(&resnet18);
    group.bench_function("resnet18_small/forward_backward/B8_128", |b| {
        b.iter(|| {
            let out = model.forward(&x, ForwardOptions::training()).unwrap();
            surrogate_loss(&out).unwrap().backward().unwrap()
        })
    });
    // The same step as the trainer runs it (`d3g train --workers 2`): two halves of the
    // batch side by side, each on a single-thread pool, gradients summed.
    let halves = [x.narrow(0, 0, 4).unwrap(), x.narrow(0, 4, 4).unwrap()];
    let pools: Vec<rayon::ThreadPool> = (0..2)
        .map(|_| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(1)
                .build()
                .unwrap()
        })
        .collect();
    group.bench_function("resnet18_small/forward_backward_2replicas/B8_128", |b| {
        b.iter(|| {
            let grads: Vec<_> = std::thread::scope(|sc| {
                let jobs: Vec<_> = halves
                    .iter()
                    .zip(&pools)
                    .map(|(half, pool)| {
                        let model = &model;
                        sc.spawn(move || {
                            pool.install(|| {
                                let out = model.forward(half, ForwardOptions::training()).unwrap();
                                surrogate_loss(&out).unwrap().backward().unwrap()
                            })
                        })
                    })
                    .collect();
                jobs.into_iter().map(|j| j.join().unwrap()).collect()
            });
            grads
        })
    });
    drop((model, x));

    let cfg = D3gConfig::detr_r50();
    let model = build(&cfg);
    let x = Tensor::randn(0f32, 1.0, (1, 3, 512, 512), &Device::Cpu).unwrap();
    group.bench_function("detr_r50/forward/B1_512", |b| {
        b.iter(|| model.forward(&x, ForwardOptions::inference()).unwrap())
    });
    group.bench_function("detr_r50/detector_forward/B1_512", |b| {
        b.iter(|| {
            model
                .forward(&x, ForwardOptions::inference().without_graph())
                .unwrap()
        })
    });
    group.finish();
}

criterion_group!(benches, bench_detr);
criterion_main!(benches);
