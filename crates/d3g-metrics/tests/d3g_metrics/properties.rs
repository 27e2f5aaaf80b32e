//! Seeded property tests: a perfect prediction scores 1 on every metric (where the
//! reference also does: ≤ 25 relations per image, so the top-50-entry cut of R@50 keeps
//! them all); transposing the predicted graph drops AP_rel; transposing both GT and
//! prediction changes nothing; subsets are scored as if evaluated alone.

use crate::common;

use d3g_metrics::{EvalConfig, Evaluator, GroupReport, ImageRecord, Protocol, Report};
use rand::Rng;

fn evaluate(records: &[ImageRecord], cfg: &EvalConfig) -> Report {
    let mut ev = Evaluator::new(cfg.clone());
    for r in records {
        ev.add(r).unwrap();
    }
    ev.finish().unwrap()
}

/// Grid scenes (disjoint boxes) with 2–20 objects and 1–25 relations, perfectly predicted.
fn perfect_set(seed: u64) -> Vec<ImageRecord> {
    let mut rng = common::rng(seed);
    let images = rng.random_range(1..6);
    (0..images)
        .map(|k| {
            let n = rng.random_range(2..=20);
            let rel = rng.random_range(1..=25);
            let gt = common::grid_scene(&mut rng, n, 3, rel);
            let tied = rng.random_bool(0.3);
            let pred = common::perfect(&mut rng, &gt, tied);
            ImageRecord {
                image_id: format!("{seed}/{k}"),
                subset: None,
                gt,
                pred,
            }
        })
        .collect()
}

#[track_caller]
fn one(v: Option<f64>, what: &str) {
    let v = v.unwrap_or_else(|| panic!("{what} undefined"));
    // sums of 11 × p/11 may land one ulp above 1, as in voc_eval.py
    assert!((v - 1.0).abs() < 1e-9, "{what} = {v}");
}

#[test]
fn perfect_prediction_scores_one_everywhere() {
    for seed in 0..30 {
        let records = perfect_set(seed);
        for protocol in [Protocol::D3g, Protocol::Clean] {
            for classless in [false, true] {
                let mut cfg = EvalConfig::new(protocol);
                cfg.classless = classless;
                let g = evaluate(&records, &cfg).overall;
                let ctx = format!("seed {seed} {protocol} classless {classless}");
                for (v, name) in [
                    (g.map, "mAP"),
                    (g.map_50, "mAP50"),
                    (g.map_75, "mAP75"),
                    (g.voc07_map_50, "VOC07"),
                    (g.voc_map_50, "VOC"),
                    (g.ap_rel, "AP_rel"),
                    (g.phrase_ap, "phrase AP"),
                    (g.recall_at_k, "R@50"),
                    (g.score, "score"),
                ] {
                    one(v, &format!("{name} ({ctx})"));
                }
                assert_eq!(
                    (g.or, g.op, g.ia),
                    (Some(1.0), Some(1.0), Some(1.0)),
                    "{ctx}"
                );
            }
        }
    }
}

#[test]
fn transposing_the_predicted_graph_drops_ap_rel() {
    for seed in 100..120 {
        let records = perfect_set(seed);
        let flipped: Vec<ImageRecord> = records
            .iter()
            .map(|r| ImageRecord {
                pred: common::transposed(&r.pred),
                ..r.clone()
            })
            .collect();
        for protocol in [Protocol::D3g, Protocol::Clean] {
            let cfg = EvalConfig::new(protocol);
            let good = evaluate(&records, &cfg).overall;
            let bad = evaluate(&flipped, &cfg).overall;
            // boxes are disjoint, so no reversed triplet can match
            assert_eq!(bad.ap_rel, Some(0.0), "seed {seed} {protocol}");
            assert_eq!(bad.recall_at_k, Some(0.0));
            assert!(good.ap_rel.unwrap() > 0.999);
            assert!(bad.or.unwrap() < 1.0 && bad.ia.unwrap() < 1.0);
            // detection is untouched
            assert_eq!(bad.map, good.map);
        }
    }
}

