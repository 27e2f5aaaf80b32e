//! COCO files in and out (`coco_format`): the hand-made fixture reads as the records worked
//! out by hand and scores as computed by hand; JSONL → COCO → records gives the same records
//! and the same report; every malformed input is an error naming its file; pycocotools reads
//! our export and finds our COCO mAP.

use crate::common;
use crate::reference_python;

use std::path::{Path, PathBuf};
use std::process::Command;

use d3g_metrics::coco_format::{
    evaluate_coco, read_coco, to_coco, CocoExport, ANNOTATIONS_FILE, RELATIONS_FILE, RESULTS_FILE,
};
use d3g_metrics::{
    evaluate_jsonl, EvalConfig, Evaluator, GroundTruth, ImageRecord, Prediction, Protocol, Report,
};
use rand::Rng;
use serde_json::Value;

use common::{coco_fixture as fixture, workspace};

fn read_fixture() -> Vec<ImageRecord> {
    let [gt, dt, rel] = fixture();
    read_coco(&gt, &dt, &rel).unwrap()
}

/// Writes the three files of `export` into `dir`.
fn write_export(dir: &Path, export: &CocoExport) -> [PathBuf; 3] {
    let paths = [ANNOTATIONS_FILE, RESULTS_FILE, RELATIONS_FILE].map(|name| dir.join(name));
    std::fs::write(&paths[0], serde_json::to_vec(&export.annotations).unwrap()).unwrap();
    std::fs::write(&paths[1], serde_json::to_vec(&export.results).unwrap()).unwrap();
    std::fs::write(&paths[2], serde_json::to_vec(&export.relations).unwrap()).unwrap();
    paths
}

fn report_json(report: &Report) -> Value {
    serde_json::to_value(report).unwrap()
}

/// The fixture's records, mapped by hand: GT objects in the order of `gt_annotation_ids`
/// (103, 101, 102), detections in their order in results.json, xywh → xyxy.
fn hand_records() -> Vec<ImageRecord> {
    vec![
        ImageRecord {
            image_id: "scene0.png".into(),
            subset: Some("easy".into()),
            gt: GroundTruth {
                boxes: vec![
                    [40.0, 20.0, 56.0, 44.0],
                    [0.0, 0.0, 32.0, 16.0],
                    [8.0, 4.0, 16.0, 12.0],
                ],
                labels: vec![7, 3, 1],
                // the apple (102) lies on the box (101)
                graph: vec![vec![0, 0, 0], vec![0, 0, 1], vec![0, 0, 0]],
            },
            pred: Prediction {
                boxes: vec![
                    [8.0, 4.0, 16.0, 12.0],
                    [0.0, 0.0, 32.0, 16.0],
                    [40.0, 20.0, 56.0, 44.0],
                ],
                labels: vec![1, 3, 7],
                scores: vec![0.75, 0.875, 0.625],
                graph: vec![
                    vec![0.0, 0.125, 0.0],
                    vec![0.875, 0.0, 0.0],
                    vec![0.0, 0.0, 0.0],
                ],
            },
        },
        // no entry in relations.json: one annotation, one detection
        ImageRecord {
            image_id: "scene1.png".into(),
            subset: None,
            gt: GroundTruth {
                boxes: vec![[4.5, 2.25, 14.5, 22.25]],
                labels: vec![7],
                graph: vec![vec![0]],
            },
            pred: Prediction {
                boxes: vec![[4.5, 2.25, 14.5, 22.25]],
                labels: vec![7],
                scores: vec![0.5],
                graph: vec![vec![0.0]],
            },
        },
        // no file_name: the COCO id names the record
        ImageRecord {
            image_id: "30".into(),
            subset: Some("hard".into()),
            gt: GroundTruth {
                boxes: vec![],
                labels: vec![],
                graph: vec![],
            },
            pred: Prediction {
                boxes: vec![[1.0, 1.0, 3.0, 3.0]],
                labels: vec![1],
                scores: vec![0.25],
                graph: vec![vec![0.0]],
            },
        },
    ]
}

#[test]
fn fixture_reads_as_the_records_mapped_by_hand() {
    assert_eq!(read_fixture(), hand_records());
}

