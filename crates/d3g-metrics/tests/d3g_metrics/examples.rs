//! Every worked example of the metrics specification (§7.1–7.5, 7.7), whose values come
//! from running the released D3G evaluation, reproduced to the printed digits; and what
//! the clean protocol gives on the same cases.
//!
//! §7.6 (aggregate sets) needs the authors' `make_cases.py`, which we do not have.

use std::path::PathBuf;

use d3g_metrics::{evaluate_jsonl, EvalConfig, Evaluator, GroupReport, ImageRecord, Protocol};

fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../fixtures/metrics")
        .join(name)
}

fn run(name: &str, cfg: &EvalConfig) -> GroupReport {
    evaluate_jsonl(&fixture(name), cfg).unwrap().overall
}

fn d3g(name: &str) -> GroupReport {
    run(name, &EvalConfig::new(Protocol::D3g))
}

fn clean(name: &str) -> GroupReport {
    run(name, &EvalConfig::new(Protocol::Clean))
}

/// `value` rounded to as many decimals as `printed` has equals `printed`.
#[track_caller]
fn digits(value: Option<f64>, printed: &str) {
    let value = value.expect("metric is defined");
    let decimals = printed.split('.').nth(1).map_or(0, str::len);
    assert_eq!(format!("{value:.decimals$}"), printed, "value {value}");
}

#[test]
fn ex1_every_metric() {
    let g = d3g("ex1.jsonl");
    digits(g.map, "0.85");
    digits(g.map_50, "1.0");
    digits(g.map_75, "0.8333");
    digits(g.ap_rel, "0.8333");
    digits(g.phrase_ap, "0.8333");
    digits(g.recall_at_k, "1.0");
    digits(g.or, "0.6667");
    digits(g.op, "0.6667");
    digits(g.ia, "0");
    // class 3 mean over the ten thresholds is 0.55
    let c3 = g.per_class.iter().find(|c| c.label == 3).unwrap();
    digits(c3.map, "0.55");
    // the PR points (0.5, 1), (0.5, 0.5), (1, 0.667), (1, 0.5)
    let pts: Vec<String> = g
        .ap_rel_curve
        .iter()
        .map(|p| format!("({:.1}, {:.3})", p.recall, p.precision))
        .collect();
    assert_eq!(
        pts,
        [
            "(0.5, 1.000)",
            "(0.5, 0.500)",
            "(1.0, 0.667)",
            "(1.0, 0.500)"
        ]
    );
    let want = 0.4 * g.ap_rel.unwrap() + 0.4 * g.phrase_ap.unwrap() + 0.2 * g.recall_at_k.unwrap();
    assert_eq!(g.score, Some(want));
    digits(g.score, "0.8667");
}

#[test]
fn ex2_top50_truncation() {
    for name in ["ex2_distinct.jsonl", "ex2_ties.jsonl"] {
        let g = d3g(name);
        assert_eq!(g.gt_relations, 66);
        digits(g.ap_rel, "0.7576");
        assert!((g.ap_rel.unwrap() - 50.0 / 66.0).abs() < 1e-12);
        digits(g.recall_at_k, "0.3788");
        assert_eq!(
            (g.or, g.op, g.ia, g.map),
            (Some(1.0), Some(1.0), Some(1.0), Some(1.0))
        );
    }
    // clean: no duplication, no cut; R@50 counts 50 relations
    let g = clean("ex2_distinct.jsonl");
    assert_eq!(g.ap_rel, Some(1.0));
    assert_eq!(g.recall_at_k, Some(50.0 / 66.0));
}

#[test]
fn ex3_slot_order_matching_and_threshold() {
    let g = d3g("ex3.jsonl");
    digits(g.or, "0.667");
    digits(g.op, "0.333");
    digits(g.ia, "0");
    digits(g.ap_rel, "1.0");
    digits(g.map, "1.0");
    let mut cfg = EvalConfig::new(Protocol::D3g);
    cfg.score_thresh = 0.6;
    let g = run("ex3.jsonl", &cfg);
    assert_eq!((g.or, g.op, g.ia), (Some(1.0), Some(1.0), Some(1.0)));
    let g = d3g("ex3_reordered.jsonl");
    assert_eq!((g.or, g.op, g.ia), (Some(1.0), Some(0.5), Some(0.0)));
    digits(g.ap_rel, "1.0");
    digits(g.map, "1.0");
    // clean matches in score order: the duplicate no longer steals A
    let g = clean("ex3.jsonl");
    assert_eq!((g.or, g.op, g.ia), (Some(1.0), Some(0.5), Some(0.0)));
}

#[test]
fn tiny_boxes_iou_prime_degeneracy() {
    let g = d3g("tiny2.jsonl");
    digits(g.ap_rel, "0.0");
    digits(g.phrase_ap, "1.0");
    assert_eq!(
        (g.or, g.op, g.ia, g.map),
        (Some(1.0), Some(1.0), Some(1.0), Some(1.0))
    );
    digits(d3g("tiny3.jsonl").ap_rel, "1.0");
    // clean: standard IoU, no degeneracy
    assert_eq!(clean("tiny2.jsonl").ap_rel, Some(1.0));
}

#[test]
fn both_directions_predicted() {
    let a = d3g("bidir_a.jsonl");
    assert_eq!((a.ap_rel, a.or), (Some(0.0), Some(0.0)));
    let b = d3g("bidir_b.jsonl");
    digits(b.ap_rel, "1.0");
    assert_eq!(b.or, Some(1.0));
}

#[test]
fn float32_coco_thresholds() {
    digits(d3g("coco_iou060.jsonl").map, "0.2");
    // pycocotools' float64 thresholds (clean) would pass 0.60 too
    digits(clean("coco_iou060.jsonl").map, "0.3");
    let line = std::fs::read_to_string(fixture("coco_iou060.jsonl")).unwrap();
    let base: ImageRecord = serde_json::from_str(&line).unwrap();
    for (h, want) in [(55.0, "0.1"), (80.0, "0.6")] {
        let mut r = base.clone();
        r.pred.boxes[0][3] = h;
        let mut ev = Evaluator::new(EvalConfig::new(Protocol::D3g));
        ev.add(&r).unwrap();
        digits(ev.finish().unwrap().overall.map, want);
    }
}

#[test]
fn hard_coded_thresholds_equal_the_json() {
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(fixture("coco_thresholds.json")).unwrap())
            .unwrap();
    let list = |k: &str| -> Vec<f64> {
        v[k].as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap())
            .collect()
    };
    assert_eq!(
        list("iou_thresholds"),
        d3g_metrics::coco::TORCHMETRICS_IOU_THRESHOLDS
    );
    assert_eq!(
        list("rec_thresholds"),
        d3g_metrics::coco::TORCHMETRICS_REC_THRESHOLDS
    );
}
