//! Seeded generators of synthetic evaluation cases, shared by the tests, the benchmark and
//! the fixture example (`#[path]`-included there). Everything is a pure function of the
//! seed (ChaCha8).
#![allow(dead_code)]

use std::path::PathBuf;

use d3g_metrics::coco_format::{ANNOTATIONS_FILE, RELATIONS_FILE, RESULTS_FILE};
use d3g_metrics::{GroundTruth, ImageRecord, Prediction};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// The workspace root.
pub fn workspace() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// fixtures/metrics/coco: annotations.json, results.json, relations.json.
pub fn coco_fixture() -> [PathBuf; 3] {
    let dir = workspace().join("fixtures/metrics/coco");
    [ANNOTATIONS_FILE, RESULTS_FILE, RELATIONS_FILE].map(|name| dir.join(name))
}

/// A seeded generator.
pub fn rng(seed: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(seed)
}

fn round(v: f64, decimals: i32) -> f64 {
    let s = 10f64.powi(decimals);
    (v * s).round() / s
}

/// A bin scene: `n` boxes crowded in the middle of a 640×480 frame with labels in `0..classes`; object j > i lies
/// on object i (graph[i][j] = 1) with probability `p_on` when their boxes overlap. Acyclic.
pub fn scene(rng: &mut ChaCha8Rng, n: usize, classes: u32, p_on: f64) -> GroundTruth {
    let boxes: Vec<[f64; 4]> = (0..n)
        .map(|_| {
            // objects crowd in the bin, the middle of the frame
            let w = rng.random_range(20.0..140.0);
            let h = rng.random_range(20.0..140.0);
            let x = rng.random_range(120.0..520.0 - w);
            let y = rng.random_range(90.0..390.0 - h);
            [round(x, 2), round(y, 2), round(x + w, 2), round(y + h, 2)]
        })
        .collect();
    let labels = (0..n).map(|_| rng.random_range(0..classes)).collect();
    let mut graph = vec![vec![0u8; n]; n];
    for i in 0..n {
        for j in i + 1..n {
            let (a, b) = (boxes[i], boxes[j]);
            let overlap = a[0] < b[2] && b[0] < a[2] && a[1] < b[3] && b[1] < a[3];
            if overlap && rng.random_bool(p_on) {
                graph[i][j] = 1;
            }
        }
    }
    GroundTruth {
        boxes,
        labels,
        graph,
    }
}

/// A scene of `n` disjoint boxes (a grid of 60×50 cells) whose graph has `relations` random
/// acyclic edges (j > i lies on i), for perfect/transposed tests.
pub fn grid_scene(rng: &mut ChaCha8Rng, n: usize, classes: u32, relations: usize) -> GroundTruth {
    let boxes: Vec<[f64; 4]> = (0..n)
        .map(|k| {
            let (cx, cy) = ((k % 10) as f64 * 64.0, (k / 10) as f64 * 48.0);
            let w = rng.random_range(12.0..60.0);
            let h = rng.random_range(12.0..45.0);
            [cx, cy, cx + round(w, 1), cy + round(h, 1)]
        })
        .collect();
    let labels = (0..n).map(|_| rng.random_range(0..classes)).collect();
    let mut graph = vec![vec![0u8; n]; n];
    let max = n * (n - 1) / 2;
    let mut placed = 0;
    while placed < relations.min(max) {
        let i = rng.random_range(0..n);
        let j = rng.random_range(0..n);
        let (i, j) = (i.min(j), i.max(j));
        if i != j && graph[i][j] == 0 {
            graph[i][j] = 1;
            placed += 1;
        }
    }
    GroundTruth {
        boxes,
        labels,
        graph,
    }
}

/// The perfect prediction of `gt`: same boxes, labels and graph, scores > 0.5 (distinct
/// unless `tied`, then all 1.0).
pub fn perfect(rng: &mut ChaCha8Rng, gt: &GroundTruth, tied: bool) -> Prediction {
    let n = gt.boxes.len();
    let scores = (0..n)
        .map(|_| {
            if tied {
                1.0
            } else {
                rng.random_range(0.55..1.0)
            }
        })
        .collect();
    let graph = gt
        .graph
        .iter()
        .map(|row| {
            row.iter()
                .map(|&v| if v == 1 { 0.99 } else { 0.01 })
                .collect()
        })
        .collect();
    Prediction {
        boxes: gt.boxes.clone(),
        labels: gt.labels.clone(),
        scores,
        graph,
    }
}

