//! The AP_rel matcher (`relation::match_candidates`, which visits only label-matching GT
//! unless degenerate boxes are present) against the matching loop of spec §3.4 written
//! plainly, on seeded random cases with and without tiny boxes.

use d3g_metrics::boxes::{iou_rel_d3g, to_f32, union_box, Box4};
use d3g_metrics::relation::{
    gt_triplets, match_candidates, pred_triplets, rank_candidates, Candidate, MatchMode, Side,
    Triplet,
};
use d3g_metrics::Protocol;
use rand::{Rng, SeedableRng};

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
