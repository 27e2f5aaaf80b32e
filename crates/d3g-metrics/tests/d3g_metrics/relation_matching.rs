//! The AP_rel matcher (`relation::match_candidates`) against the matching loop of spec §3.4
//! written plainly. Under `d3g` the matcher visits only label-matching GT unless
//! degenerate boxes are present; under `clean` it looks only at the GT triplets that can
//! overlap the candidate by more than 0.5, through an index (GT triplets by subject and
//! object, a k-d tree of union boxes). Seeded random cases with ties, degenerate and
//! duplicated boxes, and images of 1,000 objects of (nearly) one class.

use crate::common;

use d3g_metrics::boxes::{iou, iou_rel_d3g, to_f32, union_box, Box4};
use d3g_metrics::relation::{
    gt_triplets, match_candidates, pred_triplets, rank_candidates, relation_ap, Candidate,
    MatchMode, RelationMatcher, Side, Triplet,
};
use d3g_metrics::relation_quality::{match_detections, oracle_graph};
use d3g_metrics::{EvalConfig, Evaluator, ImageRecord, Protocol};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// The matching loop of spec §3.4 written plainly: every GT visited, every overlap
/// computed, invalid ones multiplied by 0.
fn naive_match(
    cands: &[Candidate],
    pred: Side<'_>,
    gts: &[Triplet],
    gt: Side<'_>,
    mode: MatchMode,
) -> Vec<bool> {
    let f = |b: &Box4| to_f32(b);
    let mut taken = vec![false; gts.len()];
    let mut out = Vec::new();
    for c in cands {
        let (s, o) = (c.triplet.subject, c.triplet.object);
        let ovs: Vec<f32> = gts
            .iter()
            .map(|g| {
                let v = match mode {
                    MatchMode::Relationship => {
                        let a = iou_rel_d3g(&f(&pred.boxes[s]), &f(&gt.boxes[g.subject]));
                        let b = iou_rel_d3g(&f(&pred.boxes[o]), &f(&gt.boxes[g.object]));
                        if a.is_nan() || b.is_nan() {
                            f32::NAN
                        } else {
                            a.min(b)
                        }
                    }
                    MatchMode::Phrase => iou_rel_d3g(
                        &union_box(&f(&pred.boxes[s]), &f(&pred.boxes[o])),
                        &union_box(&f(&gt.boxes[g.subject]), &f(&gt.boxes[g.object])),
                    ),
                };
                let valid =
                    pred.labels[s] == gt.labels[g.subject] && pred.labels[o] == gt.labels[g.object];
                v * if valid { 1.0 } else { 0.0 }
            })
            .collect();
        if ovs.is_empty() || ovs.iter().any(|v| v.is_nan()) {
            out.push(false);
            continue;
        }
        let max = ovs.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        let j = ovs.iter().position(|&v| v == max).unwrap();
        let tp = max > 0.5 && !taken[j];
        if tp {
            taken[j] = true;
        }
        out.push(tp);
    }
    out
}

#[test]
fn fast_matching_equals_the_plain_loop() {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
    let mut tps = 0;
    for case in 0..300 {
        let tiny = case % 3 == 0;
        let boxes = |n: usize, rng: &mut rand_chacha::ChaCha8Rng| -> Vec<Box4> {
            (0..n)
                .map(|_| {
                    let (x, y) = (
                        rng.random_range(0..40) as f64,
                        rng.random_range(0..40) as f64,
                    );
                    let (lo, hi) = if tiny { (1, 5) } else { (4, 30) };
                    let (w, h) = (
                        rng.random_range(lo..hi) as f64,
                        rng.random_range(lo..hi) as f64,
                    );
                    [x, y, x + w, y + h]
                })
                .collect()
        };
        let (n_gt, n_pred) = (rng.random_range(2..8), rng.random_range(2..10));
        let gt_boxes = boxes(n_gt, &mut rng);
        let pred_boxes = boxes(n_pred, &mut rng);
        let gt_labels: Vec<u32> = (0..n_gt).map(|_| rng.random_range(0..2)).collect();
        let pred_labels: Vec<u32> = (0..n_pred).map(|_| rng.random_range(0..2)).collect();
        let graph = |n: usize, rng: &mut rand_chacha::ChaCha8Rng| -> Vec<Vec<u8>> {
            (0..n)
                .map(|_| (0..n).map(|_| u8::from(rng.random_bool(0.4))).collect())
                .collect()
        };
        let gts = gt_triplets(&graph(n_gt, &mut rng));
        let pg: Vec<Vec<f64>> = graph(n_pred, &mut rng)
            .into_iter()
            .map(|r| r.into_iter().map(f64::from).collect())
            .collect();
        let scores: Vec<f64> = (0..n_pred).map(|_| rng.random_range(0.0..1.0)).collect();
        let cands = rank_candidates(
            &pred_triplets(&pg, 0.5, Protocol::D3g),
            &scores,
            Protocol::D3g,
            Some(100),
            false,
        );
        let pred = Side {
            boxes: &pred_boxes,
            labels: &pred_labels,
        };
        let gt = Side {
            boxes: &gt_boxes,
            labels: &gt_labels,
        };
        for mode in [MatchMode::Relationship, MatchMode::Phrase] {
            let got = match_candidates(&cands, pred, &gts, gt, mode, Protocol::D3g);
            tps += got.iter().filter(|t| **t).count();
            assert_eq!(
                match_candidates(&cands, pred, &gts, gt, mode, Protocol::D3g),
                naive_match(&cands, pred, &gts, gt, mode),
                "case {case} {mode:?}"
            );
        }
    }
    assert!(
        tps > 100,
        "{tps} true positives: the cases are too easy to fail"
    );
}

