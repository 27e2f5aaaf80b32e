//! Convolution and backbone speed on the CPU: our im2col + gemm conv (both work splits)
//! against candle's built-in `conv2d`, forward + backward, for ResNet-18 layer shapes at
//! batch 8 and a 128² input; then whole backbones forward and forward + backward.
//!
//! Run: `RAYON_NUM_THREADS=2 CANDLE_NUM_THREADS=1 cargo bench -p d3g-model --bench conv --
//! --warm-up-time 1 --measurement-time 3`. Results: `docs/benchmarks.md`.

use candle_core::{DType, Device, Result, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use d3g_model::backbone::{Backbone, BackboneConfig, BackboneKind};
use d3g_model::conv::{conv2d_with, Conv2dConfig, ConvParallelism};

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// A ResNet-18 convolution at batch 8, 128² input.
struct Layer {
    name: &'static str,
    x: (usize, usize, usize),
    c_out: usize,
    k: usize,
    stride: usize,
    /// Whether the input takes part in autograd (not for the image fed to the stem).
    input_grad: bool,
}

const LAYERS: &[Layer] = &[
    Layer {
        name: "conv1_7x7s2_3to64_128px",
        x: (3, 128, 128),
        c_out: 64,
        k: 7,
        stride: 2,
        input_grad: false,
    },
    Layer {
        name: "layer1_3x3_64_32px",
        x: (64, 32, 32),
        c_out: 64,
        k: 3,
        stride: 1,
        input_grad: true,
    },
    Layer {
        name: "layer2.0_3x3s2_64to128_32px",
        x: (64, 32, 32),
        c_out: 128,
        k: 3,
        stride: 2,
        input_grad: true,
    },
    Layer {
        name: "layer3_3x3_256_8px",
        x: (256, 8, 8),
        c_out: 256,
        k: 3,
        stride: 1,
        input_grad: true,
    },
    Layer {
        name: "downsample_1x1s2_128to256_16px",
        x: (128, 16, 16),
        c_out: 256,
        k: 1,
        stride: 2,
        input_grad: true,
    },
];

const BATCH: usize = 8;

fn fwd_bwd(x: &Tensor, k: &Tensor, f: &dyn Fn(&Tensor, &Tensor) -> Result<Tensor>) -> Result<()> {
    let y = f(x, k)?;
    let grads = y.sum_all()?.backward()?;
    std::hint::black_box(grads);
    Ok(())
}

fn bench_layers(c: &mut Criterion) {
    let dev = Device::Cpu;
    let mut group = c.benchmark_group("conv/forward_backward");
    group.sample_size(10);
    for l in LAYERS {
        let (ci, h, w) = l.x;
        let x = Tensor::randn(0f32, 1.0, (BATCH, ci, h, w), &dev).unwrap();
        let x = if l.input_grad {
            Var::from_tensor(&x).unwrap().as_tensor().clone()
        } else {
            x
        };
        let k = Var::randn(0f32, 0.05, (l.c_out, ci, l.k, l.k), &dev).unwrap();
        let cfg = Conv2dConfig {
            stride: l.stride,
            padding: l.k / 2,
            dilation: 1,
        };
        for (label, par) in [
            ("ours_batch", ConvParallelism::Batch),
            ("ours_gemm", ConvParallelism::Gemm),
        ] {
            group.bench_function(BenchmarkId::new(l.name, label), |b| {
                b.iter(|| fwd_bwd(&x, k.as_tensor(), &|x, k| conv2d_with(x, k, cfg, par)).unwrap())
            });
        }
        group.bench_function(BenchmarkId::new(l.name, "candle_builtin"), |b| {
            b.iter(|| {
                fwd_bwd(&x, k.as_tensor(), &|x, k| {
                    x.conv2d(k, cfg.padding, cfg.stride, 1, 1)
                })
                .unwrap()
            })
        });
    }
    group.finish();
}

fn bench_backbones(c: &mut Criterion) {
    let dev = Device::Cpu;
    let small = || BackboneKind::Small {
        channels: vec![32, 48, 96, 160],
    };
    let cases = [
        ("small_s16", small(), true, false),
        ("small_s8", small(), false, false),
        ("resnet18_s16", BackboneKind::ResNet18, true, false),
        ("resnet18_s16_frozen_bn", BackboneKind::ResNet18, true, true),
    ];
    let x = Tensor::randn(0f32, 1.0, (BATCH, 3, 128, 128), &dev).unwrap();
    let mut group = c.benchmark_group("backbone");
    group.sample_size(10);
    for (name, kind, stride16, frozen_bn) in cases {
        let map = VarMap::new();
        let vb = VarBuilder::from_varmap(&map, DType::F32, &dev);
        let bb = Backbone::new(
            &BackboneConfig {
                kind,
                stride16,
                frozen_bn,
                input_channels: 3,
                small_stride: None,
            },
            vb,
        )
        .unwrap();
        group.bench_function(BenchmarkId::new("forward", name), |b| {
            b.iter(|| std::hint::black_box(bb.forward(&x, true).unwrap()))
        });
        group.bench_function(BenchmarkId::new("forward_backward", name), |b| {
            b.iter(|| {
                let grads = bb
                    .forward(&x, true)
                    .unwrap()
                    .sum_all()
                    .unwrap()
                    .backward()
                    .unwrap();
                std::hint::black_box(grads)
            })
        });
    }
    group.finish();
}

criterion_group!(benches, bench_layers, bench_backbones);
criterion_main!(benches);
