//! Relation quality independent of detection (`edge_*`, `direction_accuracy`,
//! `oracle_ap_rel` and their counts), checked against values computed by hand, under both
//! protocols.
//!
//! Most cases use three disjoint GT objects with labels 1, 2, 3 and the graph
//! `gt[0][1] = 1` (1 lies on 0) and `gt[1][2] = 1` (2 lies on 1): 6 ordered pairs, of
//! which (0,1) and (1,2) are GT edges, and 2 one-way pairs, {0,1} and {1,2}.

use crate::common;

use d3g_metrics::relation_quality::match_detections;
use d3g_metrics::{
    EvalConfig, Evaluator, GroundTruth, GroupReport, ImageRecord, Prediction, Protocol, Report,
};
use rand::Rng;

const BOTH: [Protocol; 2] = [Protocol::D3g, Protocol::Clean];

fn gt_box(k: usize) -> [f64; 4] {
    let x = 200.0 * k as f64;
    [x, 0.0, x + 100.0, 100.0]
}

/// A GT box shifted 2 px to the right: IoU 9800/10200 with it.
fn shifted(k: usize) -> [f64; 4] {
    let b = gt_box(k);
    [b[0] + 2.0, b[1], b[2] + 2.0, b[3]]
}

fn chain_gt(n: usize, edges: &[(usize, usize)]) -> GroundTruth {
    let mut graph = vec![vec![0u8; n]; n];
    for &(i, j) in edges {
        graph[i][j] = 1;
    }
    GroundTruth {
        boxes: (0..n).map(gt_box).collect(),
        labels: (1..=n as u32).collect(),
        graph,
    }
}

/// Three detections of the three GT objects, in slots `perm` (slot s sees GT `perm[s]`),
/// with `q[i][j]` the probability of the pair (GT i, GT j).
fn detections(gt: &GroundTruth, perm: &[usize], scores: &[f64], q: &[[f64; 3]; 3]) -> Prediction {
    Prediction {
        boxes: perm.iter().map(|&g| shifted(g)).collect(),
        labels: perm.iter().map(|&g| gt.labels[g]).collect(),
        scores: scores.to_vec(),
        graph: perm
            .iter()
            .map(|&a| perm.iter().map(|&b| q[a][b]).collect())
            .collect(),
    }
}

fn record(id: &str, subset: Option<&str>, gt: GroundTruth, pred: Prediction) -> ImageRecord {
    ImageRecord {
        image_id: id.into(),
        subset: subset.map(Into::into),
        gt,
        pred,
    }
}

fn evaluate(records: &[ImageRecord], cfg: &EvalConfig) -> Report {
    let mut ev = Evaluator::new(cfg.clone());
    for r in records {
        ev.add(r).unwrap();
    }
    ev.finish().unwrap()
}

fn overall(records: &[ImageRecord], protocol: Protocol) -> GroupReport {
    evaluate(records, &EvalConfig::new(protocol)).overall
}

#[track_caller]
fn close(got: Option<f64>, want: f64, what: &str) {
    let got = got.unwrap_or_else(|| panic!("{what} is None, expected {want}"));
    assert!((got - want).abs() < 1e-12, "{what}: {got} != {want}");
}

/// AP_rel of a ranking whose first `tp` candidates are all TP, out of `npos` GT relations:
/// recall tp/npos at precision 1 (`d3g` divides by npos + 1e−12, quirk Q6).
fn all_tp_ap(tp: usize, npos: usize, protocol: Protocol) -> f64 {
    match protocol {
        Protocol::D3g => tp as f64 / (npos as f64 + 1e-12),
        Protocol::Clean => tp as f64 / npos as f64,
    }
}

/// The main hand-computed case. Probabilities by GT pair:
///
/// | pair | GT edge | p   |
/// |------|---------|-----|
/// | 0,1  | yes     | 0.9 |
/// | 1,0  | no      | 0.3 |
/// | 1,2  | yes     | 0.4 |
/// | 2,1  | no      | 0.6 |
/// | 0,2  | no      | 0.7 |
/// | 2,0  | no      | 0.5 |
///
/// The detections sit in slots (GT 2, GT 0, GT 1), so slot and GT indices differ.
fn main_case() -> ImageRecord {
    let gt = chain_gt(3, &[(0, 1), (1, 2)]);
    let q = [[0.0, 0.9, 0.7], [0.3, 0.0, 0.4], [0.5, 0.6, 0.0]];
    let pred = detections(&gt, &[2, 0, 1], &[0.7, 0.9, 0.8], &q);
    record("main", None, gt, pred)
}

