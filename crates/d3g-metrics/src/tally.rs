//! What a run of consecutive images adds up to: per bucket (a subset, or the records
//! without subset) its sums, and for all buckets together the pooled lists, in the order
//! the images came.
//!
//! The evaluator scores the images of a batch in parallel, each thread adding its run of
//! consecutive images to a tally of its own; the tallies are then kept in image order,
//! as parts that `finish` reads one after the other, or appended to the part before
//! ([`Tally::append`]). Every sum is of integers and every list keeps the image order, so
//! the result is that of adding the images one after the other, whatever the runs.

use crate::confusion::ConfusionCounts;
use crate::label_map::LabelMap;
use crate::pooled::Entry;
use crate::record::ImageRecord;
use crate::vmrn::VmrnTotals;

/// What one image contributes, before it joins its bucket and the pooled lists.
#[derive(Debug, Default)]
pub(crate) struct ImageScore {
    pub(crate) gt_relations: u64,
    pub(crate) coco: crate::coco::ImageCoco,
    pub(crate) voc: crate::voc::ImageVoc,
    /// (score, TP) of the ranked AP_rel, phrase and oracle candidates.
    pub(crate) rel: Vec<(f64, bool)>,
    pub(crate) phr: Vec<(f64, bool)>,
    pub(crate) oracle_rel: Vec<(f64, bool)>,
    pub(crate) recall_hits: u64,
    pub(crate) matched_objects: u64,
    /// The relation samples, as [`crate::pooled::edge_key`]s.
    pub(crate) edge_keys: Vec<u64>,
    pub(crate) one_way: u64,
    pub(crate) one_way_correct: u64,
    pub(crate) confusion: crate::confusion::ImageConfusion,
    pub(crate) vmrn: Option<crate::vmrn::VmrnCounts>,
}

/// What one subset (or the records without subset) sums up.
#[derive(Debug, Default)]
pub(crate) struct Bucket {
    pub(crate) images: u64,
    pub(crate) gt_objects: u64,
    pub(crate) predictions: u64,
    pub(crate) gt_relations: u64,
    /// Every label seen by COCO (GT or detection), with its number of GT objects.
    pub(crate) coco_npos: LabelMap<usize>,
    /// The same for VOC.
    pub(crate) voc_npos: LabelMap<usize>,
    pub(crate) recall_hits: u64,
    pub(crate) vmrn: VmrnTotals,
    pub(crate) matched_objects: u64,
    pub(crate) one_way: u64,
    pub(crate) one_way_correct: u64,
    pub(crate) confusion: ConfusionCounts,
}