/// `p` with its graph transposed (every relation reversed).
pub fn transposed(p: &Prediction) -> Prediction {
    let n = p.boxes.len();
    let graph = (0..n)
        .map(|i| (0..n).map(|j| p.graph[j][i]).collect())
        .collect();
    Prediction { graph, ..p.clone() }
}

/// A DETR-like noisy prediction of `gt` with `slots` output slots: most objects found
/// (jittered box, occasionally wrong label, score 0.3–1), some duplicates, the remaining
/// slots low-score background; edge probabilities high on true relations, low elsewhere,
/// with some flips.
pub fn noisy(rng: &mut ChaCha8Rng, gt: &GroundTruth, slots: usize, classes: u32) -> Prediction {
    let n = gt.boxes.len();
    let mut boxes = Vec::with_capacity(slots);
    let mut labels = Vec::with_capacity(slots);
    let mut scores = Vec::with_capacity(slots);
    let mut source: Vec<Option<usize>> = Vec::with_capacity(slots);
    for g in 0..n {
        let copies = match rng.random_range(0..20) {
            0..=1 => 0,
            2 => 2,
            _ => 1,
        };
        for _ in 0..copies {
            if boxes.len() == slots {
                break;
            }
            let b = gt.boxes[g];
            let (w, h) = (b[2] - b[0], b[3] - b[1]);
            let j = rng.random_range(0.0..0.25);
            let dx = rng.random_range(-j..j) * w;
            let dy = rng.random_range(-j..j) * h;
            let x1 = (b[0] + dx).max(0.0);
            let y1 = (b[1] + dy).max(0.0);
            let x2 = (b[2] + dx + rng.random_range(-0.1..0.1) * w).max(x1 + 1.0);
            let y2 = (b[3] + dy + rng.random_range(-0.1..0.1) * h).max(y1 + 1.0);
            boxes.push([round(x1, 2), round(y1, 2), round(x2, 2), round(y2, 2)]);
            labels.push(if rng.random_bool(0.9) {
                gt.labels[g]
            } else {
                rng.random_range(0..classes)
            });
            scores.push(round(rng.random_range(0.3..1.0), 4));
            source.push(Some(g));
        }
    }
    while boxes.len() < slots {
        let w = rng.random_range(10.0..120.0);
        let h = rng.random_range(10.0..120.0);
        let x = rng.random_range(0.0..640.0 - w);
        let y = rng.random_range(0.0..480.0 - h);
        boxes.push([round(x, 2), round(y, 2), round(x + w, 2), round(y + h, 2)]);
        labels.push(rng.random_range(0..classes));
        let s: f64 = rng.random_range(0.0..1.0);
        scores.push(round(s * s * s * 0.6, 4));
        source.push(None);
    }
    // shuffle slots: DETR queries come in no particular order
    for i in (1..slots).rev() {
        let j = rng.random_range(0..=i);
        boxes.swap(i, j);
        labels.swap(i, j);
        scores.swap(i, j);
        source.swap(i, j);
    }
    let graph = (0..slots)
        .map(|i| {
            (0..slots)
                .map(|j| {
                    let truth = match (source[i], source[j]) {
                        (Some(a), Some(b)) if a != b => Some(gt.graph[a][b] == 1),
                        _ => None,
                    };
                    let p: f64 = match truth {
                        Some(true) if rng.random_bool(0.85) => rng.random_range(0.55..1.0),
                        Some(false) if rng.random_bool(0.95) => rng.random_range(0.0..0.45),
                        Some(_) => rng.random_range(0.0..1.0),
                        None => rng.random_range(0.0..0.6),
                    };
                    if i == j {
                        0.0
                    } else {
                        round(p, 3)
                    }
                })
                .collect()
        })
        .collect();
    Prediction {
        boxes,
        labels,
        scores,
        graph,
    }
}

/// `images` noisy records with up to `max_gt` objects (at least 1) and `slots` prediction
/// slots, subsets by difficulty ("easy" ≤ 5 objects, "medium" ≤ 10, "hard" above).
pub fn dataset(
    seed: u64,
    images: usize,
    max_gt: usize,
    slots: usize,
    classes: u32,
) -> Vec<ImageRecord> {
    let mut rng = rng(seed);
    (0..images)
        .map(|k| {
            let n = rng.random_range(1..=max_gt);
            let gt = scene(&mut rng, n, classes, 0.6);
            let pred = noisy(&mut rng, &gt, slots, classes);
            let subset = match n {
                0..=5 => "easy",
                6..=10 => "medium",
                _ => "hard",
            };
            ImageRecord {
                image_id: format!("synthetic/{k}"),
                subset: Some(subset.into()),
                gt,
                pred,
            }
        })
        .collect()
}