/// The matching loop of spec §3.4 under `clean`, written plainly: every GT triplet visited
/// in order, one of other labels counting as overlap 0 (0·IoU, the IoU being finite), the
/// first maximum kept, TP iff it is above 0.5 and free.
fn naive_match_clean(
    cands: &[Candidate],
    pred: Side<'_>,
    gts: &[Triplet],
    gt: Side<'_>,
    mode: MatchMode,
) -> Vec<bool> {
    let mut taken = vec![false; gts.len()];
    cands
        .iter()
        .map(|c| {
            let (s, o) = (c.triplet.subject, c.triplet.object);
            let mut best: Option<(usize, f64)> = None;
            for (j, g) in gts.iter().enumerate() {
                let valid =
                    pred.labels[s] == gt.labels[g.subject] && pred.labels[o] == gt.labels[g.object];
                let v = match mode {
                    MatchMode::Relationship => iou(&pred.boxes[s], &gt.boxes[g.subject])
                        .min(iou(&pred.boxes[o], &gt.boxes[g.object])),
                    MatchMode::Phrase => iou(
                        &union_box(&pred.boxes[s], &pred.boxes[o]),
                        &union_box(&gt.boxes[g.subject], &gt.boxes[g.object]),
                    ),
                };
                let v = if valid { v } else { 0.0 * v };
                if best.is_none_or(|(_, b)| v > b) {
                    best = Some((j, v));
                }
            }
            match best {
                Some((j, v)) if v > 0.5 && !taken[j] => {
                    taken[j] = true;
                    true
                }
                _ => false,
            }
        })
        .collect()
}

/// Boxes on a grid of `steps` positions and sizes per axis, so that many coincide or share
/// an IoU or a union box (the coarser, the more): every tie of the matching occurs. A few
/// are empty (zero width).
fn grid_boxes(rng: &mut ChaCha8Rng, n: usize, steps: u32, scale: f64) -> Vec<Box4> {
    (0..n)
        .map(|_| {
            let (x, y) = (
                rng.random_range(0..steps) as f64 * 5.0,
                rng.random_range(0..steps) as f64 * 5.0,
            );
            let (w, h) = (
                rng.random_range(0..steps) as f64 * 5.0,
                rng.random_range(1..=steps) as f64 * 5.0,
            );
            [x * scale, y * scale, (x + w) * scale, (y + h) * scale]
        })
        .collect()
}

fn random_graph(rng: &mut ChaCha8Rng, n: usize, p: f64) -> Vec<Vec<u8>> {
    (0..n)
        .map(|_| (0..n).map(|_| u8::from(rng.random_bool(p))).collect())
        .collect()
}