impl Bucket {
    /// Adds the sums of `o`.
    pub(crate) fn merge(&mut self, o: &Bucket) {
        self.images += o.images;
        self.gt_objects += o.gt_objects;
        self.predictions += o.predictions;
        self.gt_relations += o.gt_relations;
        for (into, from) in [
            (&mut self.coco_npos, &o.coco_npos),
            (&mut self.voc_npos, &o.voc_npos),
        ] {
            for (label, &npos) in from.iter() {
                *into.entry(label) += npos;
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
pub(crate) struct Pooled {
    pub(crate) coco: LabelMap<Vec<Entry>>,
    pub(crate) voc: LabelMap<Vec<Entry>>,
    pub(crate) rel: Vec<Entry>,
    pub(crate) phr: Vec<Entry>,
    pub(crate) oracle_rel: Vec<Entry>,
    /// The relation samples of each bucket, as [`crate::pooled::edge_key`]s.
    pub(crate) edge_keys: Vec<Vec<u64>>,
}

/// `from` after `into`; moved rather than copied where `into` is empty.
fn append_list<T: Copy>(into: &mut Vec<T>, from: Vec<T>) {
    if into.is_empty() {
        *into = from;
    } else {
        into.extend_from_slice(&from);
    }
}

impl Pooled {
    /// Appends the lists of `o`, whose images come after these.
    fn append(&mut self, o: Pooled) {
        for (into, from) in [(&mut self.coco, o.coco), (&mut self.voc, o.voc)] {
            for (label, list) in from.into_iter_sorted() {
                append_list(into.entry(label), list);
            }
        }
        append_list(&mut self.rel, o.rel);
        append_list(&mut self.phr, o.phr);
        append_list(&mut self.oracle_rel, o.oracle_rel);
        if self.edge_keys.len() < o.edge_keys.len() {
            self.edge_keys.resize_with(o.edge_keys.len(), Vec::new);
        }
        for (into, from) in self.edge_keys.iter_mut().zip(o.edge_keys) {
            append_list(into, from);
        }
    }
}

/// `buckets[i]`, made if need be.
fn bucket_mut(buckets: &mut Vec<Bucket>, i: usize) -> &mut Bucket {
    if buckets.len() <= i {
        buckets.resize_with(i + 1, Bucket::default);
    }
    &mut buckets[i]
}

/// The sums of each bucket and the pooled lists of a run of consecutive images.
#[derive(Debug, Default)]
pub(crate) struct Tally {
    /// `buckets[0]`: records without subset; `buckets[i + 1]`: subset i. Missing at the
    /// end: buckets with no image yet.
    pub(crate) buckets: Vec<Bucket>,
    pub(crate) pooled: Pooled,
}

impl Tally {
    /// Bucket `i`, made if need be.
    fn bucket_mut(&mut self, i: usize) -> &mut Bucket {
        bucket_mut(&mut self.buckets, i)
    }

    /// Adds what the evaluator's scoring found in the record `r`, of bucket
    /// `bucket`, after the images added so far.
    pub(crate) fn absorb(&mut self, r: &ImageRecord, bucket: usize, s: &ImageScore) {
        let entry = |score: f64, tp: u16| Entry {
            score,
            bucket: bucket as u32,
            tp,
        };
        let p = &mut self.pooled;
        if p.edge_keys.len() <= bucket {
            p.edge_keys.resize_with(bucket + 1, Vec::new);
        }
        p.edge_keys[bucket].extend_from_slice(&s.edge_keys);
        for (list, scored) in [
            (&mut p.rel, &s.rel),
            (&mut p.phr, &s.phr),
            (&mut p.oracle_rel, &s.oracle_rel),
        ] {
            list.extend(
                scored
                    .iter()
                    .map(|&(score, tp)| entry(score, u16::from(tp))),
            );
        }
        let (coco, voc) = (&mut p.coco, &mut p.voc);
        let b = bucket_mut(&mut self.buckets, bucket);
        b.images += 1;
        b.gt_objects += r.gt.boxes.len() as u64;
        b.predictions += r.pred.boxes.len() as u64;
        b.gt_relations += s.gt_relations;
        for cat in &s.coco.categories {
            *b.coco_npos.entry(cat.label) += cat.npig;
            coco.entry(cat.label).extend(
                s.coco.dets[cat.dets.clone()]
                    .iter()
                    .map(|d| entry(d.score, d.tp)),
            );
        }
        for class in &s.voc.classes {
            *b.voc_npos.entry(class.label) += class.npos;
            voc.entry(class.label).extend(
                s.voc.dets[class.dets.clone()]
                    .iter()
                    .map(|&(score, tp)| entry(score, u16::from(tp))),
            );
        }
        b.recall_hits += s.recall_hits;
        b.matched_objects += s.matched_objects;
        b.one_way += s.one_way;
        b.one_way_correct += s.one_way_correct;
        b.confusion.add(&s.confusion);
        if let Some(c) = s.vmrn {
            b.vmrn.add(&c);
        }
    }

    /// The number of images tallied.
    pub(crate) fn images(&self) -> u64 {
        self.buckets.iter().map(|b| b.images).sum()
    }

    /// Appends `o`, the tally of the images that come right after these.
    pub(crate) fn append(&mut self, o: Tally) {
        if self.buckets.is_empty() {
            self.buckets = o.buckets;
        } else {
            for (i, b) in o.buckets.iter().enumerate() {
                self.bucket_mut(i).merge(b);
            }
        }
        self.pooled.append(o.pooled);
    }
}
