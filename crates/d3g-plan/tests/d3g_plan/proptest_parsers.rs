//! Property tests of the prediction file reader (`PredictionFile::load` / `from_json`) and
//! of planning on what it accepts: arbitrary bytes, mutated copies of the demo prediction
//! and files with any value in any field give `Ok` or an error, never a panic; an
//! assembled file survives write → read unchanged and plans.
//!
//! The same reader runs under libFuzzer in `fuzz/` (docs/fuzzing.md).

use d3g_testkit::{
    edit_favouring, json_value, mutate, temp_file, with_leaves_replaced, JSON_BYTES,
};
use std::path::{Path, PathBuf};

use d3g_plan::{
    assemble, plan_prediction, render_text, stored_list_disagreements, PlanConfig, PredictedObject,
    PredictionFile,
};
use proptest::prelude::*;

fn demo_prediction() -> Vec<u8> {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fixtures/demo/scene1976_0.json");
    std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// Writes `bytes` as `prediction.json` in a fresh temporary folder.
fn write(bytes: &[u8]) -> (tempfile::TempDir, PathBuf) {
    temp_file("prediction.json", bytes)
}

/// Loads the file (from disk and from memory, which must agree), then plans on what
/// loads, for every object as target too. An error of `load` names the file.
fn check(bytes: &[u8]) -> Result<(), TestCaseError> {
    let (_dir, path) = write(bytes);
    let loaded = PredictionFile::load(&path);
    if let Ok(text) = std::str::from_utf8(bytes) {
        prop_assert_eq!(
            PredictionFile::from_json(text).ok(),
            loaded.as_ref().ok().cloned()
        );
    }
    let pred = match loaded {
        Ok(pred) => pred,
        Err(e) => {
            let message = e.to_string();
            prop_assert!(message.contains("prediction.json"), "{}", message);
            return Ok(());
        }
    };
    let _ = stored_list_disagreements(&pred);
    let cfg = PlanConfig {
        score_thresh: pred.score_thresh,
        edge_thresh: pred.edge_thresh,
    };
    let targets = std::iter::once(None).chain((0..pred.objects.len()).map(Some));
    for target in targets {
        if let Ok(plan) = plan_prediction(&pred, &cfg, target) {
            let _ = render_text(&plan, &|i| format!("#{i}"));
        }
    }
    Ok(())
}

/// Values for a prediction's fields: the shared ones and a few a prediction may hold.
fn prediction_value() -> impl Strategy<Value = serde_json::Value> {
    use serde_json::json;
    json_value(vec![
        json!(7),
        json!(-0.5),
        json!(1.5),
        json!("x"),
        json!([0.9]),
    ])
}

/// Thousandths: short decimals that read back exactly with or without serde_json's
/// `float_roundtrip` (which this crate's own build need not enable).
fn thousandths(range: std::ops::RangeInclusive<u32>) -> impl Strategy<Value = f64> {
    range.prop_map(|k| f64::from(k) / 1000.0)
}

fn probability() -> impl Strategy<Value = f64> {
    prop_oneof![Just(0.0), Just(0.5), Just(1.0), thousandths(0..=1000)]
}

/// A file as `d3g predict` assembles it: valid thresholds, scores and probabilities.
fn assembled() -> impl Strategy<Value = PredictionFile> {
    (0usize..7).prop_flat_map(|n| {
        (
            proptest::collection::vec(
                (
                    (
                        0u32..=500_000,
                        0u32..=500_000,
                        0u32..=100_000,
                        0u32..=100_000,
                    ),
                    0u32..98,
                    probability(),
                ),
                n,
            ),
            proptest::collection::vec(proptest::collection::vec(probability(), n), n),
            (thousandths(0..=999), thousandths(1..=1000)),
            (1u32..4096, 1u32..4096),
        )
            .prop_map(|(objects, mut probs, (score_thresh, edge_thresh), size)| {
                for (i, row) in probs.iter_mut().enumerate() {
                    row[i] = 0.0;
                }
                let objects = objects
                    .into_iter()
                    .map(|((x, y, w, h), label, score)| PredictedObject {
                        bbox: [x, y, x + w, y + h].map(|k| f64::from(k) / 1000.0),
                        label,
                        category: format!("category {label}"),
                        score,
                    })
                    .collect();
                assemble("bin.png", size, score_thresh, edge_thresh, objects, probs)
            })
    })
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(256))]

    #[test]
    fn arbitrary_bytes_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..256)) {
        check(&bytes)?;
    }

    #[test]
    fn mutated_demo_predictions_never_panic(edits in proptest::collection::vec(edit_favouring(JSON_BYTES), 1..8)) {
        check(&mutate(demo_prediction(), &edits))?;
    }

    #[test]
    fn any_value_in_any_field_never_panics(
        pred in with_leaves_replaced(
            serde_json::from_slice(&demo_prediction()).unwrap(),
            prediction_value(),
        ),
    ) {
        check(pred.to_string().as_bytes())?;
    }

    #[test]
    fn assembled_files_round_trip_and_plan(pred in assembled()) {
        let text = serde_json::to_string_pretty(&pred).unwrap();
        prop_assert_eq!(&PredictionFile::from_json(&text).unwrap(), &pred);
        let (_dir, path) = write(text.as_bytes());
        prop_assert_eq!(&PredictionFile::load(&path).unwrap(), &pred);
        prop_assert!(stored_list_disagreements(&pred).is_empty());
        let cfg = PlanConfig {
            score_thresh: pred.score_thresh,
            edge_thresh: pred.edge_thresh,
        };
        let plan = plan_prediction(&pred, &cfg, None);
        prop_assert!(plan.is_ok(), "{:?}", plan.err());
    }
}
