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
//!
//! The pooled lists (COCO, VOC, AP_rel, phrase AP, oracle, relation samples) are kept once
//! for all groups, in the order the images came, each entry with its image. At the end
//! each list is sorted once into the pooled order (score descending, then image, then
//! rank in the image); a subset's pooled order is that order restricted to its images.

use std::collections::{BTreeMap, HashMap};

use rayon::prelude::*;

use crate::coco::{self, CocoThresholds};
use crate::config::{EvalConfig, Protocol};
use crate::confusion::{ConfusionCounts, ImageConfusion};
use crate::error::MetricsError;
use crate::record::ImageRecord;
use crate::relation::{self, descending, Candidate, MatchMode, RelationMatcher, Side, Triplet};
use crate::relation_quality::{self, EdgePair};
use crate::report::{ClassReport, GroupReport, PrPoint, Report};
use crate::vmrn::{self, VmrnCounts, VmrnImage, VmrnTotals};
use crate::voc;

/// One scored detection, candidate or relation sample of a pooled list. Its rank within
/// its image is its position among the image's entries, which come together and in rank
/// order.
#[derive(Clone, Copy, Debug)]
struct Entry {
    score: f64,
    img: u32,
    /// TP flags: bit t for COCO threshold t; bit 0 elsewhere (for relation samples, the
    /// GT edge).
    tp: u16,
}

/// What one subset (or the records without subset) sums up.
#[derive(Debug, Default)]
struct Bucket {
    images: u64,
    gt_objects: u64,
    predictions: u64,
    gt_relations: u64,
    /// Every label seen by COCO (GT or detection), with its number of GT objects.
    coco_npos: BTreeMap<u32, usize>,
    /// The same for VOC.
    voc_npos: BTreeMap<u32, usize>,
    recall_hits: u64,
    vmrn: VmrnTotals,
    matched_objects: u64,
    one_way: u64,
    one_way_correct: u64,
    confusion: ConfusionCounts,
}

impl Bucket {
    fn merge(&mut self, o: &Bucket) {
        self.images += o.images;
        self.gt_objects += o.gt_objects;
        self.predictions += o.predictions;
        self.gt_relations += o.gt_relations;
        for (into, from) in [
            (&mut self.coco_npos, &o.coco_npos),
            (&mut self.voc_npos, &o.voc_npos),
        ] {
            for (&label, &npos) in from {
                *into.entry(label).or_default() += npos;
            }
        }
        self.recall_hits += o.recall_hits;
        self.vmrn.merge(&o.vmrn);
        self.matched_objects += o.matched_objects;
        self.one_way += o.one_way;
        self.one_way_correct += o.one_way_correct;
        self.confusion.merge(&o.confusion);
    }
}

/// The pooled lists of every group, in the order the images came.
#[derive(Debug, Default)]
struct Pooled {
    /// The bucket of each image, by image number.
    image_bucket: Vec<u32>,
    coco: BTreeMap<u32, Vec<Entry>>,
    voc: BTreeMap<u32, Vec<Entry>>,
    rel: Vec<Entry>,
    phr: Vec<Entry>,
    oracle_rel: Vec<Entry>,
    edge_pairs: Vec<Entry>,
}

/// A pooled list in pooled order: the positions of its entries sorted by score
/// descending, ties in list order (which is image order, then rank), and the same split
/// by bucket.
struct Ranked {
    order: Vec<usize>,
    /// `by_bucket[starts[b]..starts[b + 1]]`: the positions of bucket b's entries, in
    /// pooled order.
    by_bucket: Vec<usize>,
    starts: Vec<usize>,
}

/// Which images a group holds.
#[derive(Clone, Copy, Debug)]
enum Group {
    All,
    Bucket(usize),
}

impl Ranked {
    fn new(entries: &[Entry], image_bucket: &[u32], buckets: usize) -> Self {
        let keys: Vec<u64> = entries.iter().map(|e| descending(e.score)).collect();
        let order = stable_order(&keys);
        let bucket = |i: usize| image_bucket[entries[i].img as usize] as usize;
        let mut starts = vec![0usize; buckets + 1];
        for &i in &order {
            starts[bucket(i) + 1] += 1;
        }
        for b in 0..buckets {
            starts[b + 1] += starts[b];
        }
        let mut next = starts.clone();
        let mut by_bucket = vec![0usize; order.len()];
        for &i in &order {
            let b = bucket(i);
            by_bucket[next[b]] = i;
            next[b] += 1;
        }
        Self {
            order,
            by_bucket,
            starts,
        }
    }