#[test]
fn hand_computed_case() {
    for protocol in BOTH {
        let g = overall(&[main_case()], protocol);
        assert_eq!(
            (
                g.matched_objects,
                g.matched_pairs,
                g.matched_edges,
                g.direction_pairs
            ),
            (3, 6, 2, 2)
        );
        // Ranked: 0.9 P, 0.7 N, 0.6 N, 0.5 N, 0.4 P, 0.3 N.
        // AP = (1/1 + 2/5) / 2 = 0.7.
        close(g.edge_ap, 0.7, "edge_ap");
        // AUC: 0.9 beats all 4 negatives, 0.4 beats only 0.3: (4 + 1) / (2·4) = 0.625.
        close(g.edge_auc, 0.625, "edge_auc");
        // Edges at p > 0.5: 0.9 (TP), 0.7 and 0.6 (FP); 0.5 is not > 0.5 and 0.4 is a FN.
        // P = 1/3, R = 1/2, F1 = 2·1 / (2·1 + 2 + 1) = 0.4.
        close(g.edge_precision, 1.0 / 3.0, "edge_precision");
        close(g.edge_recall, 0.5, "edge_recall");
        close(g.edge_f1, 0.4, "edge_f1");
        // {0,1}: 0.9 > 0.3 right; {1,2}: 0.4 < 0.6 wrong. 1/2.
        close(g.direction_accuracy, 0.5, "direction_accuracy");
        // Every object is detected, so the oracle finds both GT relations, first: AP 2/2.
        close(g.oracle_ap_rel, all_tp_ap(2, 2, protocol), "oracle_ap_rel");
    }
}

#[test]
fn the_edge_threshold_of_the_config_is_used() {
    let mut cfg = EvalConfig::new(Protocol::Clean);
    cfg.edge_thresh = 0.35;
    let g = evaluate(&[main_case()], &cfg).overall;
    // Edges at p > 0.35: 0.9, 0.4 (TP), 0.7, 0.6, 0.5 (FP). P = 2/5, R = 1, F1 = 4/7.
    close(g.edge_precision, 0.4, "edge_precision");
    close(g.edge_recall, 1.0, "edge_recall");
    close(g.edge_f1, 4.0 / 7.0, "edge_f1");
    // The ranking metrics do not depend on the threshold.
    close(g.edge_ap, 0.7, "edge_ap");
    close(g.edge_auc, 0.625, "edge_auc");
}

/// Ties: p(0,1) = p(1,0) = 0.8; p(1,2) = p(0,2) = p(2,0) = 0.3; p(2,1) = 0.1.
fn tie_case() -> ImageRecord {
    let gt = chain_gt(3, &[(0, 1), (1, 2)]);
    let q = [[0.0, 0.8, 0.3], [0.8, 0.0, 0.3], [0.3, 0.1, 0.0]];
    let pred = detections(&gt, &[0, 1, 2], &[0.9, 0.8, 0.7], &q);
    record("ties", None, gt, pred)
}

#[test]
fn tied_scores() {
    for protocol in BOTH {
        let g = overall(&[tie_case()], protocol);
        // Blocks: {0.8: P, N}, {0.3: P, N, N}, {0.1: N}. Each positive's precision is read
        // after its whole block: 1/2 and 2/5. AP = (1/2 + 2/5) / 2 = 0.45 (a positive
        // ranked first inside its block would give 1 instead of 1/2).
        close(g.edge_ap, 0.45, "edge_ap");
        // AUC: P 0.8 ties N 0.8 (½) and beats 0.3, 0.3, 0.1 (3); P 0.3 ties two 0.3 (½ + ½)
        // and beats 0.1 (1). (3.5 + 2) / 8 = 0.6875.
        close(g.edge_auc, 0.6875, "edge_auc");
        // p > 0.5: 0.8 P (TP), 0.8 N (FP); FN 0.3. P = R = F1 = 1/2.
        close(g.edge_precision, 0.5, "edge_precision");
        close(g.edge_recall, 0.5, "edge_recall");
        close(g.edge_f1, 0.5, "edge_f1");
        // {0,1}: 0.8 = 0.8, a tie, wrong; {1,2}: 0.3 > 0.1 right. 1/2.
        close(g.direction_accuracy, 0.5, "direction_accuracy");
    }
}

