//! Criterion benches of the R-CNN baselines' ROIAlign and of one VMRN relation step, on the
//! CPU, f32, batch 1, inputs drawn from a fixed seed.
//!
//! - `roi_align_box_head/forward` and `/forward_backward`: [`roi_align`] of the box head's 512
//!   sampled ROIs per image on one `(1, 256, 128, 128)` map (p2 of a 512² input, spatial
//!   scale 1/4), 7 × 7, aligned, adaptive sampling (detectron2's ROIAlignV2), the sample
//!   table built in every iteration; the backward pass is the gradient of the output's sum
//!   w.r.t. the map (a [`Var`]).
//! - `vmrn_step_n8/forward_backward`: one relation step of VMRN at the paper's widths on 8
//!   objects: the [`RoiPooler`] (p2–p5 of a 512² input, 256 channels, strides 4–32, canonical
//!   box size 224) of the 8 object boxes and of their 28 [`triu_union_boxes`], the stacked
//!   `[subject, object, union]` maps of the [`triu_pairs`], the [`VmrnHead`]
//!   ([`VmrnHeadConfig::paper`], BatchNorm on batch statistics), the [`relation_loss`]
//!   (class weights 0.1 / 1 / 1) on fixed random labels, and the backward pass to the head's
//!   parameters and the four maps.
//!
//! Boxes are drawn as in the PyTorch script: `x1, y1` uniform in `[0, 512 - 40]`, width and
//! height `8 + 200·u` (`u` uniform in `[0, 1]`), the far corner clamped to 512. The head's
//! convolution and linear parameters are uniform in `±1/sqrt(fan_in)` (PyTorch's default
//! initialisation) from the same seeded generator.
//!
//! `scripts/torch_rcnn_bench.py` times the same cases (same shapes, the same box
//! distribution) with torchvision's `roi_align` and a PyTorch VMRN head.
//!
//! Run with `cargo bench -p d3g-rcnn --bench rcnn` (add `-- --warm-up-time 1
//! --measurement-time 3` for a short run).

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use criterion::{criterion_group, criterion_main, Criterion};
use d3g_rcnn::{
    relation_loss, roi_align, triu_pairs, triu_union_boxes, Box4, RoiAlignConfig, RoiPooler,
    VmrnHead, VmrnHeadConfig,
};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// The input side (pixels).
const SIZE: f32 = 512.0;
/// Channels of every FPN map.
const C: usize = 256;
/// ROIs of the box head per image.
const BOX_HEAD_ROIS: usize = 512;
/// Objects of the relation step.
const OBJECTS: usize = 8;

/// `n` boxes: corner uniform in `[0, SIZE - 40]`, sides `8 + 200·u`, clamped to the image.
fn random_boxes(n: usize, rng: &mut ChaCha8Rng) -> Vec<Box4> {
    (0..n)
        .map(|_| {
            let (x, y) = (
                rng.random::<f32>() * (SIZE - 40.0),
                rng.random::<f32>() * (SIZE - 40.0),
            );
            let (w, h) = (
                8.0 + rng.random::<f32>() * 200.0,
                8.0 + rng.random::<f32>() * 200.0,
            );
            [x, y, (x + w).min(SIZE), (y + h).min(SIZE)]
        })
        .collect()
}

/// A standard-normal tensor of `shape` (Box–Muller).
fn randn(shape: &[usize], rng: &mut ChaCha8Rng) -> Tensor {
    let n: usize = shape.iter().product();
    let data: Vec<f32> = (0..n)
        .map(|_| {
            let u1 = 1.0 - rng.random::<f64>();
            let u2 = rng.random::<f64>();
            ((-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()) as f32
        })
        .collect();
    Tensor::from_vec(data, shape, &Device::Cpu).expect("randn")
}

/// A tensor of `shape` uniform in `[-bound, bound]`.
fn uniform(shape: &[usize], bound: f32, rng: &mut ChaCha8Rng) -> Tensor {
    let n: usize = shape.iter().product();
    let data: Vec<f32> = (0..n)
        .map(|_| (2.0 * rng.random::<f32>() - 1.0) * bound)
        .collect();
    Tensor::from_vec(data, shape, &Device::Cpu).expect("uniform")
}

/// The paper's VMRN head on a `VarMap`, its convolution and linear weights and biases
/// redrawn from `rng` uniform in `±1/sqrt(fan_in)` (BatchNorm keeps its constant inits).
fn vmrn_head(rng: &mut ChaCha8Rng) -> (VarMap, VmrnHead) {
    let vm = VarMap::new();
    let head = VmrnHead::new(
        VmrnHeadConfig::paper(),
        VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu),
    )
    .expect("VMRN head builds");
    {
        let data = vm.data().lock().expect("varmap lock");
        let mut names: Vec<&String> = data.keys().collect();
        names.sort();
        for name in names {
            let Some(prefix) = name.strip_suffix(".weight") else {
                continue;
            };
            let weight = &data[name];
            let dims = weight.dims().to_vec();
            if dims.len() < 2 {
                continue; // BatchNorm's scale
            }
            let fan_in: usize = dims[1..].iter().product();
            let bound = 1.0 / (fan_in as f32).sqrt();
            weight.set(&uniform(&dims, bound, rng)).expect("set weight");
            let bias = &data[&format!("{prefix}.bias")];
            bias.set(&uniform(bias.dims(), bound, rng))
                .expect("set bias");
        }
    }
    (vm, head)
}

