//! Cross-check of COCO mAP against pycocotools on seeded random cases (several images and
//! classes, random real-valued boxes and scores, tied scores, IoUs exactly at thresholds,
//! images without GT or without predictions, classes with no GT, more than 100 detections
//! of a class in one image). The `d3g` protocol is compared with pycocotools fed the way
//! torchmetrics feeds it (float32 inputs and thresholds), `clean` with plain pycocotools.
//!
//! Interpreter: `$D3G_PYTHON`, else `<workspace>/.venv/bin/python` (scripts/test.sh makes
//! it). Without pycocotools the test fails when `$CI` is set and is skipped otherwise.

use crate::common;
use crate::reference_python;

use std::path::{Path, PathBuf};
use std::process::Command;

use d3g_metrics::{evaluate_jsonl, EvalConfig, GroundTruth, ImageRecord, Prediction, Protocol};
use rand::Rng;

fn workspace() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// Random COCO cases with the edge cases listed above.
fn cases(seed: u64) -> Vec<ImageRecord> {
    let mut rng = common::rng(seed);
    let classes = rng.random_range(2..6);
    let mut out: Vec<ImageRecord> = (0..rng.random_range(4..12))
        .map(|k| {
            let n = rng.random_range(0..15);
            let gt = common::scene(&mut rng, n, classes, 0.0);
            let slots = rng.random_range(0..40);
            let mut pred = if n == 0 && slots == 0 {
                empty_pred()
            } else if n == 0 {
                let other = common::scene(&mut rng, 3, classes, 0.0);
                common::noisy(&mut rng, &other, slots, classes + 1)
            } else {
                common::noisy(&mut rng, &gt, slots, classes + 1)
            };
            if rng.random_bool(0.5) {
                // tied scores
                for s in &mut pred.scores {
                    *s = (*s * 10.0).round() / 10.0;
                }
            }
            // unquantized boxes exercise the float32 rounding
            for b in &mut pred.boxes {
                let dx: f64 = rng.random_range(0.0..0.01);
                b[2] += dx;
            }
            ImageRecord {
                image_id: format!("{seed}/{k}"),
                subset: None,
                gt,
                pred,
            }
        })
        .collect();
    // IoUs exactly at thresholds: GT [0,0,100,100] against [0,0,100,h]
    let hs = [
        50.0, 55.0, 60.0, 65.0, 70.0, 75.0, 80.0, 85.0, 90.0, 95.0, 100.0,
    ];
    out.push(ImageRecord {
        image_id: format!("{seed}/thresholds"),
        subset: None,
        gt: GroundTruth {
            boxes: vec![[0.0, 0.0, 100.0, 100.0]; hs.len()],
            labels: vec![0; hs.len()],
            graph: vec![vec![0; hs.len()]; hs.len()],
        },
        pred: Prediction {
            boxes: hs.iter().map(|&h| [0.0, 0.0, 100.0, h]).collect(),
            labels: vec![0; hs.len()],
            scores: hs.iter().map(|h| h / 200.0).collect(),
            graph: vec![vec![0.0; hs.len()]; hs.len()],
        },
    });
    // more than 100 detections of one class in one image, many tied
    let many = 130;
    out.push(ImageRecord {
        image_id: format!("{seed}/many"),
        subset: None,
        gt: common::scene(&mut rng, 20, 1, 0.0),
        pred: Prediction {
            boxes: (0..many)
                .map(|i| {
                    let x = (i % 13) as f64 * 45.0;
                    let y = (i / 13) as f64 * 45.0;
                    [x, y, x + 60.0, y + 55.0]
                })
                .collect(),
            labels: vec![0; many],
            scores: (0..many).map(|i| 0.2 + (i % 7) as f64 / 10.0).collect(),
            graph: vec![vec![0.0; many]; many],
        },
    });
    out
}

fn empty_pred() -> Prediction {
    Prediction {
        boxes: vec![],
        labels: vec![],
        scores: vec![],
        graph: vec![],
    }
}

fn reference(py: &Path, cases: &Path, mode: &str, dir: &Path) -> serde_json::Value {
    let out = dir.join(format!("{mode}.json"));
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/pycocotools_check.py");
    let thresholds = workspace().join("fixtures/metrics/coco_thresholds.json");
    let o = Command::new(py)
        .arg(&script)
        .arg(cases)
        .arg(mode)
        .arg(&thresholds)
        .arg(&out)
        .output()
        .expect("run python");
    assert!(
        o.status.success(),
        "pycocotools_check.py failed: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap()
}

#[track_caller]
fn close(ours: Option<f64>, theirs: &serde_json::Value, what: &str) {
    match (ours, theirs.as_f64()) {
        (Some(a), Some(b)) => assert!((a - b).abs() <= 1e-9, "{what}: ours {a}, pycocotools {b}"),
        (None, None) => {}
        (a, _) => panic!("{what}: ours {a:?}, pycocotools {theirs}"),
    }
}

#[test]
fn coco_map_equals_pycocotools() {
    let Some(py) = reference_python::python("pycocotools cross-check") else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    for seed in 0..6 {
        let records = cases(seed);
        let path = dir.path().join(format!("cases{seed}.jsonl"));
        std::fs::write(&path, common::to_jsonl(&records)).unwrap();
        for (protocol, mode) in [
            (Protocol::D3g, "torchmetrics"),
            (Protocol::Clean, "pycocotools"),
        ] {
            let want = reference(&py, &path, mode, dir.path());
            let got = evaluate_jsonl(&path, &EvalConfig::new(protocol))
                .unwrap()
                .overall;
            let ctx = format!("seed {seed} {mode}");
            close(got.map, &want["map"], &format!("{ctx} map"));
            close(got.map_50, &want["map_50"], &format!("{ctx} map_50"));
            close(got.map_75, &want["map_75"], &format!("{ctx} map_75"));
            let per_class = want["per_class"].as_object().unwrap();
            assert_eq!(per_class.len(), got.per_class.len(), "{ctx}");
            for c in &got.per_class {
                close(
                    c.map,
                    &per_class[&c.label.to_string()],
                    &format!("{ctx} class {}", c.label),
                );
            }
        }
    }
}
