//! Criterion benches of multi-scale deformable attention: the sampling core (CPU kernel
//! against the composed candle ops) and one `MsDeformAttn` layer.
//!
//! Ids: `msda_core/{forward,forward_backward}/{kernel,composed}/{case}` and
//! `msda_layer/{forward,forward_backward}/{case}`, where `case` is
//! - `enc320`, `dec320`: a 320² image (levels 40², 20², 10², 5², S = 2125), d_model 256,
//!   8 heads (Dh 32), 4 points; encoder Lq = S, decoder Lq = 100;
//! - `enc_small`, `dec_small`: the small CPU preset (levels 16², 8², 4², 2², S = 340),
//!   d_model 128, 8 heads (Dh 16), 4 points; Lq = 340 and Lq = 20.
//!
//! B = 1. Core inputs are random: locations uniform in [0, 1], weights softmaxed over the
//! `L·P` samples; all three inputs are trainable, as in the layer (value and weights come
//! from linear layers). The layer's inputs are random tensors without gradient and its
//! parameters trainable (sampling offsets random, a few pixels). Backward passes start
//! from the sum of the output. `scripts/torch_msda_bench.py` times PyTorch's reference core
//! (`grid_sample`) at the same cases.
//!
//! Run with `RAYON_NUM_THREADS=2 CANDLE_NUM_THREADS=2 cargo bench -p d3g-model --bench msda
//! -- --warm-up-time 1 --measurement-time 3`.

use candle_core::{DType, Device, Tensor, Var, D};
use candle_nn::{Init, VarBuilder, VarMap};
use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use d3g_model::deformable::msda::{
    ms_deform_attn_core, ms_deform_attn_core_composed, Levels, MsDeformAttn, MsDeformAttnConfig,
};

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// `(name, levels, d_model, Lq)`, all with 8 heads and 4 points.
type Case = (&'static str, Vec<(usize, usize)>, usize, usize);

fn cases() -> Vec<Case> {
    let big = vec![(40, 40), (20, 20), (10, 10), (5, 5)];
    let small = vec![(16, 16), (8, 8), (4, 4), (2, 2)];
    vec![
        ("enc320", big.clone(), 256, 2125),
        ("dec320", big, 256, 100),
        ("enc_small", small.clone(), 128, 340),
        ("dec_small", small, 128, 20),
    ]
}

const HEADS: usize = 8;
const POINTS: usize = 4;

type Core = fn(&Tensor, &Levels, &Tensor, &Tensor) -> d3g_model::Result<Tensor>;

fn bench_core(c: &mut Criterion) {
    let dev = Device::Cpu;
    let mut group = c.benchmark_group("msda_core");
    group.sample_size(10);
    for (name, shapes, d, lq) in cases() {
        let levels = Levels::new(shapes).expect("levels");
        let (s, l, dh) = (levels.total(), levels.len(), d / HEADS);
        let var = |t: Tensor| Var::from_tensor(&t).expect("var");
        let value = var(Tensor::randn(0f32, 1.0, (1, s, HEADS, dh), &dev).expect("rand"));
        let loc = var(Tensor::rand(0f32, 1.0, (1, lq, HEADS, l, POINTS, 2), &dev).expect("rand"));
        let logits = Tensor::randn(0f32, 1.0, (1, lq, HEADS, l * POINTS), &dev).expect("rand");
        let attw = d3g_model::ops::softmax(&logits, D::Minus1)
            .and_then(|a| a.reshape((1, lq, HEADS, l, POINTS)))
            .expect("softmax");
        let attw = var(attw);
        let paths: [(&str, Core); 2] = [
            ("kernel", ms_deform_attn_core),
            ("composed", ms_deform_attn_core_composed),
        ];
        for (path, core) in paths {
            let id = format!("{path}/{name}");
            group.bench_function(BenchmarkId::new("forward", &id), |bench| {
                bench.iter(|| core(&value, &levels, &loc, &attw).expect("forward"))
            });
            group.bench_function(BenchmarkId::new("forward_backward", &id), |bench| {
                bench.iter(|| {
                    let out = core(&value, &levels, &loc, &attw).expect("forward");
                    out.sum_all().expect("sum").backward().expect("backward")
                })
            });
        }
    }
    group.finish();
}

fn bench_layer(c: &mut Criterion) {
    let dev = Device::Cpu;
    let mut group = c.benchmark_group("msda_layer");
    group.sample_size(10);
    for (name, shapes, d, lq) in cases() {
        let levels = Levels::new(shapes).expect("levels");
        let (s, l) = (levels.total(), levels.len());
        let cfg = MsDeformAttnConfig {
            d_model: d,
            n_levels: l,
            n_heads: HEADS,
            n_points: POINTS,
        };
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &dev);
        // Random offsets and weight logits instead of the zero init, so that samples spread.
        let so = vb.pp("sampling_offsets");
        so.get_with_hints(
            (HEADS * l * POINTS * 2, d),
            "weight",
            Init::Randn {
                mean: 0.0,
                stdev: 0.05,
            },
        )
        .expect("weight");
        let aw = vb.pp("attention_weights");
        aw.get_with_hints(
            (HEADS * l * POINTS, d),
            "weight",
            Init::Randn {
                mean: 0.0,
                stdev: 0.05,
            },
        )
        .expect("weight");
        let layer = MsDeformAttn::new(cfg, vb).expect("layer builds");
        let query = Tensor::randn(0f32, 1.0, (1, lq, d), &dev).expect("rand");
        let refp = Tensor::rand(0f32, 1.0, (1, lq, l, 2), &dev).expect("rand");
        let input = Tensor::randn(0f32, 1.0, (1, s, d), &dev).expect("rand");
        group.bench_function(BenchmarkId::new("forward", name), |bench| {
            bench.iter(|| {
                layer
                    .forward(&query, &refp, &input, &levels, None)
                    .expect("forward")
            })
        });
        group.bench_function(BenchmarkId::new("forward_backward", name), |bench| {
            bench.iter(|| {
                let out = layer
                    .forward(&query, &refp, &input, &levels, None)
                    .expect("forward");
                out.sum_all().expect("sum").backward().expect("backward")
            })
        });
    }
    group.finish();
}

criterion_group!(benches, bench_core, bench_layer);
criterion_main!(benches);
