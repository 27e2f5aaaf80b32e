//! The mAP@50 precision–recall curve of each group: 101 points at COCO's recall
//! thresholds whose mean precision is `map_50`, on a hand-computed case, on the multi-image
//! fixture, and (with pycocotools) against `precision[0, :, :, 0, 2]` averaged over classes.
//!
//! Interpreter for the cross-check: `$D3G_PYTHON`, else `<workspace>/.venv/bin/python`
//! (scripts/test.sh makes it). Without pycocotools that check fails when `$CI` is set and
//! is skipped otherwise, as in pycocotools.rs.

use crate::reference_python;

use std::path::{Path, PathBuf};
use std::process::Command;

use d3g_metrics::coco::CocoThresholds;
use d3g_metrics::{
    evaluate_jsonl, EvalConfig, Evaluator, GroundTruth, GroupReport, ImageRecord, Prediction,
    Protocol, Report,
};

fn workspace() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn fixture() -> PathBuf {
    workspace().join("fixtures/metrics/synthetic_subsets.jsonl")
}

fn thresholds(protocol: Protocol) -> CocoThresholds {
    match protocol {
        Protocol::D3g => CocoThresholds::torchmetrics(),
        Protocol::Clean => CocoThresholds::pycocotools(),
    }
}

/// The curve has one point per recall threshold, at that threshold, with non-increasing
/// precision in [0, 1], and its mean precision is `map_50`.
#[track_caller]
fn check_curve(g: &GroupReport, protocol: Protocol) {
    let rec = thresholds(protocol).rec;
    let curve = &g.map_50_curve;
    assert_eq!(curve.len(), rec.len(), "{}", g.name);
    for (p, r) in curve.iter().zip(&rec) {
        assert_eq!(p.recall, *r, "{}", g.name);
        assert!((0.0..=1.0).contains(&p.precision), "{}: {p:?}", g.name);
    }
    for w in curve.windows(2) {
        assert!(w[1].precision <= w[0].precision, "{}: {w:?}", g.name);
    }
    let mean = curve.iter().map(|p| p.precision).sum::<f64>() / curve.len() as f64;
    let map_50 = g.map_50.expect("map_50 is defined");
    assert!(
        (mean - map_50).abs() <= 1e-9,
        "{} {protocol}: curve mean {mean}, map_50 {map_50}",
        g.name
    );
}

#[test]
fn one_class_by_hand() {
    // 2 GT of class 0; detections TP, FP, FP, TP. Cumulative (recall, precision): (0.5, 1),
    // (0.5, 1/2), (0.5, 1/3), (1, 1/2); the envelope is 1 up to recall 0.5 (thresholds
    // 0.00 … 0.50, 51 of them) and 1/2 above (50 of them), so
    // AP@50 = (51·1 + 50·½) / 101 = 76/101.
    let gt = vec![[0.0, 0.0, 100.0, 100.0], [200.0, 200.0, 300.0, 300.0]];
    let far = |x: f64| [x, 400.0, x + 50.0, 450.0];
    let record = ImageRecord {
        image_id: "by-hand".into(),
        subset: None,
        gt: GroundTruth {
            boxes: gt.clone(),
            labels: vec![0, 0],
            graph: vec![vec![0; 2]; 2],
        },
        pred: Prediction {
            boxes: vec![gt[0], far(0.0), far(100.0), gt[1]],
            labels: vec![0; 4],
            scores: vec![0.9, 0.8, 0.7, 0.6],
            graph: vec![vec![0.0; 4]; 4],
        },
    };
    for protocol in [Protocol::D3g, Protocol::Clean] {
        let mut ev = Evaluator::new(EvalConfig::new(protocol));
        ev.add(&record).unwrap();
        let g = ev.finish().unwrap().overall;
        check_curve(&g, protocol);
        let eps = f64::EPSILON;
        for (k, p) in g.map_50_curve.iter().enumerate() {
            let want = if k <= 50 {
                1.0 / (1.0 + eps)
            } else {
                2.0 / (4.0 + eps)
            };
            assert_eq!(p.precision, want, "{protocol} k {k}");
        }
        let map_50 = g.map_50.unwrap();
        assert!(
            (map_50 - 76.0 / 101.0).abs() < 1e-12,
            "{protocol}: {map_50}"
        );
    }
}

#[test]
fn fixture_curve_means_are_map_50() {
    for protocol in [Protocol::D3g, Protocol::Clean] {
        let report = evaluate_jsonl(&fixture(), &EvalConfig::new(protocol)).unwrap();
        assert_eq!(report.subsets.len(), 3);
        for g in report.subsets.iter().chain([&report.overall]) {
            check_curve(g, protocol);
        }
        // A noisy detector: the curve starts high and ends low.
        let c = &report.overall.map_50_curve;
        assert!(c[0].precision > 0.5 && c[100].precision < c[0].precision);
    }
}

#[test]
fn no_gt_object_gives_an_empty_curve() {
    let record = ImageRecord {
        image_id: "empty".into(),
        subset: None,
        gt: GroundTruth {
            boxes: vec![],
            labels: vec![],
            graph: vec![],
        },
        pred: Prediction {
            boxes: vec![[0.0, 0.0, 10.0, 10.0]],
            labels: vec![1],
            scores: vec![0.9],
            graph: vec![vec![0.0]],
        },
    };
    let mut ev = Evaluator::new(EvalConfig::new(Protocol::D3g));
    ev.add(&record).unwrap();
    let g = ev.finish().unwrap().overall;
    assert_eq!(g.map_50, None);
    assert!(g.map_50_curve.is_empty());
}