fn bench_roi_align(c: &mut Criterion) {
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let side = SIZE as usize / 4;
    let feat = Var::from_tensor(&randn(&[1, C, side, side], &mut rng)).expect("var");
    let rows: Vec<f32> = random_boxes(BOX_HEAD_ROIS, &mut rng)
        .into_iter()
        .flat_map(|b| [0.0, b[0], b[1], b[2], b[3]])
        .collect();
    let rois = Tensor::from_vec(rows, (BOX_HEAD_ROIS, 5), &Device::Cpu).expect("rois");
    let cfg = RoiAlignConfig::v2_7x7(0.25);

    let mut group = c.benchmark_group("roi_align_box_head");
    group.sample_size(10);
    group.bench_function("forward", |bench| {
        bench.iter(|| roi_align(feat.as_tensor(), &rois, &cfg).expect("roi_align"))
    });
    group.bench_function("forward_backward", |bench| {
        bench.iter(|| {
            let out = roi_align(feat.as_tensor(), &rois, &cfg).expect("roi_align");
            out.sum_all().expect("sum").backward().expect("backward")
        })
    });
    group.finish();
}

fn bench_vmrn_step(c: &mut Criterion) {
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let (_vm, head) = vmrn_head(&mut rng);
    let levels: Vec<Var> = (2..=5)
        .map(|k| {
            let side = SIZE as usize >> k;
            Var::from_tensor(&randn(&[1, C, side, side], &mut rng)).expect("var")
        })
        .collect();
    let maps: Vec<Tensor> = levels.iter().map(|v| v.as_tensor().clone()).collect();
    let pooler = RoiPooler::new(7, &[4, 8, 16, 32], 224.0).expect("pooler");

    let objects = random_boxes(OBJECTS, &mut rng);
    let unions = triu_union_boxes(&objects).expect("union boxes");
    let pairs = triu_pairs(OBJECTS).expect("pairs");
    let subject: Vec<u32> = pairs.iter().map(|&(i, _)| i as u32).collect();
    let object: Vec<u32> = pairs.iter().map(|&(_, j)| j as u32).collect();
    let subject = Tensor::new(subject.as_slice(), &Device::Cpu).expect("subject index");
    let object = Tensor::new(object.as_slice(), &Device::Cpu).expect("object index");
    let labels: Vec<u8> = (0..pairs.len()).map(|_| rng.random_range(0..3)).collect();

    let mut group = c.benchmark_group(format!("vmrn_step_n{OBJECTS}"));
    group.sample_size(10);
    group.bench_function("forward_backward", |bench| {
        bench.iter(|| {
            let o = pooler.forward(&maps, &[&objects]).expect("pool objects");
            let u = pooler.forward(&maps, &[&unions]).expect("pool unions");
            let x = Tensor::cat(
                &[
                    o.index_select(&subject, 0).expect("subjects"),
                    o.index_select(&object, 0).expect("objects"),
                    u,
                ],
                1,
            )
            .expect("stack");
            let logits = head.forward(&x, true).expect("head");
            let loss = relation_loss(&logits, &labels).expect("loss");
            loss.loss.backward().expect("backward")
        })
    });
    group.finish();
}

criterion_group!(benches, bench_roi_align, bench_vmrn_step);
criterion_main!(benches);
