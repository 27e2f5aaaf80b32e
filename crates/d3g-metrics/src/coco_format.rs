//! COCO files in and out: a COCO ground-truth file, a COCO results file and a relation file
//! beside them are read into [`ImageRecord`]s ([`read_coco`], [`evaluate_coco`]) and
//! written from them ([`to_coco`]), so that a detector scored by COCO tools is scored here
//! from the same files. docs/metrics.md ("COCO formats") gives the layout of the three files.
//!
//! Conventions:
//! * COCO boxes are `[x, y, w, h]` in absolute pixels; a record holds
//!   `[x, y, x + w, y + h]` (f64). Writing gives `w = x2 − x1`, moved by at most 4 units in
//!   the last place where that brings `x1 + w` closer to `x2`: a written box reads back bit
//!   for bit wherever some width allows it (always when `w` is exact, e.g. for integer or
//!   dyadic coordinates), and otherwise one unit in the last place off (about 1e−13 px at
//!   640 px) for non-negative coordinates.
//! * Labels are the COCO category ids as given.
//! * The GT objects of an image are taken in the order of its `gt_annotation_ids` in the
//!   relation file, and its detections in their order of appearance in the results file:
//!   `gt_graph` and `pred_graph` are indexed in those orders.
//! * A record's `image_id` is the COCO image's `file_name`, or its id in decimal when the
//!   file name is empty or absent; `subset` comes from the relation file.
//!
//! # Example
//!
//! ```
//! use d3g_metrics::coco_format::{read_coco, to_coco};
//! use d3g_metrics::{GroundTruth, ImageRecord, Prediction};
//!
//! // Object 0 is blocked by object 1 (1 lies on 0).
//! let record = ImageRecord {
//!     image_id: "scene0/view0".into(),
//!     subset: Some("easy".into()),
//!     gt: GroundTruth {
//!         boxes: vec![[0.0, 0.0, 100.0, 100.0], [50.0, 50.0, 150.0, 150.0]],
//!         labels: vec![3, 7],
//!         graph: vec![vec![0, 1], vec![0, 0]],
//!     },
//!     pred: Prediction {
//!         boxes: vec![[1.0, 0.0, 99.0, 101.0], [52.5, 49.0, 150.0, 148.0]],
//!         labels: vec![3, 7],
//!         scores: vec![0.9, 0.8],
//!         graph: vec![vec![0.0, 0.97], vec![0.01, 0.0]],
//!     },
//! };
//! let export = to_coco([&record]);
//! assert_eq!(export.annotations.annotations[1].bbox, [50.0, 50.0, 100.0, 100.0]); // xywh
//! assert_eq!(export.relations.images[0].gt_annotation_ids, vec![1, 2]);
//!
//! let dir = std::env::temp_dir().join(format!("d3g-coco-doc-{}", std::process::id()));
//! std::fs::create_dir_all(&dir).unwrap();
//! let (gt, dt, rel) = (dir.join("gt.json"), dir.join("dt.json"), dir.join("rel.json"));
//! std::fs::write(&gt, serde_json::to_vec(&export.annotations).unwrap()).unwrap();
//! std::fs::write(&dt, serde_json::to_vec(&export.results).unwrap()).unwrap();
//! std::fs::write(&rel, serde_json::to_vec(&export.relations).unwrap()).unwrap();
//! assert_eq!(read_coco(&gt, &dt, &rel)?, vec![record]);
//! # std::fs::remove_dir_all(&dir).unwrap();
//! # Ok::<(), d3g_metrics::MetricsError>(())
//! ```

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::config::EvalConfig;
use crate::error::MetricsError;
use crate::evaluator::Evaluator;
use crate::record::ImageRecord;
use crate::report::Report;

/// Name of the COCO ground-truth file in an export folder.
pub const ANNOTATIONS_FILE: &str = "annotations.json";
/// Name of the COCO results file in an export folder.
pub const RESULTS_FILE: &str = "results.json";
/// Name of the relation file in an export folder.
pub const RELATIONS_FILE: &str = "relations.json";