#[test]
fn reports_without_the_curve_still_load() {
    let report = evaluate_jsonl(&fixture(), &EvalConfig::new(Protocol::D3g)).unwrap();
    let mut json = serde_json::to_value(&report).unwrap();
    let drop_curve = |g: &mut serde_json::Value| {
        g.as_object_mut().unwrap().remove("map_50_curve").unwrap();
    };
    json["subsets"]
        .as_array_mut()
        .unwrap()
        .iter_mut()
        .for_each(drop_curve);
    drop_curve(&mut json["overall"]);
    let back: Report = serde_json::from_value(json).unwrap();
    assert!(back.overall.map_50_curve.is_empty());
    assert_eq!(back.to_table(), report.to_table());
}

/// Prints, per group (each subset, then "overall"), pycocotools' `precision[0, :, :, 0, 2]`
/// averaged over the classes with GT (−1 columns left out), as a JSON object on its last
/// line. The inputs are fed as pycocotools_check.py feeds them.
const CURVE_SCRIPT: &str = r#"
import json, sys
import numpy as np
from pycocotools.coco import COCO
from pycocotools.cocoeval import COCOeval
sys.path.insert(0, sys.argv[4])
from pycocotools_check import xywh, score

def curve(lines, mode, thresholds):
    images, anns, dets, cats = [], [], [], set()
    for img_id, r in enumerate(lines):
        images.append({"id": img_id})
        for box, label in zip(r["gt"]["boxes"], r["gt"]["labels"]):
            b = xywh(box, mode)
            anns.append({"id": len(anns) + 1, "image_id": img_id, "category_id": label,
                         "bbox": b, "area": b[2] * b[3], "iscrowd": 0})
            cats.add(label)
        p = r["pred"]
        for box, label, s in zip(p["boxes"], p["labels"], p["scores"]):
            dets.append({"image_id": img_id, "category_id": label,
                         "bbox": xywh(box, mode), "score": score(s, mode)})
            cats.add(label)
    gt = COCO()
    gt.dataset = {"images": images, "annotations": anns,
                  "categories": [{"id": c} for c in sorted(cats)]}
    gt.createIndex()
    ev = COCOeval(gt, gt.loadRes(dets), "bbox")
    if mode == "torchmetrics":
        t = json.load(open(thresholds))
        ev.params.iouThrs = np.array(t["iou_thresholds"], dtype=np.float64)
        ev.params.recThrs = np.array(t["rec_thresholds"], dtype=np.float64)
    ev.evaluate()
    ev.accumulate()
    i50 = int(np.where(ev.params.iouThrs == 0.5)[0][0])
    prec = ev.eval["precision"][i50, :, :, 0, 2]  # [recall threshold, class]
    prec = prec[:, (prec > -1).all(axis=0)]
    return prec.mean(axis=1).tolist()

cases, mode, thresholds = sys.argv[1:4]
lines = [json.loads(l) for l in open(cases) if l.strip()]
groups = {}
for r in lines:
    groups.setdefault(r.get("subset"), []).append(r)
out = {name: curve(rs, mode, thresholds) for name, rs in groups.items() if name}
out["overall"] = curve(lines, mode, thresholds)
print(json.dumps(out))
"#;

fn reference_curves(py: &Path, mode: &str) -> serde_json::Value {
    let tests = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests");
    let o = Command::new(py)
        .args(["-c", CURVE_SCRIPT])
        .arg(fixture())
        .arg(mode)
        .arg(workspace().join("fixtures/metrics/coco_thresholds.json"))
        .arg(&tests)
        .output()
        .expect("run python");
    assert!(
        o.status.success(),
        "curve script failed: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    // pycocotools prints its progress on stdout too: the JSON is the last line.
    let stdout = String::from_utf8(o.stdout).unwrap();
    let last = stdout.lines().next_back().unwrap_or_default();
    serde_json::from_str(last).unwrap_or_else(|e| panic!("{e}: {stdout}"))
}

#[test]
fn curve_equals_pycocotools() {
    let Some(py) = reference_python::python("pycocotools check of the mAP@50 curve") else {
        return;
    };
    for (protocol, mode) in [
        (Protocol::D3g, "torchmetrics"),
        (Protocol::Clean, "pycocotools"),
    ] {
        let want = reference_curves(&py, mode);
        let report = evaluate_jsonl(&fixture(), &EvalConfig::new(protocol)).unwrap();
        for g in report.subsets.iter().chain([&report.overall]) {
            let theirs = want[&g.name].as_array().unwrap();
            assert_eq!(theirs.len(), g.map_50_curve.len(), "{mode} {}", g.name);
            for (k, (ours, theirs)) in g.map_50_curve.iter().zip(theirs).enumerate() {
                let theirs = theirs.as_f64().unwrap();
                assert!(
                    (ours.precision - theirs).abs() <= 1e-9,
                    "{mode} {} k {k}: ours {}, pycocotools {theirs}",
                    g.name,
                    ours.precision
                );
            }
        }
    }
}
