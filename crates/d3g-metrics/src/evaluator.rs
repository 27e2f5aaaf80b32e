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

use std::collections::{BTreeMap, BTreeSet, HashMap};

use rayon::prelude::*;

use crate::by_label::ByLabel;
use crate::coco::{self, CocoThresholds};
use crate::config::{EvalConfig, Protocol};
use crate::confusion::ImageConfusion;
use crate::error::{FieldError, MetricsError};
use crate::pooled::{self, Entry};
use crate::record::ImageRecord;
use crate::relation::{self, Candidate, MatchMode, RelationMatcher, Side, Triplet};
use crate::relation_quality::{self, ScoreBlock};
use crate::report::{ClassReport, GroupReport, PrPoint, Report};
use crate::tally::{Bucket, ImageScore, Pooled, Tally};
use crate::vmrn::{self, VmrnImage};
use crate::voc;

/// Every pooled list in pooled order, split by group: a list's `[g]` holds the TP flags
/// of group g (bucket g, or all buckets for g = the number of buckets).
struct GroupLists {
    coco: BTreeMap<u32, Vec<Vec<u16>>>,
    voc: BTreeMap<u32, Vec<Vec<u16>>>,
    rel: Vec<Vec<u16>>,
    phr: Vec<Vec<u16>>,
    oracle_rel: Vec<Vec<u16>>,
    /// The relation samples of each group as blocks of equal score.
    edges: Vec<Vec<ScoreBlock>>,
}

