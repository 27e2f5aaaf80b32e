//! Shared test helpers: seeded random batches and an independent plain-`f64` loop
//! implementation of every loss term (the reference the candle code is checked against).
#![allow(dead_code)]

use candle_core::{DType, Device, Tensor};
use d3g_loss::Target;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// A seeded generator.
pub fn rng(seed: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(seed)
}

/// A random valid normalized `cx, cy, w, h` box.
pub fn random_box(rng: &mut ChaCha8Rng) -> [f32; 4] {
    [
        rng.random_range(0.2..0.8f32),
        rng.random_range(0.2..0.8f32),
        rng.random_range(0.05..0.4f32),
        rng.random_range(0.05..0.4f32),
    ]
}

/// A random target with `p` objects, labels below `num_classes`, a random 0/1 graph.
pub fn random_target(rng: &mut ChaCha8Rng, p: usize, num_classes: usize) -> Target {
    let boxes: Vec<[f32; 4]> = (0..p).map(|_| random_box(rng)).collect();
    let labels: Vec<u32> = (0..p)
        .map(|_| rng.random_range(0..num_classes as u32))
        .collect();
    let graph: Vec<Vec<u8>> = (0..p)
        .map(|i| {
            (0..p)
                .map(|j| u8::from(i != j && rng.random_bool(0.3)))
                .collect()
        })
        .collect();
    Target::from_cxcywh(&boxes, &labels, &graph, &Device::Cpu).unwrap()
}

/// Random `(B, Q, C+1)` logits, `(B, Q, 4)` boxes and `(B, Q, Q)` graph logits as f64 vectors.
pub fn random_layer(
    rng: &mut ChaCha8Rng,
    b: usize,
    q: usize,
    c1: usize,
) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
    let logits = (0..b * q * c1)
        .map(|_| rng.random_range(-2.0..2.0f64))
        .collect();
    let boxes = (0..b * q)
        .flat_map(|_| random_box(rng).map(f64::from))
        .collect();
    let graph = (0..b * q * q)
        .map(|_| rng.random_range(-3.0..3.0f64))
        .collect();
    (logits, boxes, graph)
}

/// Host copy of a target: boxes, labels, graph rows.
pub struct PlainTarget {
    pub boxes: Vec<[f64; 4]>,
    pub labels: Vec<usize>,
    pub graph: Vec<Vec<f64>>,
}

pub fn plain_target(t: &Target) -> PlainTarget {
    let p = t.len();
    let boxes = t
        .boxes
        .to_dtype(DType::F64)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f64>()
        .unwrap();
    let graph = t
        .graph
        .to_dtype(DType::F64)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f64>()
        .unwrap();
    PlainTarget {
        boxes: boxes.chunks(4).map(|b| [b[0], b[1], b[2], b[3]]).collect(),
        labels: t.labels.iter().map(|&l| l as usize).collect(),
        graph: (0..p).map(|i| graph[i * p..(i + 1) * p].to_vec()).collect(),
    }
}

/// GIoU of two cxcywh boxes, written out from the definition in f64.
pub fn giou_f64(a: [f64; 4], b: [f64; 4]) -> f64 {
    let xyxy = |v: [f64; 4]| {
        [
            v[0] - v[2] / 2.0,
            v[1] - v[3] / 2.0,
            v[0] + v[2] / 2.0,
            v[1] + v[3] / 2.0,
        ]
    };
    let (a, b) = (xyxy(a), xyxy(b));
    let inter =
        (a[2].min(b[2]) - a[0].max(b[0])).max(0.0) * (a[3].min(b[3]) - a[1].max(b[1])).max(0.0);
    let area = |v: [f64; 4]| (v[2] - v[0]) * (v[3] - v[1]);
    let union = area(a) + area(b) - inter;
    let hull = (a[2].max(b[2]) - a[0].min(b[0])) * (a[3].max(b[3]) - a[1].min(b[1]));
    inter / union - (hull - union) / hull
}

/// Reference terms of one layer: (ce, l1, giou, graph), from loops over the definitions.
pub fn reference_terms(
    logits: &[f64],
    boxes: &[f64],
    graph: &[f64],
    (b, q, c1): (usize, usize, usize),
    targets: &[PlainTarget],
    indices: &[Vec<(usize, usize)>],
    eos_coef: f64,
) -> (f64, f64, f64, f64) {
    let num_boxes = (targets.iter().map(|t| t.labels.len()).sum::<usize>()).max(1) as f64;
    // Cross-entropy: weighted mean of −log softmax over all B·Q queries.
    let (mut num, mut den) = (0.0, 0.0);
    for img in 0..b {
        for query in 0..q {
            let row = &logits[(img * q + query) * c1..(img * q + query + 1) * c1];
            let matched = indices[img].iter().find(|&&(qq, _)| qq == query);
            let (class, w) = match matched {
                Some(&(_, t)) => (targets[img].labels[t], 1.0),
                None => (c1 - 1, eos_coef),
            };
            let lse = row.iter().map(|x| x.exp()).sum::<f64>().ln();
            num += w * (lse - row[class]);
            den += w;
        }
    }
    let ce = num / den;
    // Boxes: L1 and 1 − GIoU over matched pairs, / num_boxes.
    let (mut l1, mut giou) = (0.0, 0.0);
    for img in 0..b {
        for &(query, t) in &indices[img] {
            let pb: [f64; 4] = std::array::from_fn(|k| boxes[(img * q + query) * 4 + k]);
            let tb = targets[img].boxes[t];
            l1 += (0..4).map(|k| (pb[k] - tb[k]).abs()).sum::<f64>();
            giou += 1.0 - giou_f64(pb, tb);
        }
    }
    // Graph: for every pair of objects (j, k), the logit between their matched queries
    // (0 when one is unmatched), BCE with the ground truth, mean over P², × P, / B.
    let mut g = 0.0;
    for img in 0..b {
        let p = targets[img].labels.len();
        if p == 0 {
            continue;
        }
        let query_of = |t: usize| {
            indices[img]
                .iter()
                .find(|&&(_, tt)| tt == t)
                .map(|&(qq, _)| qq)
        };
        let mut sum = 0.0;
        for j in 0..p {
            for k in 0..p {
                let x = match (query_of(j), query_of(k)) {
                    (Some(qj), Some(qk)) => graph[(img * q + qj) * q + qk],
                    _ => 0.0,
                };
                let y = targets[img].graph[j][k];
                let s = 1.0 / (1.0 + (-x).exp());
                sum += -(y * s.ln() + (1.0 - y) * (1.0 - s).ln());
            }
        }
        g += sum / (p * p) as f64 * p as f64;
    }
    (ce, l1 / num_boxes, giou / num_boxes, g / b as f64)
}

/// Builds an f64 tensor.
pub fn t64(data: &[f64], shape: &[usize]) -> Tensor {
    Tensor::from_slice(data, shape, &Device::Cpu).unwrap()
}