/// The main case with three predictions in front that must not match:
/// slot 0 duplicates GT 2 exactly (IoU 1) with score 0.6, below the 0.7 of the shifted
/// detection of GT 2 that takes it first; slot 1 has GT 0's exact box but label 9; slot 2
/// has GT 1's label and IoU exactly 0.5 with it (`[200,0,300,200]`: 10000 / 20000).
/// All three get edge probability 1 to and from every slot.
fn with_unmatched() -> ImageRecord {
    let mut r = main_case();
    r.image_id = "main+unmatched".into();
    let extra_boxes = [gt_box(2), gt_box(0), [200.0, 0.0, 300.0, 200.0]];
    let extra_labels = [3, 9, 2];
    let extra_scores = [0.6, 0.95, 0.99];
    let n = 3 + r.pred.boxes.len();
    let mut graph = vec![vec![1.0; n]; n];
    for (a, row) in r.pred.graph.iter().enumerate() {
        for (b, p) in row.iter().enumerate() {
            graph[3 + a][3 + b] = *p;
        }
    }
    r.pred = Prediction {
        boxes: extra_boxes.iter().chain(&r.pred.boxes).copied().collect(),
        labels: extra_labels.iter().chain(&r.pred.labels).copied().collect(),
        scores: extra_scores.iter().chain(&r.pred.scores).copied().collect(),
        graph,
    };
    r
}

#[test]
fn unmatched_predictions_add_no_pair() {
    let r = with_unmatched();
    let m = match_detections(
        &r.gt.boxes,
        &r.gt.labels,
        &r.pred.boxes,
        &r.pred.labels,
        &r.pred.scores,
    );
    assert_eq!(m, vec![None, None, None, Some(2), Some(0), Some(1)]);
    for protocol in BOTH {
        let want = overall(&[main_case()], protocol);
        let g = overall(std::slice::from_ref(&r), protocol);
        assert_eq!(
            (g.matched_objects, g.matched_pairs, g.matched_edges),
            (3, 6, 2)
        );
        for (got, want, what) in [
            (g.edge_ap, want.edge_ap, "edge_ap"),
            (g.edge_auc, want.edge_auc, "edge_auc"),
            (g.edge_precision, want.edge_precision, "edge_precision"),
            (g.edge_recall, want.edge_recall, "edge_recall"),
            (g.edge_f1, want.edge_f1, "edge_f1"),
            (g.direction_accuracy, want.direction_accuracy, "direction"),
            (g.oracle_ap_rel, want.oracle_ap_rel, "oracle_ap_rel"),
        ] {
            assert_eq!(got, want, "{what} ({protocol})");
        }
        // the extra slots do change AP_rel itself (their edges are predicted)
        assert_ne!(g.ap_rel, want.ap_rel, "{protocol}");
    }
    // Classless, the label-9 prediction matches GT 0 (score 0.95 comes before the shifted
    // detection, which then finds GT 0 taken and no other free box with IoU > 0.5).
    let mut cfg = EvalConfig::new(Protocol::Clean);
    cfg.classless = true;
    let g = evaluate(&[r], &cfg).overall;
    assert_eq!((g.matched_objects, g.matched_pairs), (3, 6));
    // GT 0 is now seen through slot 1, whose probabilities are all 1: (0,1) and (0,2)
    // score 1, (1,0) and (2,0) too. Ranked: {1: P(0,1), N(0,2), N(1,0), N(2,0)},
    // {0.6: N(2,1)}, {0.4: P(1,2)}: AP = (1/4 + 2/6) / 2 = 7/24.
    close(g.edge_ap, 7.0 / 24.0, "classless edge_ap");
}

