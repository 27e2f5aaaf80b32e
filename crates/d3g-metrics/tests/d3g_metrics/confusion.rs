//! Class confusion of localised objects (`GroupReport::confusion`), checked against counts
//! computed by hand, per subset and pooled; its table section; and its JSON round trip.
//!
//! The main case has two images whose GT boxes are 100 × 100 squares 200 px apart
//! (`gt_box(k)`), so a box matches only the GT object it was drawn on.
//!
//! Image "a" (subset easy), GT labels [1, 2, 3]:
//! * slot 0, label 1, score 0.9, on GT 0: matched, correct (1 as 1);
//! * slot 1, label 3, score 0.8, on GT 1: matched, mislabelled (2 as 3);
//! * slot 2, label 1, score 0.7, exactly on GT 0: a duplicate (IoU 1 beats slot 0's 0.96,
//!   but slot 0 scores higher and took GT 0), unmatched;
//! * slot 3, label 3, score 0.4, on GT 2: below `score_thresh` (0.5), so GT 2 is missed.
//!
//! Image "b" (subset hard), GT labels [2, 4, 2]:
//! * slot 0, label 2, score 0.95, on GT 0: 2 as 2;
//! * slot 1, label 5, score 0.6, on GT 1: 4 as 5;
//! * slot 2, label 6, score 0.9, on no GT object: a false positive (label 6 is seen);
//! * slot 3, label 3, score 0.55, on GT 2: 2 as 3.
//!
//! Pooled: labels [1, 2, 3, 4, 5, 6]; matched 5, correct 2 (accuracy 0.4); missed one
//! object of label 3; confusions (2, 3) × 2, (4, 5) × 1.

use d3g_metrics::{
    ClassConfusion, EvalConfig, Evaluator, GroundTruth, ImageRecord, Prediction, Protocol, Report,
};

fn gt_box(k: usize) -> [f64; 4] {
    let x = 200.0 * k as f64;
    [x, 0.0, x + 100.0, 100.0]
}

/// A GT box shifted 2 px to the right: IoU 9800/10200 with it.
fn shifted(k: usize) -> [f64; 4] {
    let b = gt_box(k);
    [b[0] + 2.0, b[1], b[2] + 2.0, b[3]]
}

/// An image with GT objects `gt_labels` at `gt_box(0..)` and predictions
/// `(box, label, score)`; empty graphs.
fn image(
    id: &str,
    subset: Option<&str>,
    gt_labels: &[u32],
    preds: &[([f64; 4], u32, f64)],
) -> ImageRecord {
    let (n, m) = (gt_labels.len(), preds.len());
    ImageRecord {
        image_id: id.into(),
        subset: subset.map(Into::into),
        gt: GroundTruth {
            boxes: (0..n).map(gt_box).collect(),
            labels: gt_labels.to_vec(),
            graph: vec![vec![0; n]; n],
        },
        pred: Prediction {
            boxes: preds.iter().map(|p| p.0).collect(),
            labels: preds.iter().map(|p| p.1).collect(),
            scores: preds.iter().map(|p| p.2).collect(),
            graph: vec![vec![0.0; m]; m],
        },
    }
}

fn main_case() -> Vec<ImageRecord> {
    vec![
        image(
            "a",
            Some("easy"),
            &[1, 2, 3],
            &[
                (shifted(0), 1, 0.9),
                (shifted(1), 3, 0.8),
                (gt_box(0), 1, 0.7),
                (shifted(2), 3, 0.4),
            ],
        ),
        image(
            "b",
            Some("hard"),
            &[2, 4, 2],
            &[
                (gt_box(0), 2, 0.95),
                (shifted(1), 5, 0.6),
                (gt_box(3), 6, 0.9),
                (shifted(2), 3, 0.55),
            ],
        ),
    ]
}

fn evaluate(records: &[ImageRecord], cfg: &EvalConfig) -> Report {
    let mut ev = Evaluator::new(cfg.clone());
    for r in records {
        ev.add(r).unwrap();
    }
    ev.finish().unwrap()
}