#[test]
fn clean_matching_equals_the_plain_loop() {
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let (mut tps, mut large_groups) = (0, 0);
    for case in 0..600 {
        // Coordinates far beyond the pixel range (1e150) and far below it (1e-160, whose
        // areas underflow) as well: the tree must give way to the scan there.
        let scale = match case % 20 {
            0 => 1e150,
            1 => 1e-160,
            _ => 1.0,
        };
        let (n_gt, n_pred) = (rng.random_range(2..40), rng.random_range(2..45));
        let classes = if case % 4 == 1 { 2 } else { 1 };
        let steps = [2, 3, 6][case % 3];
        let gt_boxes = grid_boxes(&mut rng, n_gt, steps, scale);
        let pred_boxes = grid_boxes(&mut rng, n_pred, steps, scale);
        let gt_labels: Vec<u32> = (0..n_gt).map(|_| rng.random_range(0..classes)).collect();
        let pred_labels: Vec<u32> = (0..n_pred).map(|_| rng.random_range(0..classes)).collect();
        let density = rng.random_range(0.02..0.6);
        let mut gts = gt_triplets(&random_graph(&mut rng, n_gt, density));
        if case % 4 == 0 {
            // Any triplet list: repeated triplets, an object on itself.
            for _ in 0..rng.random_range(1..20) {
                let (a, b) = (rng.random_range(0..n_gt), rng.random_range(0..n_gt));
                gts.push(Triplet {
                    subject: a,
                    object: b,
                });
                let k = rng.random_range(0..gts.len());
                gts.push(gts[k]);
            }
        }
        large_groups += usize::from(gts.len() > 40 && classes == 1);
        let scores: Vec<f64> = (0..n_pred)
            .map(|_| rng.random_range(0..5) as f64 / 4.0)
            .collect();
        let cands = if case % 5 == 0 {
            // Any candidate list: repeated pairs, an object on itself.
            (0..rng.random_range(0..80))
                .map(|position| Candidate {
                    triplet: Triplet {
                        subject: rng.random_range(0..n_pred),
                        object: rng.random_range(0..n_pred),
                    },
                    score: 0.5,
                    position,
                })
                .collect()
        } else {
            let pg: Vec<Vec<f64>> = random_graph(&mut rng, n_pred, 0.4)
                .into_iter()
                .map(|r| r.into_iter().map(|v| 0.3 + 0.4 * v as f64).collect())
                .collect();
            let top_k = (case % 7 == 0).then(|| rng.random_range(1..30));
            rank_candidates(
                &pred_triplets(&pg, 0.5, Protocol::Clean),
                &scores,
                Protocol::Clean,
                top_k,
                case % 2 == 0,
            )
        };
        let pred = Side {
            boxes: &pred_boxes,
            labels: &pred_labels,
        };
        let gt = Side {
            boxes: &gt_boxes,
            labels: &gt_labels,
        };
        let matcher = RelationMatcher::new(pred, &gts, gt, Protocol::Clean);
        for mode in [MatchMode::Relationship, MatchMode::Phrase] {
            let want = naive_match_clean(&cands, pred, &gts, gt, mode);
            tps += want.iter().filter(|t| **t).count();
            assert_eq!(
                match_candidates(&cands, pred, &gts, gt, mode, Protocol::Clean),
                want,
                "case {case} {mode:?}"
            );
            // One matcher, several candidate lists (the evaluator's use).
            assert_eq!(
                matcher.match_candidates(&cands, mode),
                want,
                "case {case} {mode:?}"
            );
        }
    }
    assert!(
        tps > 2000 && large_groups > 100,
        "{tps} true positives, {large_groups} large groups: the cases are too easy to fail"
    );
}

#[test]
fn clean_matching_of_near_identical_boxes_equals_the_plain_loop() {
    // Twelve copies of one GT box with a few relations, predicted by twelve copies: each
    // candidate overlaps 144 GT pairs of which 3 are triplets (the matcher scans the
    // triplets); then a dense graph over the same boxes (it looks the pairs up).
    let b = [10.0, 10.0, 50.0, 40.0];
    let boxes = vec![b; 12];
    let labels = vec![0u32; 12];
    let sparse = vec![
        Triplet {
            subject: 3,
            object: 1,
        },
        Triplet {
            subject: 1,
            object: 3,
        },
        Triplet {
            subject: 7,
            object: 2,
        },
    ];
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let dense = gt_triplets(&random_graph(&mut rng, 12, 0.7));
    let pg: Vec<Vec<f64>> = (0..12)
        .map(|i| (0..12).map(|j| if i != j { 0.9 } else { 0.0 }).collect())
        .collect();
    let cands = rank_candidates(
        &pred_triplets(&pg, 0.5, Protocol::Clean),
        &[0.7; 12],
        Protocol::Clean,
        None,
        false,
    );
    let side = Side {
        boxes: &boxes,
        labels: &labels,
    };
    for gts in [sparse, dense] {
        for mode in [MatchMode::Relationship, MatchMode::Phrase] {
            let want = naive_match_clean(&cands, side, &gts, side, mode);
            assert!(want.iter().any(|t| *t));
            assert_eq!(
                match_candidates(&cands, side, &gts, side, mode, Protocol::Clean),
                want,
                "{mode:?}, {} GT triplets",
                gts.len()
            );
        }
    }
}

