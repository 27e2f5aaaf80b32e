//! Property tests of the JSON Lines reader: arbitrary bytes and mutated fixture files give
//! a report or an error, never a panic; valid records survive serialize → parse unchanged
//! and a file of them is scored.
//!
//! The same reader runs under libFuzzer in `fuzz/` (docs/fuzzing.md).

use d3g_testkit::{edit_favouring, mutate, JSON_BYTES};
use std::path::Path;

use d3g_metrics::{evaluate_reader, EvalConfig, GroundTruth, ImageRecord, Prediction, Protocol};
use proptest::prelude::*;

fn fixture(rel: &str) -> Vec<u8> {
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../fixtures/metrics")
        .join(rel);
    std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

const FIXTURES: [&str; 5] = [
    "ex1.jsonl",
    "ex3.jsonl",
    "tiny2.jsonl",
    "bidir_a.jsonl",
    "coco_iou060.jsonl",
];

/// Runs the reader under both protocols; `Ok` or `Err` are both fine.
fn evaluate_both(bytes: &[u8]) -> Vec<bool> {
    [Protocol::D3g, Protocol::Clean]
        .into_iter()
        .map(|p| evaluate_reader(bytes, Path::new("fuzz.jsonl"), &EvalConfig::new(p)).is_ok())
        .collect()
}

/// A finite coordinate that keeps a few decimals (and sometimes an exact integer).
fn coordinate() -> impl Strategy<Value = f64> {
    prop_oneof![(0u32..500).prop_map(f64::from), -1e3f64..1e4,]
}

fn boxes(n: usize) -> impl Strategy<Value = Vec<[f64; 4]>> {
    proptest::collection::vec(
        (coordinate(), coordinate(), 0.0f64..300.0, 0.0f64..300.0)
            .prop_map(|(x, y, w, h)| [x, y, x + w, y + h]),
        n,
    )
}

fn probability() -> impl Strategy<Value = f64> {
    prop_oneof![Just(0.0), Just(1.0), 0.0f64..=1.0]
}

/// A record that passes `ImageRecord::validate`.
fn valid_record() -> impl Strategy<Value = ImageRecord> {
    (0usize..6, 0usize..8).prop_flat_map(|(n_gt, n_pred)| {
        (
            "[a-z0-9_]{1,8}",
            proptest::option::of(prop_oneof![Just("easy"), Just("medium"), Just("hard")]),
            boxes(n_gt),
            proptest::collection::vec(0u32..5, n_gt),
            proptest::collection::vec(proptest::collection::vec(0u8..=1, n_gt), n_gt),
            boxes(n_pred),
            proptest::collection::vec(0u32..5, n_pred),
            proptest::collection::vec(probability(), n_pred),
            proptest::collection::vec(proptest::collection::vec(probability(), n_pred), n_pred),
        )
            .prop_map(
                |(
                    image_id,
                    subset,
                    gt_boxes,
                    gt_labels,
                    gt_graph,
                    boxes,
                    labels,
                    scores,
                    graph,
                )| {
                    ImageRecord {
                        image_id,
                        subset: subset.map(String::from),
                        gt: GroundTruth {
                            boxes: gt_boxes,
                            labels: gt_labels,
                            graph: gt_graph,
                        },
                        pred: Prediction {
                            boxes,
                            labels,
                            scores,
                            graph,
                        },
                    }
                },
            )
    })
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(256))]

    #[test]
    fn arbitrary_bytes_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..512)) {
        evaluate_both(&bytes);
    }

    #[test]
    fn mutated_fixtures_never_panic(which in any::<usize>(), edits in proptest::collection::vec(edit_favouring(JSON_BYTES), 1..8)) {
        let bytes = mutate(fixture(FIXTURES[which % FIXTURES.len()]), &edits);
        evaluate_both(&bytes);
    }

    #[test]
    fn records_with_bad_fields_never_panic(
        record in valid_record(),
        field in 0usize..8,
        value in prop_oneof![
            Just(serde_json::json!(null)),
            Just(serde_json::json!(-1)),
            Just(serde_json::json!(2.5)),
            Just(serde_json::json!(1e308)),
            Just(serde_json::json!([])),
            Just(serde_json::json!([[]])),
            Just(serde_json::json!([[0, 1], [1]])),
            Just(serde_json::json!([[1, 2, 0, 0]])),
            Just(serde_json::json!("x")),
            Just(serde_json::json!({})),
        ],
    ) {
        let mut json = serde_json::to_value(&record).unwrap();
        let (part, key) = [
            ("gt", "boxes"), ("gt", "labels"), ("gt", "graph"),
            ("pred", "boxes"), ("pred", "labels"), ("pred", "scores"), ("pred", "graph"),
            ("", "image_id"),
        ][field];
        if part.is_empty() {
            json[key] = value;
        } else {
            json[part][key] = value;
        }
        evaluate_both(format!("{json}\n").as_bytes());
    }

    #[test]
    fn valid_records_round_trip(record in valid_record()) {
        prop_assert!(record.validate().is_ok());
        let text = serde_json::to_string(&record).unwrap();
        let back: ImageRecord = serde_json::from_str(&text).unwrap();
        prop_assert_eq!(&back, &record);
        // Each f64 is written exactly (serde_json's float_roundtrip).
        for (a, b) in back.pred.scores.iter().zip(&record.pred.scores) {
            prop_assert_eq!(a.to_bits(), b.to_bits());
        }
    }

    #[test]
    fn files_of_valid_records_are_scored(
        records in proptest::collection::vec(valid_record(), 1..5),
        bom in any::<bool>(),
        blank_lines in any::<bool>(),
    ) {
        let mut text = String::new();
        if bom {
            text.push('\u{feff}');
        }
        for (i, r) in records.iter().enumerate() {
            let mut r = r.clone();
            r.image_id = format!("{i}-{}", r.image_id);
            text.push_str(&serde_json::to_string(&r).unwrap());
            text.push('\n');
            if blank_lines {
                text.push_str("  \n");
            }
        }
        for protocol in [Protocol::D3g, Protocol::Clean] {
            let report = evaluate_reader(text.as_bytes(), Path::new("r.jsonl"), &EvalConfig::new(protocol));
            prop_assert!(report.is_ok(), "{protocol:?}: {:?}", report.err());
        }
    }
}