    /// The positions of a group's entries, in pooled order.
    fn of(&self, group: Group) -> &[usize] {
        match group {
            Group::All => &self.order,
            Group::Bucket(b) => &self.by_bucket[self.starts[b]..self.starts[b + 1]],
        }
    }
}

/// The positions `0..keys.len()` sorted by key, ties in position order: a stable radix
/// sort on 11-bit digits that skips the digits all keys share (large lists), or a stable
/// comparison sort (small ones).
fn stable_order(keys: &[u64]) -> Vec<usize> {
    const BITS: u32 = 11;
    const DIGITS: usize = 64_usize.div_ceil(BITS as usize);
    const MASK: u64 = (1 << BITS) - 1;
    let n = keys.len();
    if n < 1024 {
        let mut order: Vec<usize> = (0..n).collect();
        order.sort_by_key(|&i| keys[i]);
        return order;
    }
    let mut counts = vec![[0usize; 1 << BITS]; DIGITS];
    for &k in keys {
        for (d, c) in counts.iter_mut().enumerate() {
            c[((k >> (BITS * d as u32)) & MASK) as usize] += 1;
        }
    }
    let mut items: Vec<(u64, usize)> = keys.iter().copied().zip(0..).collect();
    let mut scratch = vec![(0u64, 0usize); n];
    for (d, c) in counts.iter_mut().enumerate() {
        if c.contains(&n) {
            continue;
        }
        let mut start = 0;
        for slot in c.iter_mut() {
            let count = *slot;
            *slot = start;
            start += count;
        }
        for &item in &items {
            let digit = ((item.0 >> (BITS * d as u32)) & MASK) as usize;
            scratch[c[digit]] = item;
            c[digit] += 1;
        }
        std::mem::swap(&mut items, &mut scratch);
    }
    items.into_iter().map(|(_, i)| i).collect()
}

/// Every pooled list of [`Pooled`] in pooled order.
struct RankedLists {
    coco: BTreeMap<u32, Ranked>,
    voc: BTreeMap<u32, Ranked>,
    rel: Ranked,
    phr: Ranked,
    oracle_rel: Ranked,
    edge_pairs: Ranked,
}