/// A COCO ground-truth file (its object-detection part; other keys are ignored).
#[derive(Serialize, Deserialize, Clone, Debug, Default, PartialEq)]
pub struct CocoGroundTruth {
    /// The images; every record comes from one, in this order.
    pub images: Vec<CocoImage>,
    /// The GT objects of every image.
    pub annotations: Vec<CocoAnnotation>,
    /// The categories; every `category_id` must be one of them.
    pub categories: Vec<CocoCategory>,
}

/// One entry of `images`.
#[derive(Serialize, Deserialize, Clone, Debug, Default, PartialEq)]
pub struct CocoImage {
    /// The COCO image id (unique in the file).
    pub id: u64,
    /// The record's `image_id` (the id in decimal when empty).
    #[serde(default)]
    pub file_name: String,
    /// Image width in pixels (not used by the metrics).
    #[serde(default)]
    pub width: u32,
    /// Image height in pixels (not used by the metrics).
    #[serde(default)]
    pub height: u32,
}

/// One entry of `annotations`: a GT object.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct CocoAnnotation {
    /// The annotation id (unique in the file), by which the relation file names it.
    pub id: u64,
    /// The COCO id of its image.
    pub image_id: u64,
    /// Its category, which is the record's label.
    pub category_id: u32,
    /// `[x, y, w, h]`, absolute pixels, `w, h ≥ 0`.
    pub bbox: [f64; 4],
    /// Written as `w·h`; not read.
    #[serde(default)]
    pub area: f64,
    /// Must be 0: the metrics have no crowd regions.
    #[serde(default)]
    pub iscrowd: u8,
}

/// One entry of `categories`.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct CocoCategory {
    /// The category id (unique in the file).
    pub id: u32,
    /// Any name (written as the id in decimal; not read).
    #[serde(default)]
    pub name: String,
}

/// One detection of a COCO results file (a JSON array of these).
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct CocoResult {
    /// The COCO id of its image.
    pub image_id: u64,
    /// Its predicted category.
    pub category_id: u32,
    /// `[x, y, w, h]`, absolute pixels, `w, h ≥ 0`.
    pub bbox: [f64; 4],
    /// Confidence in [0, 1].
    pub score: f64,
}

/// The relation file: the GT graph and the predicted edge probabilities of each image.
#[derive(Serialize, Deserialize, Clone, Debug, Default, PartialEq)]
pub struct CocoRelations {
    /// One entry per image (an image with at most one annotation and at most one detection
    /// may be left out).
    pub images: Vec<CocoImageRelations>,
}

/// The relations of one image.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct CocoImageRelations {
    /// The COCO image id.
    pub image_id: u64,
    /// The record's subset, if any.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub subset: Option<String>,
    /// Every annotation of the image, once each: the order of the GT objects.
    pub gt_annotation_ids: Vec<u64>,
    /// `gt_graph[i][j] = 1`: annotation i is blocked by annotation j (j lies on i),
    /// in the order of `gt_annotation_ids`. n×n, entries 0/1.
    pub gt_graph: Vec<Vec<u8>>,
    /// `pred_graph[i][j]`: probability that detection i is blocked by detection j, with
    /// the image's detections in their order in the results file. m×m, in [0, 1].
    pub pred_graph: Vec<Vec<f64>>,
}

/// The three files of an export, as [`to_coco`] makes them.
#[derive(Serialize, Deserialize, Clone, Debug, Default, PartialEq)]
pub struct CocoExport {
    /// The COCO ground truth (`annotations.json`).
    pub annotations: CocoGroundTruth,
    /// The COCO results (`results.json`).
    pub results: Vec<CocoResult>,
    /// The relation file (`relations.json`).
    pub relations: CocoRelations,
}

/// The COCO files of `records`: image ids 1, 2, … in record order, annotation ids 1, 2, …
/// in record and box order, every prediction slot as one result, the categories of every
/// GT and predicted label. Records are expected to be valid ([`ImageRecord::validate`]).
pub fn to_coco<'a>(records: impl IntoIterator<Item = &'a ImageRecord>) -> CocoExport {
    let mut export = CocoExport::default();
    for record in records {
        export.push(record);
    }
    export
}