/// One list of [`Pooled`] to put in order: ranked entries (the pieces of it that the
/// parts of the tally hold, in order), or a piece of a bucket's relation samples.
enum ListTask<'a> {
    Ranked(Vec<&'a [Entry]>),
    Edges(usize, &'a [u64]),
}

/// A list of [`ListTask`] in order.
enum ListDone {
    Ranked(Vec<Vec<u16>>),
    Edges(usize, Vec<ScoreBlock>),
}

/// The relation samples of a bucket are summed up in pieces of this many, in parallel,
/// and the pieces' blocks then merged (the counts of a score are integers: the same
/// whatever the pieces).
const EDGE_PIECE: usize = 1 << 15;

impl GroupLists {
    /// Sorts the lists of `parts` (the pooled lists of consecutive runs of images, in
    /// order), in parallel: each list alone (its pieces read in order), or pieces of it
    /// whose results combine exactly, so the result is the same on any number of threads.
    fn new(parts: &[&Pooled], buckets: usize) -> Self {
        let edge_tasks = (0..buckets).flat_map(|b| {
            let mut pieces: Vec<&[u64]> = parts
                .iter()
                .filter_map(|p| p.edge_keys.get(b))
                .flat_map(|keys| keys.chunks(EDGE_PIECE))
                .collect();
            if pieces.is_empty() {
                pieces.push(&[]);
            }
            pieces
                .into_iter()
                .map(move |piece| ListTask::Edges(b, piece))
        });
        let coco_labels: BTreeSet<u32> = parts
            .iter()
            .flat_map(|p| p.coco.iter().map(|(l, _)| l))
            .collect();
        let voc_labels: BTreeSet<u32> = parts
            .iter()
            .flat_map(|p| p.voc.iter().map(|(l, _)| l))
            .collect();
        let gather = |list: &dyn Fn(&'_ Pooled) -> Option<&'_ Vec<Entry>>| {
            let pieces: Vec<&[Entry]> = parts
                .iter()
                .filter_map(|p| list(p))
                .map(Vec::as_slice)
                .collect();
            ListTask::Ranked(pieces)
        };
        let ranked_tasks = [
            gather(&|p| Some(&p.rel)),
            gather(&|p| Some(&p.phr)),
            gather(&|p| Some(&p.oracle_rel)),
        ]
        .into_iter()
        .chain(coco_labels.iter().map(|&l| gather(&|p| p.coco.get(l))))
        .chain(voc_labels.iter().map(|&l| gather(&|p| p.voc.get(l))));
        let tasks: Vec<ListTask<'_>> = edge_tasks.chain(ranked_tasks).collect();
        let done = par_map(&tasks, |task| match task {
            ListTask::Ranked(pieces) => ListDone::Ranked(pooled::flags_by_group(pieces, buckets)),
            ListTask::Edges(b, keys) => ListDone::Edges(*b, pooled::edge_blocks(keys.to_vec())),
        });
        let mut ranked = Vec::new();
        let mut pieces: Vec<Vec<Vec<ScoreBlock>>> = (0..buckets).map(|_| Vec::new()).collect();
        for d in done {
            match d {
                ListDone::Ranked(f) => ranked.push(f),
                ListDone::Edges(b, blocks) => pieces[b].push(blocks),
            }
        }
        // A bucket summed up in several pieces: the pieces merged.
        let merged = par_map(&pieces, |lists| {
            let refs: Vec<&[ScoreBlock]> = lists.iter().map(Vec::as_slice).collect();
            (refs.len() > 1).then(|| pooled::merge_blocks(&refs))
        });
        let mut edges: Vec<Vec<ScoreBlock>> = pieces
            .into_iter()
            .zip(merged)
            .map(|(lists, merged)| merged.unwrap_or_else(|| lists.into_iter().flatten().collect()))
            .collect();
        let refs: Vec<&[ScoreBlock]> = edges.iter().map(Vec::as_slice).collect();
        let all = pooled::merge_blocks(&refs);
        edges.push(all);
        let mut ranked = ranked.into_iter();
        let mut next = || ranked.next().expect("one ranked list per list");
        let (rel, phr, oracle_rel) = (next(), next(), next());
        Self {
            rel,
            phr,
            oracle_rel,
            coco: coco_labels.iter().map(|&l| (l, next())).collect(),
            voc: voc_labels.iter().map(|&l| (l, next())).collect(),
            edges,
        }
    }
}

/// A run of a batch with at least this many images stays a part of the evaluator's tally
/// (its lists are read in `finish` where they lie) rather than being appended to the
/// last part (a copy).
const MIN_PART_IMAGES: u64 = 64;

/// A run of consecutive records, checked and scored: their tally, up to the first invalid
/// one (its position in the batch, and what is wrong with it).
#[derive(Debug, Default)]
struct Run {
    tally: Tally,
    invalid: Option<(usize, FieldError)>,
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
    /// The images added so far, as the tallies of runs of consecutive images, in order
    /// (never empty); bucket 0 holds the records without subset, bucket i + 1 those of
    /// `subsets[i]`. A run of a batch is a part of its own if it has
    /// [`MIN_PART_IMAGES`] images, else it is appended to the last part.
    parts: Vec<Tally>,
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
            parts: vec![Tally::default()],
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
        self.add_in_order(&[record], &|_| format!("record {n}"))
    }

    /// Scores records as [`Evaluator::add`] does one after the other, the first error
    /// ending the batch: the records before it are added, it and those after are not. The
    /// records are checked and scored in parallel and added in order; the report does not
    /// depend on how many threads run, nor on how the records are split into batches.
    pub fn add_batch(&mut self, records: &[ImageRecord]) -> Result<(), MetricsError> {
        let refs: Vec<&ImageRecord> = records.iter().collect();
        let base = self.images as usize;
        self.add_in_order(&refs, &|i| format!("record {}", base + i + 1))
    }

    /// How many records the JSONL reader parses before it hands them over to be scored.
    pub(crate) fn batch_len() -> usize {
        16 * rayon::current_num_threads().max(1)
    }

    /// Checks and scores `records` in parallel, then adds them in order up to the first
    /// that is refused (invalid, or an `image_id` given before), whose error is returned:
    /// what adding them one after the other does. `location(i)` names record i in errors
    /// (e.g. `"preds.jsonl line 7"`).
    ///
    /// The image ids and subsets are looked at in order first, which finds the first
    /// repeated id; the records before it are then checked, scored and tallied in runs of
    /// consecutive records, in parallel, each run stopping at its first invalid record;
    /// the tallies are appended in order up to the first refused record, and what the
    /// first pass noted of the records from there on is taken back.
    pub(crate) fn add_in_order(
        &mut self,
        records: &[&ImageRecord],
        location: &dyn Fn(usize) -> String,
    ) -> Result<(), MetricsError> {
        if records.is_empty() {
            return Ok(());
        }
        self.check_config()?;
        // In order: the bucket of each record up to the first repeated id (whose first
        // location is kept), and which record first named each new subset.
        let subsets_before = self.subsets.len();
        let mut first_named: Vec<usize> = Vec::new();
        let mut buckets: Vec<usize> = Vec::with_capacity(records.len());
        let mut repeated: Option<String> = None;
        for (i, record) in records.iter().enumerate() {
            if let Some(first) = self.first_seen.get(&record.image_id) {
                repeated = Some(first.clone());
                break;
            }
            self.first_seen.insert(record.image_id.clone(), location(i));
            buckets.push(match &record.subset {
                None => 0,
                Some(name) => match self.subset_index.get(name) {
                    Some(&b) => b,
                    None => {
                        self.subsets.push(name.clone());
                        first_named.push(i);
                        let b = self.subsets.len();
                        self.subset_index.insert(name.clone(), b);
                        b
                    }
                },
            });
        }
        let unique = buckets.len();
        let invalid = self.tally_runs(&records[..unique], &buckets);
        // The first refused record and its error.
        let mut refused: Option<(usize, MetricsError)> =
            invalid.map(|(i, e)| (i, self.invalid(records[i], e, location(i))));
        if refused.is_none() && unique < records.len() {
            let record = records[unique];
            let e = match (record.validate(), repeated) {
                (Err(e), _) => self.invalid(record, e, location(unique)),
                (Ok(()), first) => MetricsError::DuplicateImage {
                    location: location(unique),
                    image_id: record.image_id.clone(),
                    first: first.unwrap_or_default(),
                },
            };
            refused = Some((unique, e));
        }
        let added = refused.as_ref().map_or(records.len(), |(i, _)| *i);
        self.images += added as u32;
        // Taken back: what the records from the refused one on left in the first pass.
        for record in &records[added..unique] {
            self.first_seen.remove(&record.image_id);
        }
        let kept_subsets = first_named.iter().take_while(|&&i| i < added).count();
        for name in self.subsets.drain(subsets_before + kept_subsets..) {
            self.subset_index.remove(&name);
        }
        match refused {
            Some((_, e)) => Err(e),
            None => Ok(()),
        }
    }

    /// The error of an invalid record.
    fn invalid(&self, record: &ImageRecord, e: FieldError, location: String) -> MetricsError {
        MetricsError::InvalidRecord {
            location,
            image_id: record.image_id.clone(),
            field: e.field,
            problem: e.problem,
        }
    }

    /// Checks, scores and tallies `records` (record i in bucket `buckets[i]`) up to the
    /// first invalid one, which is returned with its position. In parallel, in runs of
    /// consecutive records: the first run is tallied into the evaluator's tally, each
    /// other into one of its own, appended in order (up to the run of the first invalid
    /// record).
    fn tally_runs(
        &mut self,
        records: &[&ImageRecord],
        buckets: &[usize],
    ) -> Option<(usize, FieldError)> {
        let Self {
            cfg,
            thresholds: thr,
            parts,
            ..
        } = self;
        let tally = parts.last_mut().expect("the evaluator has a part");
        let (cfg, thr) = (&*cfg, &*thr);
        let threads = rayon::current_num_threads();
        if threads <= 1 || records.len() <= 1 {
            return tally_records(cfg, thr, records, buckets, 0, tally);
        }
        // A few runs per thread, so that a thread slowed down (by costlier images, or by
        // other work on its core) leaves its last runs to the others.
        let len = records.len().div_ceil(4 * threads).max(1);
        let (first, rest) = records.split_at(len.min(records.len()));
        let (invalid, runs) = rayon::join(
            || tally_records(cfg, thr, first, buckets, 0, tally),
            || {
                rest.par_chunks(len)
                    .enumerate()
                    .map(|(k, chunk)| {
                        let mut run = Run::default();
                        run.invalid =
                            tally_records(cfg, thr, chunk, buckets, len * (k + 1), &mut run.tally);
                        run
                    })
                    .collect::<Vec<Run>>()
            },
        );
        if invalid.is_some() {
            return invalid;
        }
        for run in runs {
            if run.tally.images() >= MIN_PART_IMAGES {
                parts.push(run.tally);
            } else {
                parts
                    .last_mut()
                    .expect("the evaluator has a part")
                    .append(run.tally);
            }
            if run.invalid.is_some() {
                return run.invalid;
            }
        }
        None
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
        let buckets = self.subsets.len() + 1;
        let mut sums: Vec<Bucket> = (0..buckets).map(|_| Bucket::default()).collect();
        for part in &self.parts {
            for (sum, b) in sums.iter_mut().zip(&part.buckets) {
                sum.merge(b);
            }
        }
        let pooled: Vec<&Pooled> = self.parts.iter().map(|p| &p.pooled).collect();
        let lists = GroupLists::new(&pooled, buckets);
        let ctx = GroupContext {
            cfg: &self.cfg,
            thr: &self.thresholds,
            lists: &lists,
        };
        let mut all = Bucket::default();
        for b in &sums {
            all.merge(b);
        }
        // Every group alone, in parallel; the overall group last.
        let groups: Vec<(&str, &Bucket, usize)> = self
            .subsets
            .iter()
            .enumerate()
            .map(|(i, name)| (name.as_str(), &sums[i + 1], i + 1))
            .chain([("overall", &all, buckets)])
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

/// Checks, scores and tallies `records`, record i of the batch being `records[i - start]`
/// and going to bucket `buckets[i]`, into `tally`, in order, up to the first invalid
/// record, which is returned with its position in the batch (and not scored: its fields
/// may not fit together).
fn tally_records(
    cfg: &EvalConfig,
    thr: &CocoThresholds,
    records: &[&ImageRecord],
    buckets: &[usize],
    start: usize,
    tally: &mut Tally,
) -> Option<(usize, FieldError)> {
    // Taken out while in use: scoring may wait on rayon, which can run the scoring of
    // other records on this thread meanwhile (those get fresh buffers).
    let mut worker = WORKER.take();
    let mut invalid = None;
    for (i, record) in (start..).zip(records) {
        if let Err(e) = record.validate() {
            invalid = Some((i, e));
            break;
        }
        score_image(cfg, thr, record, &mut worker.scratch, &mut worker.score);
        tally.absorb(record, buckets[i], &worker.score);
    }
    WORKER.set(worker);
    invalid
}

/// What scoring a record needs, kept from one record to the next on each thread: the
/// buffers of [`score_image`] and the [`ImageScore`] it fills.
#[derive(Debug, Default)]
struct Worker {
    scratch: Scratch,
    score: ImageScore,
}

/// Buffers of [`score_image`], kept from one image to the next on each thread.
#[derive(Debug, Default)]
struct Scratch {
    by_label: ByLabel,
    coco: coco::CocoScratch,
    voc: voc::VocScratch,
    zeros_gt: Vec<u32>,
    zeros_pred: Vec<u32>,
}

thread_local! {
    static WORKER: std::cell::RefCell<Worker> = std::cell::RefCell::default();
}

/// Every per-image computation of one record.
fn score_image(
    cfg: &EvalConfig,
    thr: &CocoThresholds,
    r: &ImageRecord,
    scratch: &mut Scratch,
    out: &mut ImageScore,
) {
    let Scratch {
        by_label,
        coco: coco_scratch,
        voc: voc_scratch,
        zeros_gt,
        zeros_pred,
    } = scratch;
    let (gt_labels, pred_labels): (&[u32], &[u32]) = if cfg.classless {
        zeros_gt.clear();
        zeros_gt.resize(r.gt.labels.len(), 0);
        zeros_pred.clear();
        zeros_pred.resize(r.pred.labels.len(), 0);
        (zeros_gt, zeros_pred)
    } else {
        (&r.gt.labels, &r.pred.labels)
    };
    let (gt, pred) = (&r.gt, &r.pred);
    let image = coco::ImageDets {
        gt_boxes: &gt.boxes,
        gt_labels,
        det_boxes: &pred.boxes,
        det_labels: pred_labels,
        det_scores: &pred.scores,
    };
    by_label.fill(gt_labels, pred_labels);
    coco::evaluate_image_into(
        &image,
        by_label,
        &thr.iou,
        cfg.protocol == Protocol::D3g,
        coco_scratch,
        &mut out.coco,
    );
    voc::match_image_classes(&image, by_label, voc_scratch, &mut out.voc);

    // One IoU matrix and one score order serve the matchings of relation quality, class
    // confusion and (clean) OR/OP/IA, and the clean AP_rel matching. Only the label-blind
    // confusion matching, of the predictions above the score threshold, reads the IoU of
    // a prediction and a GT object of different labels.
    let (n_gt, n_pred) = (gt.boxes.len(), pred.boxes.len());
    let (ious, hits) =
        relation_quality::iou_matrix_where(&pred.boxes, &gt.boxes, pred_labels, gt_labels, |p| {
            pred.scores[p] > cfg.score_thresh
        });
    let orders = relation::score_orders(&pred.scores);
    let order = &orders.by_f64;
    let gts = relation::gt_triplets(&gt.graph);
    let cands = match cfg.protocol {
        Protocol::D3g => relation::rank_candidates_d3g(
            &pred.graph,
            cfg.edge_thresh,
            &pred.scores,
            &orders.by_f32,
            cfg.rel_top_k,
        ),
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
    matched(&matcher, &cands, MatchMode::Relationship, &mut out.rel);
    matched(&matcher, &cands, MatchMode::Phrase, &mut out.phr);
    let recall_hits =
        relation::recall_hits(&cands, cfg.recall_k, pside, &gts, gside, cfg.protocol) as u64;

    // Relation quality on the detections that found a GT object (every slot, by score).
    let matches = relation_quality::greedy_match_ious(
        &ious,
        n_gt,
        n_pred,
        order,
        |p| hits[p] & 1 == 1,
        |g, p| gt_labels[g] == pred_labels[p],
    );
    let edge_keys = &mut out.edge_keys;
    edge_keys.clear();
    let (matched_objects, one_way, one_way_correct) =
        relation_quality::append_image_pairs(&matches, &gt.graph, &pred.graph, |p| {
            edge_keys.push(pooled::edge_key(p.score, p.edge))
        });
    // The oracle graph goes through the very AP_rel path of the real prediction above.
    let oracle =
        relation_quality::oracle_triplets(&matches, &gt.graph, cfg.edge_thresh, cfg.protocol);
    matched(
        &matcher,
        &ranked_candidates(cfg, oracle, &pred.scores),
        MatchMode::Relationship,
        &mut out.oracle_rel,
    );
    // Class confusion: the predictions above the score threshold, labels ignored by the
    // matching and counted afterwards.
    let confident: Vec<usize> = order
        .iter()
        .copied()
        .filter(|&p| pred.scores[p] > cfg.score_thresh)
        .collect();
    let label_blind = relation_quality::greedy_match_ious(
        &ious,
        n_gt,
        n_pred,
        &confident,
        |p| hits[p] & 2 == 2,
        |_, _| true,
    );
    out.confusion = ImageConfusion::new(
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
    out.vmrn = vmrn::image_counts_matched(
        &vimg,
        cfg.score_thresh,
        cfg.edge_thresh,
        cfg.protocol,
        vmrn_matches,
    );
    out.gt_relations = gts.len() as u64;
    out.recall_hits = recall_hits;
    out.matched_objects = matched_objects;
    out.one_way = one_way;
    out.one_way_correct = one_way_correct;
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

/// (score, TP) of each candidate, in rank order, into `out` (cleared first).
fn matched(
    matcher: &RelationMatcher<'_>,
    cands: &[Candidate],
    mode: MatchMode,
    out: &mut Vec<(f64, bool)>,
) {
    let tps = matcher.match_candidates(cands, mode);
    out.clear();
    out.extend(cands.iter().zip(tps).map(|(c, tp)| (c.score, tp)));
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
    lists: &'a GroupLists,
}

/// The positions of the entries with bit 0 of their flags set.
fn tp_positions(flags: &[u16]) -> Vec<u32> {
    (0..flags.len() as u32)
        .filter(|&i| flags[i as usize] & 1 == 1)
        .collect()
}

impl GroupContext<'_> {
    /// The dataset-level metrics of one group: its sums `b`, and its flags (group `g`) of
    /// the pooled lists.
    fn report(&self, name: &str, b: &Bucket, g: usize) -> GroupReport {
        let (cfg, thr, lists) = (self.cfg, self.thr, self.lists);
        let mut notes = Vec::new();
        let mut per_class: BTreeMap<u32, ClassReport> = BTreeMap::new();
        let mut coco_rows = Vec::new();
        // Per class with GT, its interpolated precision at IoU 0.5 (the row map_50 averages).
        let mut precision_50: Vec<Vec<f64>> = Vec::new();
        for (label, &npos) in b.coco_npos.iter() {
            let flags = &lists.coco[&label][g];
            let precision = coco::precision_by_threshold(flags, thr.iou.len(), npos, &thr.rec);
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
        for (label, &npos) in b.voc_npos.iter() {
            if npos == 0 {
                continue;
            }
            let (rec, prec) = voc::tp_points(&tp_positions(&lists.voc[&label][g]), npos as f64);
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
        let ap = |flags: &[Vec<u16>]| {
            relation::relation_ap_of_positions(&tp_positions(&flags[g]), npos, eps)
        };
        // The AP_rel curve, where the report keeps it: one point per candidate.
        let rel_curve = match cfg.keep_pr_curve {
            true => relation::relation_ap(lists.rel[g].iter().map(|&tp| tp == 1), npos, eps),
            false => None,
        };
        let ap_rel = ap(&lists.rel);
        let phrase_ap = ap(&lists.phr);
        let recall = (npos > 0).then(|| b.recall_hits as f64 / (npos as f64 + eps));
        if npos == 0 {
            notes
                .push("no GT relation: AP_rel, phrase AP, R@K and score are undefined".to_string());
        }
        let oracle_ap_rel = ap(&lists.oracle_rel);
        let edges = relation_quality::edge_summary_of_blocks(
            lists.edges[g].iter().copied(),
            cfg.edge_thresh,
        );
        let score = match (ap_rel, phrase_ap, recall) {
            (Some(a), Some(p), Some(r)) => Some(0.4 * a + 0.4 * p + 0.2 * r),
            _ => None,
        };
        let ap_rel_curve = match rel_curve {
            Some((_, rec, prec)) => rec
                .iter()
                .zip(&prec)
                .map(|(&recall, &precision)| PrPoint { recall, precision })
                .collect(),
            None => Vec::new(),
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
