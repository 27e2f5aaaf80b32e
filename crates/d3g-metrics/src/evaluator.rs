//! The streaming evaluator: [`Evaluator::add`] scores one image at a time and keeps only
//! what the dataset-level metrics need; [`Evaluator::finish`] pools it into a [`Report`].
//!
//! Kept per image (nothing else survives `add`):
//! * COCO: per category, the score and a 10-bit TP mask of each of its ≤ 100 detections;
//! * VOC: the score and TP flag of each prediction;
//! * AP_rel and phrase AP: the score and TP flag of each ranked "rel" candidate (≤ 50 per
//!   image under `d3g`; every predicted triplet, or `rel_top_k`, under `clean`);
//! * R@K, OR, OP, IA and the counts: running sums (constant memory);
//! * relation quality: the score and GT edge of each ordered pair of predictions matched to
//!   GT objects, and the ranked candidates of the oracle graph (as for AP_rel);
//! * class confusion: one count per (GT label, predicted label) pair seen and one per GT
//!   label (constant in the number of images).

use std::collections::{BTreeMap, HashMap};

use crate::coco::{self, CocoThresholds};
use crate::config::{EvalConfig, Protocol};
use crate::confusion::ConfusionCounts;
use crate::error::MetricsError;
use crate::record::ImageRecord;
use crate::relation::{self, Candidate, MatchMode, Side, Triplet};
use crate::relation_quality::{self, EdgePair};
use crate::report::{ClassReport, GroupReport, PrPoint, Report};
use crate::vmrn::{self, VmrnImage, VmrnTotals};
use crate::voc;

/// One scored detection or candidate, with the keys that reproduce the reference's pooled
/// order: score descending, then image order, then rank within the image.
#[derive(Clone, Copy, Debug)]
struct Entry {
    score: f64,
    img: u32,
    rank: u32,
    /// TP flags: bit t for COCO threshold t; bit 0 elsewhere.
    tp: u16,
}

fn sort_entries(v: &mut [Entry]) {
    v.sort_unstable_by(|a, b| {
        b.score
            .total_cmp(&a.score)
            .then(a.img.cmp(&b.img))
            .then(a.rank.cmp(&b.rank))
    });
}

#[derive(Debug, Default)]
struct ClassAcc {
    npos: usize,
    entries: Vec<Entry>,
}

/// What one subset (or the records without subset) accumulates.
#[derive(Debug, Default)]
struct Bucket {
    images: u64,
    gt_objects: u64,
    predictions: u64,
    gt_relations: u64,
    coco: BTreeMap<u32, ClassAcc>,
    voc: BTreeMap<u32, ClassAcc>,
    rel: Vec<Entry>,
    phr: Vec<Entry>,
    recall_hits: u64,
    vmrn: VmrnTotals,
    matched_objects: u64,
    edge_pairs: Vec<EdgePair>,
    one_way: u64,
    one_way_correct: u64,
    oracle_rel: Vec<Entry>,
    confusion: ConfusionCounts,
}

impl Bucket {
    fn merge(&mut self, o: Bucket) {
        self.images += o.images;
        self.gt_objects += o.gt_objects;
        self.predictions += o.predictions;
        self.gt_relations += o.gt_relations;
        for (into, from) in [(&mut self.coco, o.coco), (&mut self.voc, o.voc)] {
            for (label, acc) in from {
                let e = into.entry(label).or_default();
                e.npos += acc.npos;
                e.entries.extend(acc.entries);
            }
        }
        self.rel.extend(o.rel);
        self.phr.extend(o.phr);
        self.recall_hits += o.recall_hits;
        self.vmrn.merge(&o.vmrn);
        self.matched_objects += o.matched_objects;
        self.edge_pairs.extend(o.edge_pairs);
        self.one_way += o.one_way;
        self.one_way_correct += o.one_way_correct;
        self.oracle_rel.extend(o.oracle_rel);
        self.confusion.merge(&o.confusion);
    }
}