#[test]
fn undefined_without_samples() {
    for protocol in BOTH {
        // No GT edge between two matched objects; one predicted edge (0.7, an FP).
        let gt = chain_gt(2, &[]);
        let pred = Prediction {
            boxes: vec![gt_box(0), gt_box(1)],
            labels: vec![1, 2],
            scores: vec![0.9, 0.8],
            graph: vec![vec![0.0, 0.7], vec![0.2, 0.0]],
        };
        let g = overall(&[record("none", None, gt.clone(), pred.clone())], protocol);
        assert_eq!(
            (g.matched_pairs, g.matched_edges, g.direction_pairs),
            (2, 0, 0)
        );
        assert_eq!((g.edge_ap, g.edge_auc, g.edge_recall), (None, None, None));
        assert_eq!((g.edge_precision, g.edge_f1), (Some(0.0), Some(0.0)));
        assert_eq!((g.direction_accuracy, g.oracle_ap_rel), (None, None));
        // ... and no predicted edge either: precision and F1 are 0/0 too.
        let mut quiet = pred;
        quiet.graph[0][1] = 0.5;
        let g = overall(&[record("quiet", None, gt, quiet)], protocol);
        assert_eq!((g.edge_precision, g.edge_f1), (None, None));

        // Both directions marked in GT: two positives, no negative, no one-way pair.
        let gt = chain_gt(2, &[(0, 1), (1, 0)]);
        let pred = Prediction {
            boxes: vec![gt_box(0), gt_box(1)],
            labels: vec![1, 2],
            scores: vec![0.9, 0.8],
            graph: vec![vec![0.0, 0.9], vec![0.6, 0.0]],
        };
        let g = overall(&[record("cycle", None, gt, pred)], protocol);
        assert_eq!(
            (g.matched_pairs, g.matched_edges, g.direction_pairs),
            (2, 2, 0)
        );
        assert_eq!((g.edge_ap, g.edge_auc), (Some(1.0), None));
        assert_eq!((g.edge_precision, g.edge_recall), (Some(1.0), Some(1.0)));
        assert_eq!(g.direction_accuracy, None);
        // the pair counts once in GT (§3.1) and once in the oracle graph
        close(g.oracle_ap_rel, all_tp_ap(1, 1, protocol), "oracle_ap_rel");

        // Nothing matched (every label wrong): no sample; the GT relations exist, so the
        // oracle has an AP_rel, 0.
        let mut r = main_case();
        r.pred.labels = vec![7, 7, 7];
        let g = overall(&[r], protocol);
        assert_eq!((g.matched_objects, g.matched_pairs), (0, 0));
        assert_eq!(
            (
                g.edge_ap,
                g.edge_auc,
                g.edge_precision,
                g.edge_recall,
                g.edge_f1
            ),
            (None, None, None, None, None)
        );
        assert_eq!(g.direction_accuracy, None);
        assert_eq!(g.oracle_ap_rel, Some(0.0));
    }
}

#[test]
fn oracle_is_the_ap_rel_of_a_perfect_relation_head() {
    // Four objects: 1 lies on 0, 2 lies on 1, 3 lies on 0. Three GT relations.
    let gt = chain_gt(4, &[(0, 1), (1, 2), (0, 3)]);
    let perfect = Prediction {
        boxes: gt.boxes.clone(),
        labels: gt.labels.clone(),
        scores: vec![0.9, 0.8, 0.7, 0.6],
        graph: vec![vec![0.0; 4]; 4],
    };
    for protocol in BOTH {
        // A perfect detector with a useless relation head: the oracle finds all three.
        let g = overall(&[record("a", None, gt.clone(), perfect.clone())], protocol);
        assert_eq!(g.ap_rel, Some(0.0));
        close(
            g.oracle_ap_rel,
            all_tp_ap(3, 3, protocol),
            "perfect detector",
        );
        // Object 2 missed (wrong label): (1 on 0) and (3 on 0) remain, (2 on 1) cannot be
        // found. Two TPs at precision 1 out of three: AP = 2/3.
        let mut missed = perfect.clone();
        missed.labels[2] = 9;
        let g = overall(&[record("b", None, gt.clone(), missed)], protocol);
        close(g.oracle_ap_rel, all_tp_ap(2, 3, protocol), "missed object");
        if protocol == Protocol::Clean {
            close(g.oracle_ap_rel, 2.0 / 3.0, "missed object");
        }
    }
}