#[test]
fn counts_by_hand_per_subset_and_pooled() {
    for protocol in [Protocol::D3g, Protocol::Clean] {
        let report = evaluate(&main_case(), &EvalConfig::new(protocol));

        let c = &report.overall.confusion;
        assert_eq!(c.labels, [1, 2, 3, 4, 5, 6]);
        assert_eq!(
            c.counts,
            [
                [1, 0, 0, 0, 0, 0],
                [0, 1, 2, 0, 0, 0],
                [0, 0, 0, 0, 0, 0],
                [0, 0, 0, 0, 1, 0],
                [0, 0, 0, 0, 0, 0],
                [0, 0, 0, 0, 0, 0],
            ]
        );
        assert_eq!(c.missed, [0, 0, 1, 0, 0, 0]);
        assert_eq!((c.matched, c.correct, c.missed_total()), (5, 2, 1));
        assert_eq!(c.accuracy, Some(0.4));
        assert_eq!(c.top_confusions(5), [(2, 3, 2), (4, 5, 1)]);
        assert_eq!(c.top_confusions(1), [(2, 3, 2)]);
        assert!(c.top_confusions(0).is_empty());
        // every GT object is either matched or missed
        assert_eq!(c.matched + c.missed_total(), report.overall.gt_objects);

        // image a alone: label 3 is a GT label and a predicted one (slot 1)
        let easy = &report.group("easy").unwrap().confusion;
        assert_eq!(easy.labels, [1, 2, 3]);
        assert_eq!(easy.counts, [[1, 0, 0], [0, 0, 1], [0, 0, 0]]);
        assert_eq!(easy.missed, [0, 0, 1]);
        assert_eq!(
            (easy.matched, easy.correct, easy.accuracy),
            (2, 1, Some(0.5))
        );
        assert_eq!(easy.top_confusions(5), [(2, 3, 1)]);

        // image b alone: the false positive's label 6 is a column of zeros
        let hard = &report.group("hard").unwrap().confusion;
        assert_eq!(hard.labels, [2, 3, 4, 5, 6]);
        assert_eq!(
            hard.counts,
            [
                [1, 1, 0, 0, 0],
                [0, 0, 0, 0, 0],
                [0, 0, 0, 1, 0],
                [0, 0, 0, 0, 0],
                [0, 0, 0, 0, 0],
            ]
        );
        assert_eq!(hard.missed, [0; 5]);
        assert_eq!(hard.accuracy, Some(1.0 / 3.0));
        // tied counts: GT label ascending
        assert_eq!(hard.top_confusions(5), [(2, 3, 1), (4, 5, 1)]);
    }
}

#[test]
fn the_config_score_threshold_selects_the_predictions() {
    // At 0.3, slot 3 of image a (0.4) takes part and finds GT 2: 3 as 3, nothing missed.
    let mut cfg = EvalConfig::new(Protocol::D3g);
    cfg.score_thresh = 0.3;
    let c = evaluate(&main_case(), &cfg).overall.confusion;
    assert_eq!((c.matched, c.correct, c.missed_total()), (6, 3, 0));
    assert_eq!(c.accuracy, Some(0.5));
    // At 0.6 (strict), slot 1 of image b (0.6) and slot 3 (0.55) drop out: 4 and one 2
    // are missed, and label 5 is no longer seen.
    cfg.score_thresh = 0.6;
    let c = evaluate(&main_case(), &cfg).overall.confusion;
    assert_eq!(c.labels, [1, 2, 3, 4, 6]);
    assert_eq!((c.matched, c.correct), (3, 2));
    assert_eq!(c.missed, [0, 1, 1, 1, 0]);
    assert_eq!(c.top_confusions(5), [(2, 3, 1)]);
}

#[test]
fn classless_has_one_cell() {
    let mut cfg = EvalConfig::new(Protocol::Clean);
    cfg.classless = true;
    let c = evaluate(&main_case(), &cfg).overall.confusion;
    assert_eq!(c.labels, [0]);
    assert_eq!(c.counts, [[5]]);
    assert_eq!(c.missed, [1]);
    assert_eq!((c.correct, c.accuracy), (5, Some(1.0)));
    assert!(c.top_confusions(5).is_empty());
}

#[test]
fn nothing_matched_gives_no_accuracy() {
    let r = image("a", None, &[1, 2], &[(gt_box(5), 1, 0.9)]);
    let report = evaluate(&[r], &EvalConfig::new(Protocol::D3g));
    let c = &report.overall.confusion;
    assert_eq!(
        (c.matched, c.missed.clone(), c.accuracy),
        (0, vec![1, 1], None)
    );
    let table = report.to_table();
    assert!(
        table.contains(
            "  overall: label accuracy of localised objects: - (matched 0, missed 2)\n    \
             top confusions (GT label as predicted label: count): none\n"
        ),
        "{table}"
    );
}