/// Writes records as JSON Lines.
pub fn to_jsonl(records: &[ImageRecord]) -> String {
    let mut s = String::new();
    for r in records {
        s.push_str(&serde_json::to_string(r).expect("records serialize"));
        s.push('\n');
    }
    s
}

/// Where the committed multi-image fixture lives, relative to the workspace root.
pub const FIXTURE: &str = "fixtures/metrics/synthetic_subsets.jsonl";

/// The records of the committed fixture: 24 noisy images, 1–15 objects, 20 slots, 6
/// classes, subsets easy/medium/hard.
pub fn fixture_records() -> Vec<ImageRecord> {
    dataset(2024, 24, 15, 20, 6)
}

/// One crowded image: `n` GT objects piled in the bin ([`scene`]: object j > i lies on an
/// overlapping object i with probability `p_on`), about 90 % of them of class 0 and the
/// rest of classes 1–3, and `n` prediction slots: a jittered copy of most GT objects (a
/// few twice, a few with another label), low-score background boxes in the others. The
/// n×n edge-probability matrix is dense: a true relation (between copies of GT objects
/// related that way) crosses 0.5 with probability 0.9, any other ordered pair with
/// probability `p_edge`.
pub fn crowded_image(seed: u64, n: usize, p_on: f64, p_edge: f64) -> ImageRecord {
    let mut rng = rng(seed);
    let mut gt = scene(&mut rng, n, 1, p_on);
    for l in &mut gt.labels {
        if rng.random_bool(0.1) {
            *l = rng.random_range(1..4);
        }
    }
    let jitter = |rng: &mut ChaCha8Rng, b: [f64; 4]| {
        let (w, h) = (b[2] - b[0], b[3] - b[1]);
        let j = rng.random_range(0.0..0.2);
        let dx = rng.random_range(-j..=j) * w;
        let dy = rng.random_range(-j..=j) * h;
        let x1 = (b[0] + dx).max(0.0);
        let y1 = (b[1] + dy).max(0.0);
        let x2 = (b[2] + dx + rng.random_range(-0.1..0.1) * w).max(x1 + 1.0);
        let y2 = (b[3] + dy + rng.random_range(-0.1..0.1) * h).max(y1 + 1.0);
        [round(x1, 2), round(y1, 2), round(x2, 2), round(y2, 2)]
    };
    let mut source: Vec<Option<usize>> = Vec::with_capacity(n);
    let mut boxes = Vec::with_capacity(n);
    let mut labels = Vec::with_capacity(n);
    let mut scores = Vec::with_capacity(n);
    for g in 0..n {
        let copies = match rng.random_range(0..20) {
            0 => 0,
            1 => 2,
            _ => 1,
        };
        for _ in 0..copies {
            if boxes.len() < n {
                boxes.push(jitter(&mut rng, gt.boxes[g]));
                labels.push(if rng.random_bool(0.95) {
                    gt.labels[g]
                } else {
                    rng.random_range(0..4)
                });
                scores.push(round(rng.random_range(0.3..1.0), 3));
                source.push(Some(g));
            }
        }
    }
    while boxes.len() < n {
        let (w, h) = (rng.random_range(20.0..140.0), rng.random_range(20.0..140.0));
        let (x, y) = (
            rng.random_range(120.0..520.0 - w),
            rng.random_range(90.0..390.0 - h),
        );
        boxes.push([round(x, 2), round(y, 2), round(x + w, 2), round(y + h, 2)]);
        labels.push(0);
        scores.push(round(rng.random_range(0.0..0.3), 3));
        source.push(None);
    }
    let graph = (0..n)
        .map(|i| {
            (0..n)
                .map(|j| {
                    let truth = match (source[i], source[j]) {
                        (Some(a), Some(b)) if a != b => gt.graph[a][b] == 1,
                        _ => false,
                    };
                    let on = rng.random_bool(if truth { 0.9 } else { p_edge });
                    match (i == j, on) {
                        (true, _) => 0.0,
                        (false, true) => round(rng.random_range(0.5..1.0), 3).max(0.501),
                        (false, false) => round(rng.random_range(0.0..0.5), 3),
                    }
                })
                .collect()
        })
        .collect();
    ImageRecord {
        image_id: format!("crowded/{seed}/{n}"),
        subset: None,
        gt,
        pred: Prediction {
            boxes,
            labels,
            scores,
            graph,
        },
    }
}