#[test]
fn perfect_predictions_and_reversed_graphs() {
    for seed in 0..12 {
        let mut rng = common::rng(seed);
        let records: Vec<ImageRecord> = (0..4)
            .map(|k| {
                let n = rng.random_range(2..=15);
                let rel = rng.random_range(1..=20);
                let gt = common::grid_scene(&mut rng, n, 3, rel);
                let pred = common::perfect(&mut rng, &gt, false);
                record(&format!("{seed}/{k}"), None, gt, pred)
            })
            .collect();
        for protocol in BOTH {
            let g = overall(&records, protocol);
            let ctx = format!("seed {seed} {protocol}");
            // every object is found, every edge 0.99, every non-edge 0.01
            assert_eq!(
                g.matched_objects,
                records.iter().map(|r| r.gt.boxes.len() as u64).sum::<u64>()
            );
            assert_eq!(g.edge_ap, Some(1.0), "{ctx}");
            assert_eq!(g.edge_auc, Some(1.0), "{ctx}");
            assert_eq!((g.edge_precision, g.edge_recall), (Some(1.0), Some(1.0)));
            assert_eq!(g.direction_accuracy, Some(1.0), "{ctx}");
            // the perfect graph yields the same triplets as the oracle graph
            assert_eq!(g.oracle_ap_rel, g.ap_rel, "{ctx}");
            // reversing every predicted relation: every one-way pair is wrong
            let reversed: Vec<ImageRecord> = records
                .iter()
                .map(|r| ImageRecord {
                    pred: common::transposed(&r.pred),
                    ..r.clone()
                })
                .collect();
            let b = overall(&reversed, protocol);
            assert_eq!(b.direction_accuracy, Some(0.0), "{ctx}");
            assert_eq!(b.edge_recall, Some(0.0), "{ctx}");
            // the detections did not change, so neither does the oracle
            assert_eq!(b.oracle_ap_rel, g.oracle_ap_rel, "{ctx}");
        }
    }
}

#[test]
fn pairs_pool_over_images_and_subsets_are_scored_alone() {
    let mut a = main_case();
    a.subset = Some("easy".into());
    let mut b = tie_case();
    b.subset = Some("hard".into());
    for protocol in BOTH {
        let report = evaluate(&[a.clone(), b.clone()], &EvalConfig::new(protocol));
        for (name, alone) in [("easy", &a), ("hard", &b)] {
            let want = overall(std::slice::from_ref(alone), protocol);
            let g = report.group(name).unwrap();
            assert_eq!(
                (
                    g.edge_ap,
                    g.edge_auc,
                    g.edge_precision,
                    g.edge_recall,
                    g.edge_f1,
                    g.direction_accuracy,
                    g.oracle_ap_rel,
                    g.matched_pairs,
                    g.matched_edges,
                ),
                (
                    want.edge_ap,
                    want.edge_auc,
                    want.edge_precision,
                    want.edge_recall,
                    want.edge_f1,
                    want.direction_accuracy,
                    want.oracle_ap_rel,
                    want.matched_pairs,
                    want.matched_edges,
                ),
                "{name} {protocol}"
            );
        }
        let g = &report.overall;
        assert_eq!(
            (g.matched_pairs, g.matched_edges, g.direction_pairs),
            (12, 4, 4)
        );
        // Pooled positives 0.9, 0.8, 0.4, 0.3; negatives 0.8, 0.7, 0.6, 0.5, 0.3, 0.3, 0.3,
        // 0.1. Blocks: {0.9: P} 1/1, {0.8: P, N} 2/3, {0.7}, {0.6}, {0.5}, {0.4: P} 3/7,
        // {0.3: P, N, N, N} 4/11, {0.1}. AP = (1 + 2/3 + 3/7 + 4/11) / 4.
        close(
            g.edge_ap,
            (1.0 + 2.0 / 3.0 + 3.0 / 7.0 + 4.0 / 11.0) / 4.0,
            "pooled edge_ap",
        );
        // 0.9 beats 8; 0.8 ties 1, beats 7; 0.4 beats 4; 0.3 ties 3, beats 1:
        // (8 + 7.5 + 4 + 2.5) / 32 = 22/32.
        close(g.edge_auc, 22.0 / 32.0, "pooled edge_auc");
        // TP 0.9, 0.8; FP 0.7, 0.6, 0.8; FN 0.4, 0.3: P 2/5, R 2/4, F1 4/9.
        close(g.edge_precision, 0.4, "pooled edge_precision");
        close(g.edge_recall, 0.5, "pooled edge_recall");
        close(g.edge_f1, 4.0 / 9.0, "pooled edge_f1");
        close(g.direction_accuracy, 0.5, "pooled direction_accuracy");
        close(g.oracle_ap_rel, all_tp_ap(4, 4, protocol), "pooled oracle");
    }
}