impl RankedLists {
    /// Sorts the lists, in parallel (each list alone, so the result is the same on any
    /// number of threads).
    fn new(p: &Pooled, buckets: usize) -> Self {
        let lists: Vec<&[Entry]> = [&p.rel, &p.phr, &p.oracle_rel, &p.edge_pairs]
            .into_iter()
            .chain(p.coco.values())
            .chain(p.voc.values())
            .map(Vec::as_slice)
            .collect();
        let mut ranked = par_map(&lists, |v| Ranked::new(v, &p.image_bucket, buckets)).into_iter();
        let mut next = || ranked.next().expect("one ranked list per list");
        let (rel, phr, oracle_rel, edge_pairs) = (next(), next(), next(), next());
        Self {
            rel,
            phr,
            oracle_rel,
            edge_pairs,
            coco: p.coco.keys().map(|&l| (l, next())).collect(),
            voc: p.voc.keys().map(|&l| (l, next())).collect(),
        }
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
    pooled: Pooled,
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
            pooled: Pooled::default(),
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

    /// Scores records as [`Evaluator::add`] does one after the other, the first error
    /// ending the batch: the records before it are added, it and those after are not. The
    /// records are checked in order and scored in parallel; the report does not depend on
    /// how many threads run, nor on how the records are split into batches.
    pub fn add_batch(&mut self, records: &[ImageRecord]) -> Result<(), MetricsError> {
        // A few records per thread at a time: each is still in cache when it is scored.
        for chunk in records.chunks(Self::batch_len()) {
            let mut admitted = Vec::with_capacity(chunk.len());
            let mut failure = None;
            for record in chunk {
                let n = self.images as usize + 1;
                match self.admit(record, &|| format!("record {n}")) {
                    Ok(slot) => admitted.push((record, slot)),
                    Err(e) => {
                        failure = Some(e);
                        break;
                    }
                }
            }
            self.score_admitted(&admitted);
            if let Some(e) = failure {
                return Err(e);
            }
        }
        Ok(())
    }

    /// How many records are checked, then scored in parallel, at a time.
    pub(crate) fn batch_len() -> usize {
        4 * rayon::current_num_threads().max(1)
    }

    /// As [`Evaluator::add`], with the location (e.g. `"preds.jsonl line 7"`) used in errors.
    pub(crate) fn add_at(
        &mut self,
        record: &ImageRecord,
        location: &dyn Fn() -> String,
    ) -> Result<(), MetricsError> {
        let (img, bucket) = self.admit(record, location)?;
        let scored = score_image(&self.cfg, &self.thresholds, record);
        self.absorb(record, img, bucket, scored);
        Ok(())
    }

    /// Scores records that [`Evaluator::admit`] took, in parallel, and adds them in their
    /// order.
    pub(crate) fn score_admitted(&mut self, admitted: &[(&ImageRecord, (u32, usize))]) {
        let (cfg, thr) = (&self.cfg, &self.thresholds);
        let scored = par_map(admitted, |(record, _)| score_image(cfg, thr, record));
        for ((record, (img, bucket)), s) in admitted.iter().zip(scored) {
            self.absorb(record, *img, *bucket, s);
        }
    }

    /// Checks a record and gives it its image number and bucket; it must then be scored
    /// and absorbed before the next one is.
    pub(crate) fn admit(
        &mut self,
        record: &ImageRecord,
        location: &dyn Fn() -> String,
    ) -> Result<(u32, usize), MetricsError> {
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
        Ok((img, bucket))
    }

    /// Appends what [`score_image`] found in image `img` (the record `r`) to its bucket
    /// and to the pooled lists.
    fn absorb(&mut self, r: &ImageRecord, img: u32, bucket: usize, s: ImageScore) {
        let b = &mut self.buckets[bucket];
        let p = &mut self.pooled;
        p.image_bucket.push(bucket as u32);
        b.images += 1;
        b.gt_objects += r.gt.boxes.len() as u64;
        b.predictions += r.pred.boxes.len() as u64;
        b.gt_relations += s.gt_relations;
        for cat in s.coco {
            *b.coco_npos.entry(cat.label).or_default() += cat.npig;
            p.coco
                .entry(cat.label)
                .or_default()
                .extend(cat.dets.iter().map(|d| Entry {
                    score: d.score,
                    img,
                    tp: d.tp,
                }));
        }
        for (label, npos, dets) in s.voc {
            *b.voc_npos.entry(label).or_default() += npos;
            p.voc
                .entry(label)
                .or_default()
                .extend(dets.iter().map(|&(score, tp)| Entry {
                    score,
                    img,
                    tp: u16::from(tp),
                }));
        }
        for (list, scored) in [
            (&mut p.rel, &s.rel),
            (&mut p.phr, &s.phr),
            (&mut p.oracle_rel, &s.oracle_rel),
        ] {
            list.extend(scored.iter().map(|&(score, tp)| Entry {
                score,
                img,
                tp: u16::from(tp),
            }));
        }
        b.recall_hits += s.recall_hits;
        b.matched_objects += s.matched_objects;
        b.one_way += s.one_way;
        b.one_way_correct += s.one_way_correct;
        p.edge_pairs.extend(s.edge_pairs.iter().map(|e| Entry {
            score: e.score,
            img,
            tp: u16::from(e.edge),
        }));
        b.confusion.add(&s.confusion);
        if let Some(c) = s.vmrn {
            b.vmrn.add(&c);
        }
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
        let ranked = RankedLists::new(&self.pooled, self.buckets.len());
        let ctx = GroupContext {
            cfg: &self.cfg,
            thr: &self.thresholds,
            pooled: &self.pooled,
            ranked: &ranked,
        };
        let mut all = Bucket::default();
        for b in &self.buckets {
            all.merge(b);
        }
        // Every group alone, in parallel; the overall group last.
        let groups: Vec<(&str, &Bucket, Group)> = self
            .subsets
            .iter()
            .enumerate()
            .map(|(i, name)| (name.as_str(), &self.buckets[i + 1], Group::Bucket(i + 1)))
            .chain([("overall", &all, Group::All)])
            .collect();
        let mut subsets: Vec<GroupReport> =
            par_map(&groups, |&(name, b, group)| ctx.report(name, b, group));
        let overall = subsets.pop().expect("the overall group");
        // Stable: names outside the table keep their order of first appearance.
        subsets.sort_by_key(|g| table_rank(&g.name));
        Ok(Report {
            protocol: self.cfg.protocol,
            config: self.cfg,
            subsets,
            overall,
        })
    }
}

/// `f` of each item, in order, computed in parallel; on a single thread, in the calling
/// thread (rather than handed to the pool's).
pub(crate) fn par_map<T: Sync, R: Send>(items: &[T], f: impl Fn(&T) -> R + Sync + Send) -> Vec<R> {
    if rayon::current_num_threads() > 1 && items.len() > 1 {
        items.par_iter().map(f).collect()
    } else {
        items.iter().map(f).collect()
    }
}

/// Position of a subset name in the paper's Table III (unknown names after them).
fn table_rank(name: &str) -> usize {
    ["easy", "medium", "hard", "real"]
        .iter()
        .position(|known| name.eq_ignore_ascii_case(known))
        .unwrap_or(4)
}

/// What one image contributes, before it joins its bucket and the pooled lists.
struct ImageScore {
    gt_relations: u64,
    coco: Vec<coco::CategoryEval>,
    /// Per label: the label, its GT objects, (score, TP) of its detections in rank order.
    voc: Vec<voc::ImageClass>,
    /// (score, TP) of the ranked AP_rel, phrase and oracle candidates.
    rel: Vec<(f64, bool)>,
    phr: Vec<(f64, bool)>,
    oracle_rel: Vec<(f64, bool)>,
    recall_hits: u64,
    matched_objects: u64,
    edge_pairs: Vec<EdgePair>,
    one_way: u64,
    one_way_correct: u64,
    confusion: ImageConfusion,
    vmrn: Option<VmrnCounts>,
}

/// Every per-image computation of one record.
fn score_image(cfg: &EvalConfig, thr: &CocoThresholds, r: &ImageRecord) -> ImageScore {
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

    let coco = coco::evaluate_image(
        &gt.boxes,
        gt_labels,
        &pred.boxes,
        pred_labels,
        &pred.scores,
        &thr.iou,
        cfg.protocol == Protocol::D3g,
    );
    let voc =
        voc::match_image_classes(&gt.boxes, gt_labels, &pred.boxes, pred_labels, &pred.scores);

    // One IoU matrix and one score order serve the matchings of relation quality, class
    // confusion and (clean) OR/OP/IA, and the clean AP_rel matching. Only the label-blind
    // confusion matching, of the predictions above the score threshold, reads the IoU of
    // a prediction and a GT object of different labels.
    let (n_gt, n_pred) = (gt.boxes.len(), pred.boxes.len());
    let ious =
        relation_quality::iou_matrix_where(&pred.boxes, &gt.boxes, pred_labels, gt_labels, |p| {
            pred.scores[p] > cfg.score_thresh
        });
    let mut order: Vec<usize> = (0..n_pred).collect();
    relation_quality::sort_by_score(&mut order, &pred.scores);

    let gts = relation::gt_triplets(&gt.graph);
    let cands = match cfg.protocol {
        Protocol::D3g => {
            relation::rank_candidates_d3g(&pred.graph, cfg.edge_thresh, &pred.scores, cfg.rel_top_k)
        }
        Protocol::Clean => ranked_candidates(
            cfg,
            relation::pred_triplets(&pred.graph, cfg.edge_thresh, cfg.protocol),
            &pred.scores,
        ),
    };
    let pside = Side {
        boxes: &pred.boxes,
        labels: pred_labels,
    };
    let gside = Side {
        boxes: &gt.boxes,
        labels: gt_labels,
    };
    let matcher = RelationMatcher::with_ious(pside, &gts, gside, cfg.protocol, Some(&ious));
    let rel = matched(&matcher, &cands, MatchMode::Relationship);
    let phr = matched(&matcher, &cands, MatchMode::Phrase);
    let recall_hits =
        relation::recall_hits(&cands, cfg.recall_k, pside, &gts, gside, cfg.protocol) as u64;

    // Relation quality on the detections that found a GT object (every slot, by score).
    let matches = relation_quality::greedy_match_ious(&ious, n_gt, n_pred, &order, |g, p| {
        gt_labels[g] == pred_labels[p]
    });
    let mut edge_pairs = Vec::new();
    let (matched_objects, one_way, one_way_correct) =
        relation_quality::append_image_pairs(&matches, &gt.graph, &pred.graph, &mut edge_pairs);
    // The oracle graph goes through the very AP_rel path of the real prediction above.
    let oracle =
        relation_quality::oracle_triplets(&matches, &gt.graph, cfg.edge_thresh, cfg.protocol);
    let oracle_rel = matched(
        &matcher,
        &ranked_candidates(cfg, oracle, &pred.scores),
        MatchMode::Relationship,
    );

    // Class confusion: the predictions above the score threshold, labels ignored by the
    // matching and counted afterwards.
    let confident: Vec<usize> = order
        .iter()
        .copied()
        .filter(|&p| pred.scores[p] > cfg.score_thresh)
        .collect();
    let label_blind =
        relation_quality::greedy_match_ious(&ious, n_gt, n_pred, &confident, |_, _| true);
    let confusion = ImageConfusion::new(
        &gt.boxes,
        gt_labels,
        pred_labels,
        &pred.scores,
        cfg.score_thresh,
        &label_blind,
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
    // Under clean, OR/OP/IA match the predictions above the score threshold by score with
    // the rule of relation quality; those come first in the score order, so relation
    // quality's matching holds theirs.
    let vmrn_matches = match cfg.protocol {
        Protocol::Clean => Some(matches.as_slice()),
        Protocol::D3g => None,
    };
    let vmrn = vmrn::image_counts_matched(
        &vimg,
        cfg.score_thresh,
        cfg.edge_thresh,
        cfg.protocol,
        vmrn_matches,
    );
    ImageScore {
        gt_relations: gts.len() as u64,
        coco,
        voc,
        rel,
        phr,
        oracle_rel,
        recall_hits,
        matched_objects,
        edge_pairs,
        one_way,
        one_way_correct,
        confusion,
        vmrn,
    }
}

/// One image's AP_rel candidates: its predicted triplets, ranked and cut as the protocol
/// says.
fn ranked_candidates(
    cfg: &EvalConfig,
    triplets: Vec<(Triplet, f64)>,
    scores: &[f64],
) -> Vec<Candidate> {
    relation::rank_candidates(
        &triplets,
        scores,
        cfg.protocol,
        cfg.rel_top_k,
        cfg.rank_by_edge_prob,
    )
}

/// (score, TP) of each candidate, in rank order.
fn matched(
    matcher: &RelationMatcher<'_>,
    cands: &[Candidate],
    mode: MatchMode,
) -> Vec<(f64, bool)> {
    let tps = matcher.match_candidates(cands, mode);
    cands.iter().zip(tps).map(|(c, tp)| (c.score, tp)).collect()
}

fn mean(v: impl IntoIterator<Item = f64>) -> Option<f64> {
    let (mut s, mut n) = (0.0, 0usize);
    for x in v {
        s += x;
        n += 1;
    }
    (n > 0).then(|| s / n as f64)
}

/// What the group reports read.
struct GroupContext<'a> {
    cfg: &'a EvalConfig,
    thr: &'a CocoThresholds,
    pooled: &'a Pooled,
    ranked: &'a RankedLists,
}

impl GroupContext<'_> {
    /// The TP flags of a group's entries of a pooled list, in pooled order.
    fn flags<'b>(
        list: &'b [Entry],
        ranked: &'b Ranked,
        group: Group,
    ) -> impl ExactSizeIterator<Item = u16> + 'b {
        ranked.of(group).iter().map(move |&i| list[i].tp)
    }

    /// The dataset-level metrics of one group: its sums `b`, and its entries (`group`) of
    /// the pooled lists.
    fn report(&self, name: &str, b: &Bucket, group: Group) -> GroupReport {
        let (cfg, thr, pooled, ranked) = (self.cfg, self.thr, self.pooled, self.ranked);
        let mut notes = Vec::new();
        let mut per_class: BTreeMap<u32, ClassReport> = BTreeMap::new();
        let mut coco_rows = Vec::new();
        // Per class with GT, its interpolated precision at IoU 0.5 (the row map_50 averages).
        let mut precision_50: Vec<Vec<f64>> = Vec::new();
        for (&label, &npos) in &b.coco_npos {
            let flags: Vec<u16> =
                Self::flags(&pooled.coco[&label], &ranked.coco[&label], group).collect();
            let precision: Option<Vec<Vec<f64>>> = (0..thr.iou.len())
                .map(|t| {
                    coco::interpolated_precision(
                        flags.iter().map(|tp| tp >> t & 1 == 1),
                        npos,
                        &thr.rec,
                    )
                })
                .collect();
            let c = per_class
                .entry(label)
                .or_insert_with(|| ClassReport::empty(label));
            c.gt_objects = npos as u64;
            c.predictions = flags.len() as u64;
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
        for (&label, &npos) in &b.voc_npos {
            if npos == 0 {
                continue;
            }
            let flags = Self::flags(&pooled.voc[&label], &ranked.voc[&label], group);
            let (rec, prec) = voc::pr_points(flags.map(|tp| tp == 1), npos);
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
        let ap = |list: &[Entry], r: &Ranked| {
            relation::relation_ap(Self::flags(list, r, group).map(|tp| tp == 1), npos, eps)
        };
        let rel = ap(&pooled.rel, &ranked.rel);
        let phr = ap(&pooled.phr, &ranked.phr);
        let recall = (npos > 0).then(|| b.recall_hits as f64 / (npos as f64 + eps));
        if npos == 0 {
            notes
                .push("no GT relation: AP_rel, phrase AP, R@K and score are undefined".to_string());
        }
        let ap_rel = rel.as_ref().map(|r| r.0);
        let oracle_ap_rel = ap(&pooled.oracle_rel, &ranked.oracle_rel).map(|r| r.0);
        let pairs: Vec<EdgePair> = ranked
            .edge_pairs
            .of(group)
            .iter()
            .map(|&i| EdgePair {
                score: pooled.edge_pairs[i].score,
                edge: pooled.edge_pairs[i].tp == 1,
            })
            .collect();
        let edges = relation_quality::edge_summary_sorted(&pairs, cfg.edge_thresh);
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
            notes.push(
                "no image with 2 or more GT objects: OR, OP and IA are undefined".to_string(),
            );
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
            direction_accuracy: (b.one_way > 0)
                .then(|| b.one_way_correct as f64 / b.one_way as f64),
            oracle_ap_rel,
            matched_objects: b.matched_objects,
            matched_pairs: edges.pairs,
            matched_edges: edges.edges,
            direction_pairs: b.one_way,
            confusion: b.confusion.summary(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stable_order_is_the_stable_sort() {
        let mut state = 0x0bad_cafe_f00d_d00du64;
        let mut next = |m: u64| {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (state >> 33) % m
        };
        for n in [0, 1, 5, 1023, 1024, 1025, 5000, 40_000] {
            for spread in [1, 3, 1000, u64::MAX] {
                // Few distinct scores (ties) or many; negative, -0.0 and large ones too.
                let scores: Vec<f64> = (0..n)
                    .map(|_| match next(spread.min(1 << 31)) {
                        0 => -0.0,
                        1 => -2.5,
                        v if spread == u64::MAX => (v as f64).sqrt() * 1e30,
                        v => v as f64 / 7.0,
                    })
                    .collect();
                let keys: Vec<u64> = scores.iter().map(|&s| descending(s)).collect();
                let mut want: Vec<usize> = (0..n).collect();
                want.sort_by(|&a, &b| scores[b].total_cmp(&scores[a]));
                assert_eq!(stable_order(&keys), want, "n {n}, spread {spread}");
            }
        }
    }
}
