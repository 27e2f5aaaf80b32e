//! Evaluation of visual manipulation relationship reasoning, as in D3G ("A Modern Take on
//! Visual Relationship Reasoning for Grasp Planning", Rabino & Tommasi 2024): detection
//! (COCO mAP, PascalVOC mAP@0.5), relationships (AP_rel, phrase AP, R@50) and the VMRN
//! metrics (OR, OP, IA), per subset and overall; and the relation quality on matched
//! detections (edge AP / AUC / P / R / F1, direction accuracy, oracle AP_rel, see
//! [`relation_quality`]), which tells the relation head's errors from the detector's; and
//! the class confusion of localised objects ([`confusion`]), which tells a detector that
//! names objects wrong from one that misses them.
//!
//! Two protocols ([`Protocol`]): `d3g` reproduces the released reference evaluation number
//! for number, quirks included; `clean` fixes its defects. docs/metrics.md lists every
//! metric's definition and every difference between the two.
//!
//! Input is the JSON Lines interchange format, one [`ImageRecord`] per line
//! ([`evaluate_jsonl`], or [`read_jsonl`] then [`JsonlRecords::evaluate`]), or records
//! handed one at a time to an [`Evaluator`]. This crate
//! has no dependency on the rest of d3g (or on candle).
//!
//! # Example
//!
//! ```
//! use d3g_metrics::{EvalConfig, Evaluator, GroundTruth, ImageRecord, Prediction, Protocol};
//!
//! // Two objects; object 0 is blocked by object 1 (1 lies on 0). A perfect prediction.
//! let boxes = vec![[0.0, 0.0, 100.0, 100.0], [50.0, 50.0, 150.0, 150.0]];
//! let record = ImageRecord {
//!     image_id: "scene0/view0".into(),
//!     subset: Some("easy".into()),
//!     gt: GroundTruth { boxes: boxes.clone(), labels: vec![3, 7], graph: vec![vec![0, 1], vec![0, 0]] },
//!     pred: Prediction {
//!         boxes,
//!         labels: vec![3, 7],
//!         scores: vec![0.9, 0.8],
//!         graph: vec![vec![0.0, 0.97], vec![0.01, 0.0]],
//!     },
//! };
//! let mut evaluator = Evaluator::new(EvalConfig::new(Protocol::D3g));
//! evaluator.add(&record)?;
//! let report = evaluator.finish()?;
//! assert!(report.overall.map.unwrap() > 0.999_999); // pycocotools: 1 − 2.2e−16
//! assert!(report.overall.ap_rel.unwrap() > 0.999_999);
//! assert_eq!(report.group("easy").unwrap().or, Some(1.0));
//! println!("{}", report.to_table());
//! # Ok::<(), d3g_metrics::MetricsError>(())
//! ```
#![deny(missing_docs)]

pub mod boxes;
mod by_label;
pub mod coco;
pub mod coco_format;
mod config;
pub mod confusion;
mod error;
mod evaluator;
mod jsonl;
mod label_map;
mod pooled;
mod record;
pub mod relation;
pub mod relation_quality;
mod report;
mod tally;
#[cfg(test)]
mod testutil;
pub mod vmrn;
pub mod voc;

pub use config::{EvalConfig, Protocol};
pub use confusion::ClassConfusion;
pub use error::{FieldError, MetricsError};
pub use evaluator::Evaluator;
pub use jsonl::{
    evaluate_jsonl, evaluate_jsonl_with, evaluate_reader, evaluate_reader_with, read_jsonl,
    JsonlRecords,
};
pub use record::{GroundTruth, ImageRecord, Prediction};
pub use report::{ClassReport, GroupReport, PrPoint, Report};