#[test]
fn fixture_scores_as_computed_by_hand() {
    for protocol in [Protocol::D3g, Protocol::Clean] {
        let cfg = EvalConfig::new(protocol);
        let [gt, dt, rel] = fixture();
        let report = evaluate_coco(&gt, &dt, &rel, &cfg).unwrap();
        let mut evaluator = Evaluator::new(cfg);
        for r in hand_records() {
            evaluator.add(&r).unwrap();
        }
        assert_eq!(
            report_json(&report),
            report_json(&evaluator.finish().unwrap())
        );

        let all = &report.overall;
        assert_eq!(
            (
                all.images,
                all.gt_objects,
                all.predictions,
                all.gt_relations
            ),
            (3, 4, 5, 1)
        );
        // Every GT box is found exactly with its class, and the only false positive (the
        // apple of image 30, score 0.25) ranks below the apple found (0.75): every class
        // reaches precision 1 at recall 1, so AP = 1 − 2.2e−16 (pycocotools' ε).
        assert!(all.map.unwrap() > 0.999_999, "{protocol}");
        for c in &all.per_class {
            assert!(c.map.unwrap() > 0.999_999, "{protocol} class {}", c.label);
        }
        // One GT relation (apple on box) and one predicted edge, p = 0.875 > 0.5, between
        // the slots matched to them: AP_rel = 1 and R@50 = 1.
        assert!(all.ap_rel.unwrap() > 0.999_999, "{protocol}");
        assert!(all.recall_at_k.unwrap() > 0.999_999, "{protocol}");
        // OR/OP/IA: only scene0.png has 2 or more objects; its three detections have
        // scores > 0.5, its one edge is right.
        let easy = report.group("easy").unwrap();
        assert_eq!(
            (easy.or, easy.op, easy.ia),
            (Some(1.0), Some(1.0), Some(1.0))
        );
        assert_eq!(all.vmrn_images, 1);
        // Image 30 holds no GT box: its subset has no mAP.
        let hard = report.group("hard").unwrap();
        assert_eq!((hard.images, hard.map, hard.or), (1, None, None));
    }
}

#[test]
fn a_false_positive_ranked_first_halves_its_class_ap() {
    // The apple false positive of image 30 now scores 0.9375, above the apple found
    // (0.75): the apple class ranks FP, TP, so its precision is 1/2 at every recall it
    // reaches (recall 1 at the second detection), at every IoU threshold (the TP has IoU 1):
    // AP(apple) = 1/2. Box and can keep AP 1, so mAP = (1/2 + 1 + 1)/3 = 5/6.
    let (dir, [gt, dt, rel]) = (tempfile::tempdir().unwrap(), fixture());
    let text = std::fs::read_to_string(&dt).unwrap();
    let edited = dir.path().join("results.json");
    std::fs::write(
        &edited,
        text.replacen("\"score\": 0.25", "\"score\": 0.9375", 1),
    )
    .unwrap();
    for protocol in [Protocol::D3g, Protocol::Clean] {
        let report = evaluate_coco(&gt, &edited, &rel, &EvalConfig::new(protocol)).unwrap();
        let all = &report.overall;
        assert!((all.map.unwrap() - 5.0 / 6.0).abs() < 1e-9, "{protocol}");
        assert!((all.map_50.unwrap() - 5.0 / 6.0).abs() < 1e-9, "{protocol}");
        let apple = all.per_class.iter().find(|c| c.label == 1).unwrap();
        assert!((apple.map.unwrap() - 0.5).abs() < 1e-9, "{protocol}");
        assert!(all.ap_rel.unwrap() > 0.999_999, "{protocol}");
    }
}

#[test]
fn jsonl_export_reads_back_as_the_same_records_and_report() {
    let input = workspace().join(common::FIXTURE);
    let records = common::fixture_records();
    let export = to_coco(&records);
    let off = same_up_to_one_ulp(&export.to_records().unwrap(), &records);
    let dir = tempfile::tempdir().unwrap();
    let [gt, dt, rel] = write_export(dir.path(), &export);
    let back = read_coco(&gt, &dt, &rel).unwrap();
    assert_eq!(same_up_to_one_ulp(&back, &records), off);
    let coordinates: usize = records
        .iter()
        .map(|r| 2 * (r.gt.boxes.len() + r.pred.boxes.len()))
        .sum();
    assert!(
        off * 10 < coordinates,
        "{off} of {coordinates} right edges are off"
    );
    for protocol in [Protocol::D3g, Protocol::Clean] {
        let cfg = EvalConfig::new(protocol);
        let want = evaluate_jsonl(&input, &cfg).unwrap();
        let got = evaluate_coco(&gt, &dt, &rel, &cfg).unwrap();
        assert_eq!(report_json(&got), report_json(&want), "{protocol}");
    }
}

#[test]
fn coco_export_reads_back_as_the_same_records() {
    let records = read_fixture();
    let export = to_coco(&records);
    assert_eq!(export.to_records().unwrap(), records);
    // Exporting what was read back gives the same files.
    assert_eq!(to_coco(&export.to_records().unwrap()), export);
}