/// Scores images one at a time. See the crate documentation for an example.
#[derive(Debug)]
pub struct Evaluator {
    cfg: EvalConfig,
    cfg_problem: Option<(&'static str, String)>,
    thresholds: CocoThresholds,
    images: u32,
    subsets: Vec<String>,
    subset_index: HashMap<String, usize>,
    /// `buckets[0]`: records without subset; `buckets[i + 1]`: `subsets[i]`.
    buckets: Vec<Bucket>,
    /// Where each `image_id` added so far was given (`record 3`, `preds.jsonl line 7`).
    first_seen: HashMap<String, String>,
}

impl Evaluator {
    /// A new evaluator. An invalid `cfg` is reported by the first `add` or by `finish`.
    pub fn new(cfg: EvalConfig) -> Self {
        let cfg_problem = match cfg.validate() {
            Err(MetricsError::Config { field, problem }) => Some((field, problem)),
            _ => None,
        };
        let thresholds = match cfg.protocol {
            Protocol::D3g => CocoThresholds::torchmetrics(),
            Protocol::Clean => CocoThresholds::pycocotools(),
        };
        Self {
            cfg,
            cfg_problem,
            thresholds,
            images: 0,
            subsets: Vec::new(),
            subset_index: HashMap::new(),
            buckets: vec![Bucket::default()],
            first_seen: HashMap::new(),
        }
    }

    /// The settings in use.
    pub fn config(&self) -> &EvalConfig {
        &self.cfg
    }

    /// Number of images added so far.
    pub fn len(&self) -> usize {
        self.images as usize
    }

    /// Whether no image was added yet.
    pub fn is_empty(&self) -> bool {
        self.images == 0
    }

    /// Validates and scores one image. Errors name the record (`record <n>`, the first
    /// being `record 1`) and the field. An `image_id` added before is refused with
    /// [`MetricsError::DuplicateImage`]; a refused record changes nothing.
    pub fn add(&mut self, record: &ImageRecord) -> Result<(), MetricsError> {
        let n = self.images as usize + 1;
        self.add_at(record, &|| format!("record {n}"))
    }

    /// As [`Evaluator::add`], with the location (e.g. `"preds.jsonl line 7"`) used in errors.
    pub(crate) fn add_at(
        &mut self,
        record: &ImageRecord,
        location: &dyn Fn() -> String,
    ) -> Result<(), MetricsError> {
        self.check_config()?;
        record.validate().map_err(|e| MetricsError::InvalidRecord {
            location: location(),
            image_id: record.image_id.clone(),
            field: e.field,
            problem: e.problem,
        })?;
        // Scoring one image twice would count its objects and relations twice.
        if let Some(first) = self.first_seen.get(&record.image_id) {
            return Err(MetricsError::DuplicateImage {
                location: location(),
                image_id: record.image_id.clone(),
                first: first.clone(),
            });
        }
        self.first_seen.insert(record.image_id.clone(), location());
        let bucket = match &record.subset {
            None => 0,
            Some(name) => match self.subset_index.get(name) {
                Some(&i) => i,
                None => {
                    self.subsets.push(name.clone());
                    self.buckets.push(Bucket::default());
                    let i = self.buckets.len() - 1;
                    self.subset_index.insert(name.clone(), i);
                    i
                }
            },
        };
        let img = self.images;
        self.images += 1;
        score_image(
            &self.cfg,
            &self.thresholds,
            record,
            img,
            &mut self.buckets[bucket],
        );
        Ok(())
    }

    fn check_config(&self) -> Result<(), MetricsError> {
        match &self.cfg_problem {
            Some((field, problem)) => Err(MetricsError::Config {
                field,
                problem: problem.clone(),
            }),
            None => Ok(()),
        }
    }