/// The AP_rel candidates of a record as the evaluator ranks them.
fn candidates(r: &ImageRecord, graph: &[Vec<f64>], cfg: &EvalConfig) -> Vec<Candidate> {
    rank_candidates(
        &pred_triplets(graph, cfg.edge_thresh, cfg.protocol),
        &r.pred.scores,
        cfg.protocol,
        cfg.rel_top_k,
        cfg.rank_by_edge_prob,
    )
}

/// The plain loop of the protocol.
fn naive(
    cands: &[Candidate],
    r: &ImageRecord,
    gts: &[Triplet],
    mode: MatchMode,
    protocol: Protocol,
) -> Vec<bool> {
    let pred = Side {
        boxes: &r.pred.boxes,
        labels: &r.pred.labels,
    };
    let gt = Side {
        boxes: &r.gt.boxes,
        labels: &r.gt.labels,
    };
    match protocol {
        Protocol::D3g => naive_match(cands, pred, gts, gt, mode),
        Protocol::Clean => naive_match_clean(cands, pred, gts, gt, mode),
    }
}

#[test]
fn thousand_objects_of_one_class_match_the_plain_loop() {
    // 1,000 GT objects piled in the bin (about 90 % of class 0) and 1,000 prediction
    // slots with a dense edge-probability matrix.
    // * dense: ~77,000 GT relations and ~390,000 clean candidates. The plain loop checks
    //   the first 1,000 clean candidates (matching is sequential, so a prefix is matched
    //   alone as within the whole list) and all 50 d3g ones;
    // * sparse GT (~270 relations) and ~250,000 candidates: the plain loop checks every
    //   candidate, and the evaluator's AP_rel, phrase AP and oracle AP_rel are those of
    //   its flags, to the bit.
    let dense = common::crowded_image(7, 1000, 0.6, 0.5);
    let sparse = common::crowded_image(8, 1000, 0.002, 0.3);
    for protocol in [Protocol::D3g, Protocol::Clean] {
        let cfg = EvalConfig::new(protocol);
        let r = &dense;
        let gts = gt_triplets(&r.gt.graph);
        assert!(gts.len() > 50_000, "{} GT relations", gts.len());
        let cands = candidates(r, &r.pred.graph, &cfg);
        let checked = cands.len().min(1000);
        for mode in [MatchMode::Relationship, MatchMode::Phrase] {
            let got = match_candidates(
                &cands,
                Side {
                    boxes: &r.pred.boxes,
                    labels: &r.pred.labels,
                },
                &gts,
                Side {
                    boxes: &r.gt.boxes,
                    labels: &r.gt.labels,
                },
                mode,
                protocol,
            );
            let want = naive(&cands[..checked], r, &gts, mode, protocol);
            assert!(
                want.iter().filter(|t| **t).count() > 10,
                "{protocol} {mode:?}"
            );
            assert_eq!(got[..checked], want[..], "dense, {protocol} {mode:?}");
        }

        let r = &sparse;
        let gts = gt_triplets(&r.gt.graph);
        let cands = candidates(r, &r.pred.graph, &cfg);
        if protocol == Protocol::Clean {
            assert!(cands.len() > 100_000, "{} candidates", cands.len());
        }
        let eps = match protocol {
            Protocol::D3g => 1e-12,
            Protocol::Clean => 0.0,
        };
        // A single image: the pooled order is the rank order.
        let ap = |flags: Vec<bool>| relation_ap(flags, gts.len(), eps).map(|a| a.0);
        let want_rel = ap(naive(&cands, r, &gts, MatchMode::Relationship, protocol));
        let want_phr = ap(naive(&cands, r, &gts, MatchMode::Phrase, protocol));
        let matches = match_detections(
            &r.gt.boxes,
            &r.gt.labels,
            &r.pred.boxes,
            &r.pred.labels,
            &r.pred.scores,
        );
        let oracle = candidates(r, &oracle_graph(&matches, &r.gt.graph), &cfg);
        let want_oracle = ap(naive(&oracle, r, &gts, MatchMode::Relationship, protocol));
        let mut ev = Evaluator::new(cfg);
        ev.add(r).unwrap();
        let report = ev.finish().unwrap().overall;
        let bits = |v: Option<f64>| v.map(f64::to_bits);
        assert!(want_rel.unwrap() > 0.0 && want_oracle.unwrap() > 0.0);
        assert_eq!(bits(report.ap_rel), bits(want_rel), "{protocol} AP_rel");
        assert_eq!(
            bits(report.phrase_ap),
            bits(want_phr),
            "{protocol} phrase AP"
        );
        assert_eq!(
            bits(report.oracle_ap_rel),
            bits(want_oracle),
            "{protocol} oracle AP_rel"
        );
    }
}