/// Checks that `got` equals `want` but for right and bottom box edges one unit in the last
/// place off (the xywh ↔ xyxy conversion, see `coco_format`); returns how many are.
#[track_caller]
fn same_up_to_one_ulp(got: &[ImageRecord], want: &[ImageRecord]) -> usize {
    assert_eq!(got.len(), want.len());
    let mut off = 0;
    for (g, w) in got.iter().zip(want) {
        let mut g = g.clone();
        let boxes = g.gt.boxes.iter_mut().zip(&w.gt.boxes);
        for (a, b) in boxes.chain(g.pred.boxes.iter_mut().zip(&w.pred.boxes)) {
            for k in [2, 3] {
                if a[k] != b[k] {
                    let near = a[k] == b[k].next_up() || a[k] == b[k].next_down();
                    assert!(near, "{}: {a:?} read back for {b:?}", w.image_id);
                    off += 1;
                    a[k] = b[k];
                }
            }
        }
        assert_eq!(&g, w);
    }
    off
}

/// One image with `boxes` as GT and as predictions.
fn boxes_record(boxes: Vec<[f64; 4]>) -> ImageRecord {
    let n = boxes.len();
    ImageRecord {
        image_id: "boxes".into(),
        subset: None,
        gt: GroundTruth {
            boxes: boxes.clone(),
            labels: vec![0; n],
            graph: vec![vec![0; n]; n],
        },
        pred: Prediction {
            boxes,
            labels: vec![0; n],
            scores: vec![0.5; n],
            graph: vec![vec![0.0; n]; n],
        },
    }
}

#[test]
fn boxes_read_back_exactly_or_one_unit_in_the_last_place_off() {
    let mut rng = common::rng(11);
    let mut draw = |scale: f64, step: f64| {
        let mut v = || (rng.random_range(0.0..scale) / step).round() * step;
        let (x1, x2, y1, y2) = (v(), v(), v(), v());
        [x1.min(x2), y1.min(y2), x1.max(x2), y1.max(y2)]
    };
    // Multiples of 1/64 below 2^20: every width is exact, and so is every edge read back.
    let dyadic: Vec<[f64; 4]> = (0..500).map(|_| draw(1_048_576.0, 1.0 / 64.0)).collect();
    let record = boxes_record(dyadic);
    assert_eq!(to_coco([&record]).to_records().unwrap(), vec![record]);
    // No width gives 124.36 back from 56.24: every 56.24 + w lies halfway between two floats
    // and rounds away from 124.36, to the float next to it. 0.1 + w gives 0.3 back.
    let record = boxes_record(vec![[56.24, 0.1, 124.36, 0.3]]);
    let back = &to_coco([&record]).to_records().unwrap()[0].gt.boxes[0];
    assert_eq!(*back, [56.24, 0.1, 124.36f64.next_up(), 0.3]);
    // Two decimals, as detectors print them: most edges come back exactly, none further off
    // than one unit in the last place.
    for scale in [1.0, 640.0, 1e6] {
        let record = boxes_record((0..500).map(|_| draw(scale, 0.01)).collect());
        let off = same_up_to_one_ulp(&to_coco([&record]).to_records().unwrap(), &[record]);
        assert!(off < 200, "{off} of 2000 edges off at scale {scale}");
    }
}

#[test]
fn export_numbers_images_annotations_and_categories() {
    let mut records = hand_records();
    records[1].pred.labels[0] = 9; // a category seen only in predictions
    let export = to_coco(&records);
    let gt = &export.annotations;
    let ids: Vec<(u64, &str, u32, u32)> = gt
        .images
        .iter()
        .map(|i| (i.id, i.file_name.as_str(), i.width, i.height))
        .collect();
    assert_eq!(
        ids,
        [
            (1, "scene0.png", 56, 44),
            (2, "scene1.png", 15, 23),
            (3, "30", 3, 3)
        ]
    );
    let anns: Vec<(u64, u64, u32, [f64; 4], f64)> = gt
        .annotations
        .iter()
        .map(|a| (a.id, a.image_id, a.category_id, a.bbox, a.area))
        .collect();
    assert_eq!(
        anns,
        [
            (1, 1, 7, [40.0, 20.0, 16.0, 24.0], 384.0),
            (2, 1, 3, [0.0, 0.0, 32.0, 16.0], 512.0),
            (3, 1, 1, [8.0, 4.0, 8.0, 8.0], 64.0),
            (4, 2, 7, [4.5, 2.25, 10.0, 20.0], 200.0),
        ]
    );
    assert!(gt.annotations.iter().all(|a| a.iscrowd == 0));
    let cats: Vec<(u32, &str)> = gt
        .categories
        .iter()
        .map(|c| (c.id, c.name.as_str()))
        .collect();
    assert_eq!(cats, [(1, "1"), (3, "3"), (7, "7"), (9, "9")]);
    let results: Vec<(u64, u32, f64)> = export
        .results
        .iter()
        .map(|r| (r.image_id, r.category_id, r.score))
        .collect();
    assert_eq!(
        results,
        [
            (1, 1, 0.75),
            (1, 3, 0.875),
            (1, 7, 0.625),
            (2, 9, 0.5),
            (3, 1, 0.25)
        ]
    );
    let rel = &export.relations.images;
    assert_eq!(rel.len(), 3);
    assert_eq!(rel[0].gt_annotation_ids, [1, 2, 3]);
    assert_eq!(rel[0].subset.as_deref(), Some("easy"));
    assert_eq!(rel[1].subset, None);
    assert_eq!(rel[2].gt_annotation_ids, Vec::<u64>::new());
    let text = serde_json::to_string(&export.relations).unwrap();
    assert_eq!(text.matches("subset").count(), 2, "{text}");
}