    /// Pools everything into the report: one group per subset and the overall group.
    /// Subsets come in the paper's Table III order (easy, medium, hard, real), then any
    /// other names in order of first appearance.
    pub fn finish(self) -> Result<Report, MetricsError> {
        self.check_config()?;
        if self.images == 0 {
            return Err(MetricsError::NoImages);
        }
        let mut buckets = self.buckets;
        let mut subsets = Vec::with_capacity(self.subsets.len());
        for (name, bucket) in self.subsets.iter().zip(buckets.iter_mut().skip(1)) {
            subsets.push(group_report(name, bucket, &self.cfg, &self.thresholds));
        }
        // Stable: names outside the table keep their order of first appearance.
        subsets.sort_by_key(|g| table_rank(&g.name));
        let mut all = Bucket::default();
        for b in buckets {
            all.merge(b);
        }
        let overall = group_report("overall", &mut all, &self.cfg, &self.thresholds);
        Ok(Report {
            protocol: self.cfg.protocol,
            config: self.cfg,
            subsets,
            overall,
        })
    }
}

/// Position of a subset name in the paper's Table III (unknown names after them).
fn table_rank(name: &str) -> usize {
    ["easy", "medium", "hard", "real"]
        .iter()
        .position(|known| name.eq_ignore_ascii_case(known))
        .unwrap_or(4)
}

/// Every per-image computation of one record, appended to `b`.
fn score_image(cfg: &EvalConfig, thr: &CocoThresholds, r: &ImageRecord, img: u32, b: &mut Bucket) {
    let zeros_gt;
    let zeros_pred;
    let (gt_labels, pred_labels): (&[u32], &[u32]) = if cfg.classless {
        zeros_gt = vec![0u32; r.gt.labels.len()];
        zeros_pred = vec![0u32; r.pred.labels.len()];
        (&zeros_gt, &zeros_pred)
    } else {
        (&r.gt.labels, &r.pred.labels)
    };
    let (gt, pred) = (&r.gt, &r.pred);
    b.images += 1;
    b.gt_objects += gt.boxes.len() as u64;
    b.predictions += pred.boxes.len() as u64;

    let f32_inputs = cfg.protocol == Protocol::D3g;
    for cat in coco::evaluate_image(
        &gt.boxes,
        gt_labels,
        &pred.boxes,
        pred_labels,
        &pred.scores,
        &thr.iou,
        f32_inputs,
    ) {
        let acc = b.coco.entry(cat.label).or_default();
        acc.npos += cat.npig;
        acc.entries
            .extend(cat.dets.iter().enumerate().map(|(rank, d)| Entry {
                score: d.score,
                img,
                rank: rank as u32,
                tp: d.tp,
            }));
    }

    let mut labels: Vec<u32> = gt_labels.iter().chain(pred_labels).copied().collect();
    labels.sort_unstable();
    labels.dedup();
    for label in labels {
        let acc = b.voc.entry(label).or_default();
        acc.npos += gt_labels.iter().filter(|l| **l == label).count();
        let m = voc::match_image_class(
            &gt.boxes,
            gt_labels,
            &pred.boxes,
            pred_labels,
            &pred.scores,
            label,
        );
        acc.entries
            .extend(m.iter().enumerate().map(|(rank, (score, tp))| Entry {
                score: *score,
                img,
                rank: rank as u32,
                tp: u16::from(*tp),
            }));
    }

    let gts = relation::gt_triplets(&gt.graph);
    b.gt_relations += gts.len() as u64;
    let cands = ranked_candidates(cfg, &pred.graph, &pred.scores);
    let pside = Side {
        boxes: &pred.boxes,
        labels: pred_labels,
    };
    let gside = Side {
        boxes: &gt.boxes,
        labels: gt_labels,
    };
    for (mode, out) in [
        (MatchMode::Relationship, &mut b.rel),
        (MatchMode::Phrase, &mut b.phr),
    ] {
        out.extend(matched_entries(cfg, &cands, pside, &gts, gside, mode, img));
    }
    b.recall_hits +=
        relation::recall_hits(&cands, cfg.recall_k, pside, &gts, gside, cfg.protocol) as u64;

    // Relation quality on the detections that found a GT object.
    let matches = relation_quality::match_detections(
        &gt.boxes,
        gt_labels,
        &pred.boxes,
        pred_labels,
        &pred.scores,
    );
    let q = relation_quality::image_pairs(&matches, &gt.graph, &pred.graph);
    b.matched_objects += q.matched;
    b.edge_pairs.extend(q.pairs);
    b.one_way += q.one_way;
    b.one_way_correct += q.one_way_correct;
    // The oracle graph goes through the very AP_rel path of the real prediction above.
    let oracle = relation_quality::oracle_graph(&matches, &gt.graph);
    let oracle_cands = ranked_candidates(cfg, &oracle, &pred.scores);
    b.oracle_rel.extend(matched_entries(
        cfg,
        &oracle_cands,
        pside,
        &gts,
        gside,
        MatchMode::Relationship,
        img,
    ));

    // Class confusion: labels ignored by the matching, counted afterwards.
    b.confusion.add_image(
        &gt.boxes,
        gt_labels,
        &pred.boxes,
        pred_labels,
        &pred.scores,
        cfg.score_thresh,
    );

    let vimg = VmrnImage {
        gt_boxes: &gt.boxes,
        gt_labels,
        gt_graph: &gt.graph,
        pred_boxes: &pred.boxes,
        pred_labels,
        pred_scores: &pred.scores,
        pred_graph: &pred.graph,
    };
    if let Some(c) = vmrn::image_counts(&vimg, cfg.score_thresh, cfg.edge_thresh, cfg.protocol) {
        b.vmrn.add(&c);
    }
}

/// One image's AP_rel candidates of a predicted graph: its triplets, ranked and cut as the
/// protocol says.
fn ranked_candidates(cfg: &EvalConfig, graph: &[Vec<f64>], scores: &[f64]) -> Vec<Candidate> {
    let triplets: Vec<(Triplet, f64)> =
        relation::pred_triplets(graph, cfg.edge_thresh, cfg.protocol);
    relation::rank_candidates(
        &triplets,
        scores,
        cfg.protocol,
        cfg.rel_top_k,
        cfg.rank_by_edge_prob,
    )
}

/// The candidates matched against the GT triplets of their image, as pooled entries.
fn matched_entries(
    cfg: &EvalConfig,
    cands: &[Candidate],
    pside: Side<'_>,
    gts: &[Triplet],
    gside: Side<'_>,
    mode: MatchMode,
    img: u32,
) -> Vec<Entry> {
    let tps = relation::match_candidates(cands, pside, gts, gside, mode, cfg.protocol);
    cands
        .iter()
        .zip(tps)
        .enumerate()
        .map(|(rank, (c, tp))| Entry {
            score: c.score,
            img,
            rank: rank as u32,
            tp: u16::from(tp),
        })
        .collect()
}

fn mean(v: impl IntoIterator<Item = f64>) -> Option<f64> {
    let (mut s, mut n) = (0.0, 0usize);
    for x in v {
        s += x;
        n += 1;
    }
    (n > 0).then(|| s / n as f64)
}

/// The dataset-level metrics of one group.
fn group_report(name: &str, b: &mut Bucket, cfg: &EvalConfig, thr: &CocoThresholds) -> GroupReport {
    let mut notes = Vec::new();
    let mut per_class: BTreeMap<u32, ClassReport> = BTreeMap::new();
    let mut coco_rows = Vec::new();
    // Per class with GT, its interpolated precision at IoU 0.5 (the row map_50 averages).
    let mut precision_50: Vec<Vec<f64>> = Vec::new();
    for (&label, acc) in b.coco.iter_mut() {
        sort_entries(&mut acc.entries);
        let precision: Option<Vec<Vec<f64>>> = (0..thr.iou.len())
            .map(|t| {
                coco::interpolated_precision(
                    acc.entries.iter().map(|e| e.tp >> t & 1 == 1),
                    acc.npos,
                    &thr.rec,
                )
            })
            .collect();
        let c = per_class
            .entry(label)
            .or_insert_with(|| ClassReport::empty(label));
        c.gt_objects = acc.npos as u64;
        c.predictions = acc.entries.len() as u64;
        if let Some(mut precision) = precision {
            let aps: Vec<f64> = precision.iter().map(|p| coco::mean_precision(p)).collect();
            c.map = mean(aps.iter().copied());
            c.map_50 = Some(aps[0]);
            c.map_75 = Some(aps[5]);
            coco_rows.push(aps);
            precision_50.push(precision.swap_remove(0));
        }
    }
    let rows: Vec<&[f64]> = precision_50.iter().map(Vec::as_slice).collect();
    let map_50_curve: Vec<PrPoint> = coco::mean_curve(&rows, &thr.rec)
        .into_iter()
        .map(|(recall, precision)| PrPoint { recall, precision })
        .collect();
    for (&label, acc) in b.voc.iter_mut() {
        if acc.npos == 0 {
            continue;
        }
        sort_entries(&mut acc.entries);
        let (rec, prec) = voc::pr_points(acc.entries.iter().map(|e| e.tp == 1), acc.npos);
        let c = per_class
            .entry(label)
            .or_insert_with(|| ClassReport::empty(label));
        c.voc07_ap_50 = Some(voc::ap_voc07(&rec, &prec));
        c.voc_ap_50 = Some(voc::ap_all_point(&rec, &prec));
    }
    let per_class: Vec<ClassReport> = per_class.into_values().collect();
    let map = mean(coco_rows.iter().flatten().copied());
    if map.is_none() {
        notes.push("no GT object: mAP is undefined".to_string());
    }

    let eps = match cfg.protocol {
        Protocol::D3g => 1e-12,
        Protocol::Clean => 0.0,
    };
    let npos = b.gt_relations as usize;
    sort_entries(&mut b.rel);
    sort_entries(&mut b.phr);
    let rel = relation::relation_ap(b.rel.iter().map(|e| e.tp == 1), npos, eps);
    let phr = relation::relation_ap(b.phr.iter().map(|e| e.tp == 1), npos, eps);
    let recall = (npos > 0).then(|| b.recall_hits as f64 / (npos as f64 + eps));
    if npos == 0 {
        notes.push("no GT relation: AP_rel, phrase AP, R@K and score are undefined".to_string());
    }
    let ap_rel = rel.as_ref().map(|r| r.0);
    sort_entries(&mut b.oracle_rel);
    let oracle_ap_rel =
        relation::relation_ap(b.oracle_rel.iter().map(|e| e.tp == 1), npos, eps).map(|r| r.0);
    let edges = relation_quality::edge_summary(&b.edge_pairs, cfg.edge_thresh);
    let phrase_ap = phr.as_ref().map(|r| r.0);
    let score = match (ap_rel, phrase_ap, recall) {
        (Some(a), Some(p), Some(r)) => Some(0.4 * a + 0.4 * p + 0.2 * r),
        _ => None,
    };
    let ap_rel_curve = match (&rel, cfg.keep_pr_curve) {
        (Some((_, rec, prec)), true) => rec
            .iter()
            .zip(prec)
            .map(|(&recall, &precision)| PrPoint { recall, precision })
            .collect(),
        _ => Vec::new(),
    };
    if b.vmrn.images == 0 {
        notes.push("no image with 2 or more GT objects: OR, OP and IA are undefined".to_string());
    }
    GroupReport {
        name: name.to_string(),
        images: b.images,
        gt_objects: b.gt_objects,
        gt_relations: b.gt_relations,
        predictions: b.predictions,
        map,
        map_50: mean(coco_rows.iter().map(|r| r[0])),
        map_75: mean(coco_rows.iter().map(|r| r[5])),
        voc07_map_50: mean(per_class.iter().filter_map(|c| c.voc07_ap_50)),
        voc_map_50: mean(per_class.iter().filter_map(|c| c.voc_ap_50)),
        ap_rel,
        phrase_ap,
        recall_at_k: recall,
        score,
        or: b.vmrn.object_recall(),
        op: b.vmrn.object_precision(),
        ia: b.vmrn.image_accuracy(),
        vmrn_images: b.vmrn.images,
        per_class,
        ap_rel_curve,
        map_50_curve,
        notes,
        edge_ap: edges.ap,
        edge_auc: edges.auc,
        edge_precision: edges.precision,
        edge_recall: edges.recall,
        edge_f1: edges.f1,
        direction_accuracy: (b.one_way > 0).then(|| b.one_way_correct as f64 / b.one_way as f64),
        oracle_ap_rel,
        matched_objects: b.matched_objects,
        matched_pairs: edges.pairs,
        matched_edges: edges.edges,
        direction_pairs: b.one_way,
        confusion: b.confusion.summary(),
    }
}
