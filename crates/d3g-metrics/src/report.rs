//! The evaluation report: every metric per subset and overall (the layout of the paper's
//! Table III), serde-serializable, with a plain-text table ([`Report::to_table`]).
//!
//! All values are fractions in [0, 1]; `None` (JSON `null`) marks a metric that is
//! undefined for the group, with the reason in `notes`.

use std::fmt::Write as _;

use serde::{Deserialize, Serialize};

use crate::config::{EvalConfig, Protocol};

/// The result of one evaluation.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Report {
    /// The protocol used.
    pub protocol: Protocol,
    /// Every setting used.
    pub config: EvalConfig,
    /// One group per `"subset"` value: easy, medium, hard, real first (Table III order),
    /// then other names in order of first appearance (empty without subsets).
    pub subsets: Vec<GroupReport>,
    /// All images together.
    pub overall: GroupReport,
}

/// The metrics of one group of images.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct GroupReport {
    /// Subset name, or `"overall"`.
    pub name: String,
    /// Number of images.
    pub images: u64,
    /// Number of GT boxes.
    pub gt_objects: u64,
    /// Number of GT relation triplets.
    pub gt_relations: u64,
    /// Number of prediction slots.
    pub predictions: u64,
    /// COCO mAP@[0.50:0.95] (torchmetrics `map`).
    pub map: Option<f64>,
    /// COCO AP at IoU 0.50 (`map_50`, 101-point).
    pub map_50: Option<f64>,
    /// COCO AP at IoU 0.75 (`map_75`).
    pub map_75: Option<f64>,
    /// PascalVOC mAP@0.5, VOC07 11-point.
    pub voc07_map_50: Option<f64>,
    /// PascalVOC mAP@0.5, all-point (VOC2010+).
    pub voc_map_50: Option<f64>,
    /// AP_rel (`w_rel_mAP`), the paper's relationship metric.
    pub ap_rel: Option<f64>,
    /// Phrase AP (`w_phr_mAP`).
    pub phrase_ap: Option<f64>,
    /// R@K (`microR@50` with the default K).
    pub recall_at_k: Option<f64>,
    /// `0.4·AP_rel + 0.4·phrase AP + 0.2·R@K`.
    pub score: Option<f64>,
    /// Object-pair recall (VMRN OR).
    pub or: Option<f64>,
    /// Object-pair precision (VMRN OP).
    pub op: Option<f64>,
    /// Image accuracy (VMRN IA).
    pub ia: Option<f64>,
    /// Number of images entering OR/OP/IA (those with ≥ 2 GT objects).
    pub vmrn_images: u64,
    /// Per-class detection AP, by ascending label.
    pub per_class: Vec<ClassReport>,
    /// The AP_rel precision–recall points, one per ranked candidate (not interpolated).
    pub ap_rel_curve: Vec<PrPoint>,
    /// Why a metric is undefined, if one is.
    pub notes: Vec<String>,
}

/// Detection AP of one class.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ClassReport {
    /// The class label.
    pub label: u32,
    /// Number of GT boxes of this class.
    pub gt_objects: u64,
    /// Number of its detections COCO evaluates (≤ 100 per image).
    pub predictions: u64,
    /// COCO AP@[0.50:0.95]; `None` for a class without GT.
    pub map: Option<f64>,
    /// COCO AP@0.50.
    pub map_50: Option<f64>,
    /// COCO AP@0.75.
    pub map_75: Option<f64>,
    /// VOC07 11-point AP@0.5.
    pub voc07_ap_50: Option<f64>,
    /// All-point VOC AP@0.5.
    pub voc_ap_50: Option<f64>,
}

impl ClassReport {
    pub(crate) fn empty(label: u32) -> Self {
        Self {
            label,
            gt_objects: 0,
            predictions: 0,
            map: None,
            map_50: None,
            map_75: None,
            voc07_ap_50: None,
            voc_ap_50: None,
        }
    }
}

/// One point of a precision–recall curve.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct PrPoint {
    /// Recall after this candidate.
    pub recall: f64,
    /// Precision after this candidate.
    pub precision: f64,
}

impl Report {
    /// The group called `name` (a subset, or `"overall"`).
    pub fn group(&self, name: &str) -> Option<&GroupReport> {
        self.subsets
            .iter()
            .chain(std::iter::once(&self.overall))
            .find(|g| g.name == name)
    }

    /// A plain-text table: one row per subset and one for all images; values in percent,
    /// `-` where undefined; then the settings and any notes.
    pub fn to_table(&self) -> String {
        let k = self.config.recall_k;
        let header = [
            "subset".to_string(),
            "images".into(),
            "mAP".into(),
            "mAP50".into(),
            "mAP75".into(),
            "VOC07".into(),
            "AP_rel".into(),
            "AP_phr".into(),
            format!("R@{k}"),
            "OR".into(),
            "OP".into(),
            "IA".into(),
            "score".into(),
        ];
        let pct = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{:.2}", 100.0 * v));
        let rows: Vec<Vec<String>> = self
            .subsets
            .iter()
            .chain(std::iter::once(&self.overall))
            .map(|g| {
                vec![
                    g.name.clone(),
                    g.images.to_string(),
                    pct(g.map),
                    pct(g.map_50),
                    pct(g.map_75),
                    pct(g.voc07_map_50),
                    pct(g.ap_rel),
                    pct(g.phrase_ap),
                    pct(g.recall_at_k),
                    pct(g.or),
                    pct(g.op),
                    pct(g.ia),
                    pct(g.score),
                ]
            })
            .collect();
        let widths: Vec<usize> = (0..header.len())
            .map(|c| {
                rows.iter()
                    .map(|r| r[c].len())
                    .chain([header[c].len()])
                    .max()
                    .unwrap_or(0)
            })
            .collect();
        let line = |cells: &[String]| -> String {
            let mut s = String::new();
            for (c, cell) in cells.iter().enumerate() {
                if c == 0 {
                    let _ = write!(s, "{cell:<w$}", w = widths[c]);
                } else {
                    let _ = write!(s, "  {cell:>w$}", w = widths[c]);
                }
            }
            s.push('\n');
            s
        };
        let protocol = match self.protocol {
            Protocol::D3g => "d3g (the released D3G evaluation, reference quirks kept)",
            Protocol::Clean => "clean (reference defects fixed)",
        };
        let mut out = format!("protocol: {protocol}\n");
        out.push_str(&line(&header));
        let total: usize = widths.iter().sum::<usize>() + 2 * (widths.len() - 1);
        out.push_str(&"-".repeat(total));
        out.push('\n');
        for (i, r) in rows.iter().enumerate() {
            if i + 1 == rows.len() && rows.len() > 1 {
                out.push_str(&"-".repeat(total));
                out.push('\n');
            }
            out.push_str(&line(r));
        }
        let _ = writeln!(
            out,
            "values in %; OR/OP/IA: score > {}, {} image(s) with >= 2 GT objects; classless: {}",
            self.config.score_thresh,
            self.overall.vmrn_images,
            if self.config.classless { "yes" } else { "no" },
        );
        for g in self.subsets.iter().chain(std::iter::once(&self.overall)) {
            for n in &g.notes {
                let _ = writeln!(out, "note ({}): {n}", g.name);
            }
        }
        out
    }
}