impl CocoExport {
    /// Appends one record, as [`to_coco`] does. The image size written is the smallest
    /// that holds every box (at least 1×1): records carry no image size.
    pub fn push(&mut self, record: &ImageRecord) {
        let image_id = self.annotations.images.len() as u64 + 1;
        let (gt, pred) = (&record.gt, &record.pred);
        let (mut width, mut height) = (1.0f64, 1.0f64);
        for b in gt.boxes.iter().chain(&pred.boxes) {
            width = width.max(b[2]);
            height = height.max(b[3]);
        }
        self.annotations.images.push(CocoImage {
            id: image_id,
            file_name: record.image_id.clone(),
            width: width.ceil() as u32,
            height: height.ceil() as u32,
        });
        let mut gt_annotation_ids = Vec::with_capacity(gt.boxes.len());
        for (b, &label) in gt.boxes.iter().zip(&gt.labels) {
            let id = self.annotations.annotations.len() as u64 + 1;
            let bbox = to_xywh(b);
            self.annotations.annotations.push(CocoAnnotation {
                id,
                image_id,
                category_id: label,
                bbox,
                area: bbox[2] * bbox[3],
                iscrowd: 0,
            });
            gt_annotation_ids.push(id);
            self.add_category(label);
        }
        for ((b, &label), &score) in pred.boxes.iter().zip(&pred.labels).zip(&pred.scores) {
            self.results.push(CocoResult {
                image_id,
                category_id: label,
                bbox: to_xywh(b),
                score,
            });
            self.add_category(label);
        }
        self.relations.images.push(CocoImageRelations {
            image_id,
            subset: record.subset.clone(),
            gt_annotation_ids,
            gt_graph: gt.graph.clone(),
            pred_graph: pred.graph.clone(),
        });
    }

    /// The records these files hold, checked as [`read_coco`] checks them; errors name the
    /// files by their export names ([`ANNOTATIONS_FILE`], …).
    pub fn to_records(&self) -> Result<Vec<ImageRecord>, MetricsError> {
        let files = Files {
            gt: Path::new(ANNOTATIONS_FILE),
            dt: Path::new(RESULTS_FILE),
            rel: Path::new(RELATIONS_FILE),
        };
        records(&self.annotations, &self.results, &self.relations, &files)
    }

    fn add_category(&mut self, id: u32) {
        let categories = &mut self.annotations.categories;
        if let Err(at) = categories.binary_search_by_key(&id, |c| c.id) {
            let name = id.to_string();
            categories.insert(at, CocoCategory { id, name });
        }
    }
}

/// Reads a COCO ground-truth file, a COCO results file and a relation file into one record
/// per image of the ground truth, in its order. Every problem is a [`MetricsError`] naming
/// the file and the entry (`results.json [17]`, `gt.json annotations[3]`, indices from 0).
pub fn read_coco(gt: &Path, dt: &Path, relations: &Path) -> Result<Vec<ImageRecord>, MetricsError> {
    let coco_gt: CocoGroundTruth = read_json(gt)?;
    let results: Vec<CocoResult> = read_json(dt)?;
    let rel: CocoRelations = read_json(relations)?;
    let files = Files {
        gt,
        dt,
        rel: relations,
    };
    records(&coco_gt, &results, &rel, &files)
}

/// Scores the records of three COCO files ([`read_coco`]) as [`crate::evaluate_jsonl`]
/// scores a JSONL file.
pub fn evaluate_coco(
    gt: &Path,
    dt: &Path,
    relations: &Path,
    cfg: &EvalConfig,
) -> Result<Report, MetricsError> {
    let mut evaluator = Evaluator::new(cfg.clone());
    for record in read_coco(gt, dt, relations)? {
        evaluator.add(&record)?;
    }
    evaluator.finish()
}

mod read;

use read::{read_json, records, to_xywh, Files};