#[test]
fn ties_in_top_confusions_go_by_labels() {
    let c = ClassConfusion {
        labels: vec![1, 2, 3],
        counts: vec![vec![4, 2, 2], vec![2, 0, 3], vec![2, 0, 1]],
        missed: vec![0; 3],
        matched: 16,
        correct: 5,
        accuracy: Some(5.0 / 16.0),
        recall_by_size: Vec::new(),
    };
    assert_eq!(
        c.top_confusions(10),
        [(2, 3, 3), (1, 2, 2), (1, 3, 2), (2, 1, 2), (3, 1, 2)]
    );
    assert_eq!(c.top_confusions(2), [(2, 3, 3), (1, 2, 2)]);
}

#[test]
fn table_has_a_confusion_section() {
    let report = evaluate(&main_case(), &EvalConfig::new(Protocol::D3g));
    let table = report.to_table();
    let want = [
        "class confusion: predictions with score > 0.5 matched to GT objects by IoU > 0.5 \
         alone (labels ignored, one-to-one by score)",
        "  easy: label accuracy of localised objects: 50.00 % (matched 2, missed 1)",
        "    top confusions (GT label as predicted label: count): 2 as 3: 1",
        "    found (any label) by GT size, sqrt(w*h) in px: >=48: 67 % of 3",
        "  hard: label accuracy of localised objects: 33.33 % (matched 3, missed 0)",
        "    top confusions (GT label as predicted label: count): 2 as 3: 1, 4 as 5: 1",
        "    found (any label) by GT size, sqrt(w*h) in px: >=48: 100 % of 3",
        "  overall: label accuracy of localised objects: 40.00 % (matched 5, missed 1)",
        "    top confusions (GT label as predicted label: count): 2 as 3: 2, 4 as 5: 1",
        "    found (any label) by GT size, sqrt(w*h) in px: >=48: 83 % of 6",
        "",
    ]
    .join("\n");
    let want = want.as_str();
    assert!(table.contains(want), "{table}");
    // after the relation-quality table, before the notes
    let at = table.find(want).unwrap();
    assert!(table.find("oracle AP_rel:").unwrap() < at, "{table}");
    assert!(table.find("note (").unwrap() > at, "{table}");
    // the main table still has the only line starting with "overall"
    assert_eq!(
        table.lines().filter(|l| l.starts_with("overall")).count(),
        1
    );
}

#[test]
fn report_json_round_trip_and_older_reports_still_load() {
    let report = evaluate(&main_case(), &EvalConfig::new(Protocol::Clean));
    let json = serde_json::to_string_pretty(&report).unwrap();
    let back: Report = serde_json::from_str(&json).unwrap();
    assert_eq!(back, report);
    let value: serde_json::Value = serde_json::from_str(&json).unwrap();
    let c = &value["overall"]["confusion"];
    assert_eq!(c["labels"], serde_json::json!([1, 2, 3, 4, 5, 6]));
    assert_eq!(c["counts"][1], serde_json::json!([0, 1, 2, 0, 0, 0]));
    assert_eq!(c["missed"][2], 1);
    assert_eq!(
        (c["matched"].as_u64(), c["correct"].as_u64()),
        (Some(5), Some(2))
    );
    assert_eq!(c["accuracy"].as_f64(), Some(0.4));
    // the last key of a group
    let group_json = serde_json::to_string(&report.overall).unwrap();
    assert!(
        group_json.find("\"direction_pairs\":").unwrap()
            < group_json.find("\"confusion\":").unwrap()
    );

    // A report written without the field still loads, with an empty confusion.
    let mut old = value.clone();
    old["overall"].as_object_mut().unwrap().remove("confusion");
    for g in old["subsets"].as_array_mut().unwrap() {
        g.as_object_mut().unwrap().remove("confusion");
    }
    assert!(!serde_json::to_string(&old).unwrap().contains("confusion"));
    let old: Report = serde_json::from_value(old).unwrap();
    assert_eq!(old.overall.confusion, ClassConfusion::default());
    assert_eq!(old.overall.confusion.accuracy, None);
    assert_eq!(old.subsets[1].confusion, ClassConfusion::default());
    assert_eq!(old.overall.map, report.overall.map);
    assert_eq!(old.overall.ap_rel, report.overall.ap_rel);
    // and its table prints the section with nothing in it
    assert!(old
        .to_table()
        .contains("  overall: label accuracy of localised objects: - (matched 0, missed 0)"));
}