#[test]
fn report_json_round_trip_and_older_reports_still_load() {
    let report = evaluate(
        &[main_case(), with_unmatched()],
        &EvalConfig::new(Protocol::Clean),
    );
    let json = serde_json::to_string(&report).unwrap();
    let back: Report = serde_json::from_str(&json).unwrap();
    assert_eq!(back, report);
    let value: serde_json::Value = serde_json::from_str(&json).unwrap();
    let o = &value["overall"];
    // both images hold the main case's six pairs, so the pooled values are the same
    close(o["edge_ap"].as_f64(), 0.7, "edge_ap");
    close(o["edge_auc"].as_f64(), 0.625, "edge_auc");
    close(o["oracle_ap_rel"].as_f64(), 1.0, "oracle_ap_rel");
    assert_eq!(o["matched_pairs"], 12);
    // The new fields come after the existing ones, in the documented order.
    let new_keys = [
        "edge_ap",
        "edge_auc",
        "edge_precision",
        "edge_recall",
        "edge_f1",
        "direction_accuracy",
        "oracle_ap_rel",
        "matched_objects",
        "matched_pairs",
        "matched_edges",
        "direction_pairs",
    ];
    let group_json = serde_json::to_string(&report.overall).unwrap();
    let at = |k: &str| group_json.find(&format!("\"{k}\":")).unwrap();
    let positions: Vec<usize> = std::iter::once("notes").chain(new_keys).map(at).collect();
    assert!(positions.windows(2).all(|w| w[0] < w[1]), "{group_json}");
    // A report written without these fields still deserialises (as undefined / 0).
    let mut old = value.clone();
    for k in new_keys {
        old["overall"].as_object_mut().unwrap().remove(k);
    }
    let old: Report = serde_json::from_value(old).unwrap();
    assert_eq!((old.overall.edge_ap, old.overall.matched_pairs), (None, 0));
    assert_eq!(old.overall.ap_rel, report.overall.ap_rel);
}

#[test]
fn table_has_a_relation_quality_section() {
    let mut a = main_case();
    a.subset = Some("easy".into());
    let report = evaluate(&[a], &EvalConfig::new(Protocol::D3g));
    let table = report.to_table();
    let row = |name: &str| -> Vec<String> {
        table
            .lines()
            .find(|l| l.starts_with(name))
            .unwrap_or_else(|| panic!("no {name} row in\n{table}"))
            .split_whitespace()
            .map(str::to_string)
            .collect()
    };
    assert_eq!(row("relations")[1..], ["easy", "overall"]);
    assert_eq!(row("edge AP")[2..], ["70.00", "70.00"]);
    assert_eq!(row("edge AUC")[2..], ["62.50", "62.50"]);
    assert_eq!(row("edge P")[2..], ["33.33", "33.33"]);
    assert_eq!(row("direction")[1..], ["50.00", "50.00"]);
    assert_eq!(row("matched pairs")[2..], ["6", "6"]);
    // the main table still has exactly one overall row
    assert_eq!(
        table.lines().filter(|l| l.starts_with("overall")).count(),
        1
    );
    // an undefined value is a dash
    let mut r = main_case();
    r.pred.labels = vec![7, 7, 7];
    let table = evaluate(&[r], &EvalConfig::new(Protocol::D3g)).to_table();
    let line = table.lines().find(|l| l.starts_with("edge AUC")).unwrap();
    assert!(line.ends_with(" -"), "{line}");
}