/// Removes predictions made in both directions (the one case where direction matters).
fn one_way(mut r: ImageRecord) -> ImageRecord {
    let n = r.pred.boxes.len();
    for i in 0..n {
        for j in i + 1..n {
            if r.pred.graph[i][j] > 0.5 && r.pred.graph[j][i] > 0.5 {
                r.pred.graph[j][i] = 0.4;
            }
        }
    }
    r
}

fn same_metrics(a: &GroupReport, b: &GroupReport, ctx: &str) {
    assert_eq!(a.map, b.map, "{ctx}");
    assert_eq!(a.voc07_map_50, b.voc07_map_50, "{ctx}");
    assert_eq!(a.ap_rel, b.ap_rel, "{ctx}");
    assert_eq!(a.phrase_ap, b.phrase_ap, "{ctx}");
    assert_eq!(a.recall_at_k, b.recall_at_k, "{ctx}");
    assert_eq!((a.or, a.op, a.ia), (b.or, b.op, b.ia), "{ctx}");
    assert_eq!(a.per_class, b.per_class, "{ctx}");
    assert_eq!(a.ap_rel_curve, b.ap_rel_curve, "{ctx}");
}

#[test]
fn transposing_gt_and_prediction_changes_nothing() {
    for seed in 0..4 {
        let records: Vec<ImageRecord> = common::dataset(seed, 12, 12, 30, 4)
            .into_iter()
            .map(one_way)
            .collect();
        let flipped: Vec<ImageRecord> = records
            .iter()
            .map(|r| {
                let n = r.gt.boxes.len();
                let mut t = r.clone();
                t.gt.graph = (0..n)
                    .map(|i| (0..n).map(|j| r.gt.graph[j][i]).collect())
                    .collect();
                t.pred = common::transposed(&r.pred);
                t
            })
            .collect();
        for protocol in [Protocol::D3g, Protocol::Clean] {
            let cfg = EvalConfig::new(protocol);
            let a = evaluate(&records, &cfg).overall;
            let b = evaluate(&flipped, &cfg).overall;
            assert!(a.gt_relations > 0);
            same_metrics(&a, &b, &format!("seed {seed} {protocol}"));
        }
    }
}

#[test]
fn each_subset_is_scored_as_if_alone() {
    let records = common::dataset(7, 30, 14, 40, 5);
    for protocol in [Protocol::D3g, Protocol::Clean] {
        let cfg = EvalConfig::new(protocol);
        let report = evaluate(&records, &cfg);
        assert_eq!(report.subsets.len(), 3);
        assert_eq!(report.overall.images, 30);
        for g in &report.subsets {
            let alone: Vec<ImageRecord> = records
                .iter()
                .filter(|r| r.subset.as_deref() == Some(&g.name))
                .cloned()
                .collect();
            let solo = evaluate(&alone, &cfg).group(&g.name).unwrap().clone();
            same_metrics(g, &solo, &format!("{protocol} {}", g.name));
        }
        // the overall group ignores subsets
        let plain: Vec<ImageRecord> = records
            .iter()
            .map(|r| ImageRecord {
                subset: None,
                ..r.clone()
            })
            .collect();
        let solo = evaluate(&plain, &cfg);
        assert!(solo.subsets.is_empty());
        same_metrics(
            &report.overall,
            &solo.overall,
            &format!("{protocol} overall"),
        );
    }
}

#[test]
fn edge_probability_ranking_is_a_clean_option() {
    // two relations, the more confident edge on the worse-scoring pair
    let records = common::dataset(3, 10, 10, 20, 3);
    let mut cfg = EvalConfig::new(Protocol::Clean);
    let base = evaluate(&records, &cfg).overall;
    cfg.rank_by_edge_prob = true;
    let by_p = evaluate(&records, &cfg).overall;
    assert_ne!(base.ap_rel, by_p.ap_rel);
    assert_eq!(base.map, by_p.map);
    assert_eq!(base.or, by_p.or);
}