#[test]
fn an_image_with_at_most_one_object_and_detection_needs_no_entry() {
    let [gt, dt, rel] = fixture();
    let dir = tempfile::tempdir().unwrap();
    let mut relations: Value =
        serde_json::from_str(&std::fs::read_to_string(&rel).unwrap()).unwrap();
    relations["images"].as_array_mut().unwrap().remove(1);
    let rel = dir.path().join("relations.json");
    std::fs::write(&rel, relations.to_string()).unwrap();
    let mut want = hand_records();
    want[2].subset = None;
    assert_eq!(read_coco(&gt, &dt, &rel).unwrap(), want);
}

#[test]
fn an_export_edited_in_memory_is_checked_like_the_files() {
    let mut export = to_coco(&hand_records());
    export.results[4].bbox[2] = f64::INFINITY;
    let err = export.to_records().unwrap_err().to_string();
    assert!(
        err.starts_with("results.json [4]: image \"30\": field `bbox`"),
        "{err}"
    );
    assert!(err.contains("is not finite"), "{err}");
    let mut export = to_coco(&hand_records());
    export.relations.images[0].pred_graph[0][1] = f64::NAN;
    let err = export.to_records().unwrap_err().to_string();
    assert!(err.starts_with("relations.json images[0]"), "{err}");
    assert!(err.contains("`pred_graph[0][1]`: is NaN"), "{err}");
}

/// pycocotools' COCO(annotations) + loadRes(results) + COCOeval("bbox"): map, map_50,
/// map_75 (`stats[0..3]`, -1 where undefined).
const PYCOCOTOOLS_READ: &str = r#"
import contextlib, io, json, sys
from pycocotools.coco import COCO
from pycocotools.cocoeval import COCOeval
with contextlib.redirect_stdout(io.StringIO()):
    gt = COCO(sys.argv[1])
    ev = COCOeval(gt, gt.loadRes(sys.argv[2]), "bbox")
    ev.evaluate(); ev.accumulate(); ev.summarize()
print(json.dumps([float(s) for s in ev.stats[:3]]))
"#;

#[test]
fn pycocotools_reads_the_export_and_finds_our_map() {
    let Some(py) = reference_python::python("pycocotools reading of the COCO export") else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let synthetic = to_coco(&common::fixture_records());
    for (name, export) in [("synthetic", synthetic), ("hand", to_coco(&hand_records()))] {
        let sub = dir.path().join(name);
        std::fs::create_dir(&sub).unwrap();
        let [gt, dt, rel] = write_export(&sub, &export);
        let out = Command::new(&py)
            .args(["-c", PYCOCOTOOLS_READ])
            .arg(&gt)
            .arg(&dt)
            .output()
            .expect("run python");
        assert!(
            out.status.success(),
            "pycocotools failed on {name}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        let theirs: [f64; 3] = serde_json::from_slice(&out.stdout).unwrap();
        // `clean` is plain pycocotools (float64 inputs and thresholds).
        let ours = evaluate_coco(&gt, &dt, &rel, &EvalConfig::new(Protocol::Clean)).unwrap();
        let o = &ours.overall;
        for (what, a, b) in [
            ("map", o.map, theirs[0]),
            ("map_50", o.map_50, theirs[1]),
            ("map_75", o.map_75, theirs[2]),
        ] {
            let a = a.unwrap();
            assert!(
                (a - b).abs() <= 1e-9,
                "{name} {what}: ours {a}, pycocotools {b}"
            );
        }
    }
}
