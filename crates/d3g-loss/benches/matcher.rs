//! Criterion benches of the Hungarian matcher and of the whole `SetCriterion`.
//!
//! - `matcher/forward/Q100_P35`: one image, 100 queries × 35 targets, 98 classes (the
//!   paper's `detr_r50` query count on a crowded MetaGraspNetV2 bin), cost matrix + solve;
//! - `matcher/solve/Q100_P35`: Kuhn–Munkres alone on the precomputed cost matrix;
//! - `criterion/{forward,forward_backward}/B8_Q20_P8_L2`: batch 8, 20 queries, 8 targets per
//!   image, 2 decoder layers with relation logits (the CPU training setting).
//!
//! CPU only (the matcher always runs on the host); inputs are seeded.

use candle_core::{DType, Device, Tensor, Var};
use criterion::{criterion_group, criterion_main, Criterion};
use d3g_loss::{
    linear_sum_assignment, HungarianMatcher, LayerPrediction, LossConfig, MatcherConfig,
    SetCriterion, Target,
};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

const NUM_CLASSES: usize = 98;

fn random_box(rng: &mut ChaCha8Rng) -> [f32; 4] {
    [
        rng.random_range(0.1..0.9f32),
        rng.random_range(0.1..0.9f32),
        rng.random_range(0.02..0.3f32),
        rng.random_range(0.02..0.3f32),
    ]
}

fn random_target(rng: &mut ChaCha8Rng, p: usize) -> Target {
    let boxes: Vec<[f32; 4]> = (0..p).map(|_| random_box(rng)).collect();
    let labels: Vec<u32> = (0..p)
        .map(|_| rng.random_range(1..NUM_CLASSES as u32))
        .collect();
    let graph: Vec<Vec<u8>> = (0..p)
        .map(|i| {
            (0..p)
                .map(|j| u8::from(i != j && rng.random_bool(0.1)))
                .collect()
        })
        .collect();
    Target::from_cxcywh(&boxes, &labels, &graph, &Device::Cpu).unwrap()
}

fn random_tensor(rng: &mut ChaCha8Rng, shape: &[usize], lo: f32, hi: f32) -> Tensor {
    let n = shape.iter().product();
    let v: Vec<f32> = (0..n).map(|_| rng.random_range(lo..hi)).collect();
    Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
}

fn random_boxes(rng: &mut ChaCha8Rng, b: usize, q: usize) -> Tensor {
    let v: Vec<f32> = (0..b * q).flat_map(|_| random_box(rng)).collect();
    Tensor::from_vec(v, (b, q, 4), &Device::Cpu).unwrap()
}

fn bench_matcher(c: &mut Criterion) {
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let (q, p) = (100, 35);
    let logits = random_tensor(&mut rng, &[1, q, NUM_CLASSES + 1], -3.0, 3.0);
    let boxes = random_boxes(&mut rng, 1, q);
    let targets = vec![random_target(&mut rng, p)];
    let matcher = HungarianMatcher::new(MatcherConfig::detr()).unwrap();
    let mut group = c.benchmark_group("matcher");
    group.bench_function("forward/Q100_P35", |bench| {
        bench.iter(|| matcher.forward(&logits, &boxes, &targets).unwrap())
    });
    let host_logits = logits.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let host_boxes = boxes.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let tgt = targets[0].boxes.to_vec2::<f32>().unwrap();
    let tgt: Vec<[f32; 4]> = tgt.iter().map(|b| [b[0], b[1], b[2], b[3]]).collect();
    let cost = matcher.cost_matrix(
        &host_logits,
        NUM_CLASSES + 1,
        &host_boxes,
        &targets[0].labels,
        &tgt,
    );
    group.bench_function("solve/Q100_P35", |bench| {
        bench.iter(|| linear_sum_assignment(&cost, q, p).unwrap())
    });
    group.finish();
}

fn bench_criterion(c: &mut Criterion) {
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let (b, q, p, layers) = (8, 20, 8, 2);
    let targets: Vec<Target> = (0..b).map(|_| random_target(&mut rng, p)).collect();
    let vars: Vec<(Var, Var, Var)> = (0..layers)
        .map(|_| {
            (
                Var::from_tensor(&random_tensor(
                    &mut rng,
                    &[b, q, NUM_CLASSES + 1],
                    -3.0,
                    3.0,
                ))
                .unwrap(),
                Var::from_tensor(&random_boxes(&mut rng, b, q)).unwrap(),
                Var::from_tensor(&random_tensor(&mut rng, &[b, q, q], -3.0, 3.0)).unwrap(),
            )
        })
        .collect();
    let preds: Vec<LayerPrediction> = vars
        .iter()
        .map(|(l, bx, g)| LayerPrediction {
            logits: l.as_tensor(),
            boxes: bx.as_tensor(),
            blocked_by_logits: Some(g.as_tensor()),
        })
        .collect();
    let crit = SetCriterion::new(NUM_CLASSES, LossConfig::d3g()).unwrap();
    assert_eq!(
        crit.loss(&preds, None, &targets).unwrap().total.dtype(),
        DType::F32
    );
    let mut group = c.benchmark_group("criterion");
    group.bench_function("forward/B8_Q20_P8_L2", |bench| {
        bench.iter(|| {
            crit.loss(&preds, None, &targets)
                .unwrap()
                .total
                .to_scalar::<f32>()
                .unwrap()
        })
    });
    group.bench_function("forward_backward/B8_Q20_P8_L2", |bench| {
        bench.iter(|| {
            crit.loss(&preds, None, &targets)
                .unwrap()
                .total
                .backward()
                .unwrap()
        })
    });
    group.finish();
}

criterion_group!(benches, bench_matcher, bench_criterion);
criterion_main!(benches);
