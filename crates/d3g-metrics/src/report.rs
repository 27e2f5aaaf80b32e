//! The evaluation report: every metric per subset and overall (the layout of the paper's
//! Table III), serde-serializable, with a plain-text table ([`Report::to_table`]).
//!
//! All values are fractions in [0, 1]; `None` (JSON `null`) marks a metric that is
//! undefined for the group, with the reason in `notes` (for the relation-quality metrics,
//! `edge_*`, `direction_accuracy` and `oracle_ap_rel`, and for the `accuracy` of the class
//! confusion, the reason is a zero sample count, reported next to them).

use std::fmt::Write as _;

use serde::{Deserialize, Serialize};

use crate::config::{EvalConfig, Protocol};
use crate::confusion::ClassConfusion;

/// How many confusions [`Report::to_table`] lists per group.
const TOP_CONFUSIONS: usize = 5;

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
    /// The COCO precision–recall curve at IoU 0.5: one point per recall threshold (101),
    /// the interpolated precision there averaged over the classes with GT (pycocotools
    /// `precision[0, :, k, 0, -1]` averaged over k, −1 rows left out). Its mean precision is
    /// `map_50` up to rounding. Empty without GT object (and in reports written without it).
    #[serde(default)]
    pub map_50_curve: Vec<PrPoint>,
    /// Why a metric is undefined, if one is.
    pub notes: Vec<String>,
    /// Relation quality on matched detections: average precision (non-interpolated, tied
    /// scores as one block) of the edge probabilities of every ordered pair of predictions
    /// matched to GT objects, against the GT edges between those objects. `None` without a
    /// GT edge among the pairs. See [`crate::relation_quality`].
    #[serde(default)]
    pub edge_ap: Option<f64>,
    /// ROC AUC of the same samples (ties count ½); `None` without a GT edge or without a
    /// non-edge among the pairs.
    #[serde(default)]
    pub edge_auc: Option<f64>,
    /// Precision of the matched pairs' edges at `edge_thresh` (p > threshold); `None` when
    /// no edge is predicted among them.
    #[serde(default)]
    pub edge_precision: Option<f64>,
    /// Recall of the GT edges between matched predictions at `edge_thresh`; `None` without
    /// a GT edge among the pairs.
    #[serde(default)]
    pub edge_recall: Option<f64>,
    /// `2·TP / (2·TP + FP + FN)` of the matched pairs' edges; `None` when 0/0.
    #[serde(default)]
    pub edge_f1: Option<f64>,
    /// Fraction of the one-way GT relations between matched predictions whose direction
    /// the prediction gets right (`p[a][b] > p[b][a]` when a is blocked by b; ties wrong);
    /// `None` without such a pair.
    #[serde(default)]
    pub direction_accuracy: Option<f64>,
    /// AP_rel of the protocol with each predicted graph replaced by the GT graph between
    /// matched predictions (0 for pairs involving an unmatched one): the AP_rel a perfect
    /// relation head would reach on these detections. `None` without GT relation.
    #[serde(default)]
    pub oracle_ap_rel: Option<f64>,
    /// Number of predictions matched one-to-one to a GT object (same label, IoU > 0.5).
    #[serde(default)]
    pub matched_objects: u64,
    /// Number of ordered pairs of matched predictions (the samples of `edge_*`).
    #[serde(default)]
    pub matched_pairs: u64,
    /// Number of those pairs that are GT edges (the positives of `edge_*`).
    #[serde(default)]
    pub matched_edges: u64,
    /// Number of unordered matched pairs with a one-way GT relation (the samples of
    /// `direction_accuracy`).
    #[serde(default)]
    pub direction_pairs: u64,
    /// Class confusion of the localised objects: predictions with score > `score_thresh`
    /// matched to GT objects by IoU > 0.5 alone, labels ignored, counted by GT label and
    /// predicted label. See [`crate::confusion`]. Empty in reports written without it.
    #[serde(default)]
    pub confusion: ClassConfusion,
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
    /// Recall after this candidate (AP_rel), or the recall threshold (mAP@50).
    pub recall: f64,
    /// Precision after this candidate (AP_rel), or the interpolated precision at the
    /// threshold (mAP@50).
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
    /// `-` where undefined; then the settings, the relation-quality table (one row per
    /// metric, one column per group), the class confusion of each group (label accuracy of
    /// the localised objects and the most frequent confusions) and any notes.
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
        out.push('\n');
        out.push_str(&self.relation_quality_table());
        out.push('\n');
        out.push_str(&self.confusion_section());
        for g in self.subsets.iter().chain(std::iter::once(&self.overall)) {
            for n in &g.notes {
                let _ = writeln!(out, "note ({}): {n}", g.name);
            }
        }
        out
    }

    /// The class-confusion section of [`Report::to_table`]: a header line, then per group
    /// (subsets, then overall) its label accuracy with the counts, and its most frequent
    /// confusions. The lines are indented, so that only the main table has a line starting
    /// with a group name.
    fn confusion_section(&self) -> String {
        let mut out = format!(
            "class confusion: predictions with score > {} matched to GT objects by IoU > {} \
             alone (labels ignored, one-to-one by score)\n",
            self.config.score_thresh,
            crate::relation_quality::MATCH_IOU,
        );
        for g in self.subsets.iter().chain(std::iter::once(&self.overall)) {
            let c = &g.confusion;
            let accuracy = c
                .accuracy
                .map_or("-".to_string(), |v| format!("{:.2} %", 100.0 * v));
            let _ = writeln!(
                out,
                "  {}: label accuracy of localised objects: {accuracy} (matched {}, missed {})",
                g.name,
                c.matched,
                c.missed_total(),
            );
            let top = c.top_confusions(TOP_CONFUSIONS);
            let listed = if top.is_empty() {
                "none".to_string()
            } else {
                top.iter()
                    .map(|(gt, pred, n)| format!("{gt} as {pred}: {n}"))
                    .collect::<Vec<_>>()
                    .join(", ")
            };
            let _ = writeln!(
                out,
                "    top confusions (GT label as predicted label: count): {listed}"
            );
            if c.recall_by_size.iter().any(|b| b.gt > 0) {
                let bins = c
                    .recall_by_size
                    .iter()
                    .filter(|b| b.gt > 0)
                    .map(|b| {
                        let range = match b.max_px {
                            Some(max) if b.min_px == 0.0 => format!("<{max}"),
                            Some(max) => format!("{}-{max}", b.min_px),
                            None => format!(">={}", b.min_px),
                        };
                        let found = b
                            .recall()
                            .map_or("-".to_string(), |v| format!("{:.0} %", 100.0 * v));
                        format!("{range}: {found} of {}", b.gt)
                    })
                    .collect::<Vec<_>>()
                    .join(", ");
                let _ = writeln!(
                    out,
                    "    found (any label) by GT size, sqrt(w*h) in px: {bins}"
                );
            }
        }
        out
    }

    /// The relation-quality table of [`Report::to_table`]: one row per metric, one column
    /// per group (subsets, then overall), then a line saying what the rows are.
    fn relation_quality_table(&self) -> String {
        let groups: Vec<&GroupReport> = self
            .subsets
            .iter()
            .chain(std::iter::once(&self.overall))
            .collect();
        fn pct(v: Option<f64>) -> String {
            v.map_or("-".to_string(), |v| format!("{:.2}", 100.0 * v))
        }
        type Cell = fn(&GroupReport) -> String;
        let metrics: [(&str, Cell); 11] = [
            ("edge AP", |g| pct(g.edge_ap)),
            ("edge AUC", |g| pct(g.edge_auc)),
            ("edge P", |g| pct(g.edge_precision)),
            ("edge R", |g| pct(g.edge_recall)),
            ("edge F1", |g| pct(g.edge_f1)),
            ("direction", |g| pct(g.direction_accuracy)),
            ("oracle AP_rel", |g| pct(g.oracle_ap_rel)),
            ("matched objects", |g| g.matched_objects.to_string()),
            ("matched pairs", |g| g.matched_pairs.to_string()),
            ("matched edges", |g| g.matched_edges.to_string()),
            ("one-way pairs", |g| g.direction_pairs.to_string()),
        ];
        let mut rows: Vec<Vec<String>> = Vec::with_capacity(metrics.len() + 1);
        rows.push(
            std::iter::once("relations".to_string())
                .chain(groups.iter().map(|g| g.name.clone()))
                .collect(),
        );
        for (name, cell) in metrics {
            rows.push(
                std::iter::once(name.to_string())
                    .chain(groups.iter().map(|g| cell(g)))
                    .collect(),
            );
        }
        let widths: Vec<usize> = (0..=groups.len())
            .map(|c| rows.iter().map(|r| r[c].len()).max().unwrap_or(0))
            .collect();
        let mut out = String::new();
        for (i, r) in rows.iter().enumerate() {
            for (c, cell) in r.iter().enumerate() {
                if c == 0 {
                    let _ = write!(out, "{cell:<w$}", w = widths[c]);
                } else {
                    let _ = write!(out, "  {cell:>w$}", w = widths[c]);
                }
            }
            out.push('\n');
            if i == 0 {
                let total: usize = widths.iter().sum::<usize>() + 2 * (widths.len() - 1);
                out.push_str(&"-".repeat(total));
                out.push('\n');
            }
        }
        let _ = writeln!(
            out,
            "relations: pairs of predictions matched to GT objects (same label, IoU > {}, \
             one-to-one by score); edge at p > {}\n\
             oracle AP_rel: AP_rel with the GT graph between them; '-': no sample \
             (docs/metrics.md)",
            crate::relation_quality::MATCH_IOU,
            self.config.edge_thresh,
        );
        out
    }
}
