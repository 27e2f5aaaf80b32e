//! Class confusion of localised objects: which label the detector gives the GT objects it
//! does find.
//!
//! mAP and AP_rel count a box with the wrong label as a miss, exactly like no box at all,
//! so they cannot say whether a detector fails to *localise* objects or localises them and
//! *names* them wrong. This matrix tells the two apart, and says which category pairs are
//! confused.
//! 1. Each image's predictions are matched one-to-one to its GT objects by IoU alone,
//!    **ignoring labels** ([`match_ignoring_labels`]). Only predictions with score
//!    **>** `score_thresh` take part: the [`EvalConfig`](crate::EvalConfig) field that
//!    OR/OP/IA use (strict, default 0.5), so the matrix describes the confident detections
//!    a downstream consumer acts on, not the low-score tail kept for mAP.
//! 2. Pooled over a group ([`ConfusionCounts`]): `counts[gt][pred]`, the matched pairs by GT
//!    label and predicted label, and `missed[gt]`, the GT objects no prediction matched.
//! 3. [`ClassConfusion`] is what the report holds: the matrix, the misses, the label
//!    accuracy of the matched objects, [`ClassConfusion::top_confusions`], and the recall by
//!    object size ([`SizeRecall`]: the same matching, by the GT box's `√(w·h)` in pixels,
//!    [`SIZE_EDGES_PX`]).
//!
//! Predictions that match no GT object (false positives, duplicates) appear nowhere but in
//! the labels. Labels are those the protocol scores: with `classless` they are all 0, and
//! the matrix has a single cell. The matrix is additive: it changes no other metric.

use std::collections::{BTreeMap, BTreeSet};

use serde::{Deserialize, Serialize};

use crate::boxes::Box4;

/// The GT object each prediction is matched to by IoU alone, by prediction slot (`None`:
/// unmatched, or not taking part).
///
/// Only predictions with score `> score_thresh` take part. Greedy and one-to-one: they are
/// visited by descending score (stable sort, so tied scores keep slot order), and each one
/// takes the still-unmatched GT object with the highest IoU (the lowest GT index on equal
/// IoUs), whatever its label, provided that IoU is `> 0.5`
/// ([`MATCH_IOU`](crate::relation_quality::MATCH_IOU), strict). A duplicate of a taken GT
/// object falls back to the best free one, or stays unmatched. The IoU is the standard one
/// ([`iou`](crate::boxes::iou)). The same matching as
/// [`crate::relation_quality::match_detections`] except that it ignores labels and applies a
/// score threshold.
pub fn match_ignoring_labels(
    gt_boxes: &[Box4],
    pred_boxes: &[Box4],
    pred_scores: &[f64],
    score_thresh: f64,
) -> Vec<Option<usize>> {
    let order: Vec<usize> = (0..pred_boxes.len())
        .filter(|&p| pred_scores[p] > score_thresh)
        .collect();
    crate::relation_quality::greedy_match(gt_boxes, pred_boxes, pred_scores, order, |_, _| true)
}

/// Edges of the object-size bins of [`SizeRecall`], in pixels of `√(w·h)` of the GT box
/// (the image frame of the records): below 16, 16–24, 24–32, 32–48, 48 and above. At the
/// CPU preset's 128² input with 16-pixel encoder tokens, the first bin holds the objects
/// of one token or less.
pub const SIZE_EDGES_PX: [f64; 4] = [16.0, 24.0, 32.0, 48.0];

/// The bin of a GT box of side `√(w·h)` = `size` ([`SIZE_EDGES_PX`]).
fn size_bin(size: f64) -> usize {
    SIZE_EDGES_PX.iter().take_while(|&&e| size >= e).count()
}

/// Recall of one object-size bin: how many GT objects of that size a confident prediction
/// was matched to (any label), and with the GT label.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct SizeRecall {
    /// Smallest `√(w·h)` of the bin, in pixels (inclusive).
    pub min_px: f64,
    /// Bound above, exclusive; `None` for the last bin.
    pub max_px: Option<f64>,
    /// GT objects in the bin.
    pub gt: u64,
    /// Of those, matched to a prediction (score > `score_thresh`, IoU > 0.5, any label).
    pub found: u64,
    /// Of those, matched to a prediction with the GT label.
    pub found_right_label: u64,
}

impl SizeRecall {
    /// `found / gt`; `None` for an empty bin.
    pub fn recall(&self) -> Option<f64> {
        (self.gt > 0).then(|| self.found as f64 / self.gt as f64)
    }

    /// `found_right_label / gt`; `None` for an empty bin.
    pub fn recall_right_label(&self) -> Option<f64> {
        (self.gt > 0).then(|| self.found_right_label as f64 / self.gt as f64)
    }
}

/// The running confusion counts of a group of images (memory grows with the number of
/// distinct labels, not with the images).
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct ConfusionCounts {
    /// Matched pairs by (GT label, predicted label).
    pairs: BTreeMap<(u32, u32), u64>,
    /// GT objects no prediction matched, by GT label.
    missed: BTreeMap<u32, u64>,
    /// Every GT label, and the label of every prediction taking part.
    labels: BTreeSet<u32>,
    /// Per size bin ([`SIZE_EDGES_PX`]): GT objects, found, found with their label.
    by_size: [[u64; 3]; SIZE_EDGES_PX.len() + 1],
}

impl ConfusionCounts {
    /// Adds one image: matches it with [`match_ignoring_labels`] and counts every matched
    /// pair and every missed GT object. The slices are as in an
    /// [`ImageRecord`](crate::ImageRecord) (labels already replaced by 0 for `classless`).
    pub fn add_image(
        &mut self,
        gt_boxes: &[Box4],
        gt_labels: &[u32],
        pred_boxes: &[Box4],
        pred_labels: &[u32],
        pred_scores: &[f64],
        score_thresh: f64,
    ) {
        let matches = match_ignoring_labels(gt_boxes, pred_boxes, pred_scores, score_thresh);
        self.add(&ImageConfusion::new(
            gt_boxes,
            gt_labels,
            pred_labels,
            pred_scores,
            score_thresh,
            &matches,
        ));
    }

    /// Adds the counts of one image.
    pub(crate) fn add(&mut self, image: &ImageConfusion) {
        for &pair in &image.pairs {
            *self.pairs.entry(pair).or_default() += 1;
        }
        for &label in &image.missed {
            *self.missed.entry(label).or_default() += 1;
        }
        self.labels.extend(&image.labels);
        for (mine, theirs) in self.by_size.iter_mut().zip(&image.by_size) {
            for (a, b) in mine.iter_mut().zip(theirs) {
                *a += b;
            }
        }
    }

    /// Adds the counts of another group (e.g. a subset into the overall group).
    pub fn merge(&mut self, other: &ConfusionCounts) {
        for (&k, &n) in &other.pairs {
            *self.pairs.entry(k).or_default() += n;
        }
        for (&k, &n) in &other.missed {
            *self.missed.entry(k).or_default() += n;
        }
        self.labels.extend(&other.labels);
        for (mine, theirs) in self.by_size.iter_mut().zip(&other.by_size) {
            for (a, b) in mine.iter_mut().zip(theirs) {
                *a += b;
            }
        }
    }

    /// The matrix and its summary.
    pub fn summary(&self) -> ClassConfusion {
        let labels: Vec<u32> = self.labels.iter().copied().collect();
        let index: BTreeMap<u32, usize> = labels.iter().enumerate().map(|(i, &l)| (l, i)).collect();
        let mut counts = vec![vec![0u64; labels.len()]; labels.len()];
        let (mut matched, mut correct) = (0u64, 0u64);
        for (&(g, p), &n) in &self.pairs {
            counts[index[&g]][index[&p]] += n;
            matched += n;
            if g == p {
                correct += n;
            }
        }
        let missed = labels
            .iter()
            .map(|l| self.missed.get(l).copied().unwrap_or(0))
            .collect();
        let recall_by_size = self
            .by_size
            .iter()
            .enumerate()
            .map(|(i, &[gt, found, found_right_label])| SizeRecall {
                min_px: if i == 0 { 0.0 } else { SIZE_EDGES_PX[i - 1] },
                max_px: SIZE_EDGES_PX.get(i).copied(),
                gt,
                found,
                found_right_label,
            })
            .collect();
        ClassConfusion {
            labels,
            counts,
            missed,
            matched,
            correct,
            accuracy: (matched > 0).then(|| correct as f64 / matched as f64),
            recall_by_size,
        }
    }
}

/// What one image adds to [`ConfusionCounts`].
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub(crate) struct ImageConfusion {
    /// (GT label, predicted label) of each matched pair.
    pairs: Vec<(u32, u32)>,
    /// The label of each GT object no prediction matched.
    missed: Vec<u32>,
    /// The labels of the predictions taking part and of the GT objects.
    labels: Vec<u32>,
    by_size: [[u64; 3]; SIZE_EDGES_PX.len() + 1],
}

impl ImageConfusion {
    /// The counts of one image matched by [`match_ignoring_labels`] (`matches`). The
    /// slices are as in an [`ImageRecord`](crate::ImageRecord) (labels already replaced by
    /// 0 for `classless`).
    pub(crate) fn new(
        gt_boxes: &[Box4],
        gt_labels: &[u32],
        pred_labels: &[u32],
        pred_scores: &[f64],
        score_thresh: f64,
        matches: &[Option<usize>],
    ) -> Self {
        let mut out = Self::default();
        // The label of the prediction each GT object was matched to.
        let mut found: Vec<Option<u32>> = vec![None; gt_boxes.len()];
        for (p, m) in matches.iter().enumerate() {
            if pred_scores[p] > score_thresh {
                out.labels.push(pred_labels[p]);
            }
            if let Some(g) = *m {
                found[g] = Some(pred_labels[p]);
                out.pairs.push((gt_labels[g], pred_labels[p]));
            }
        }
        for (g, &label) in gt_labels.iter().enumerate() {
            out.labels.push(label);
            if found[g].is_none() {
                out.missed.push(label);
            }
            let b = gt_boxes[g];
            let size = ((b[2] - b[0]).max(0.0) * (b[3] - b[1]).max(0.0)).sqrt();
            let bin = &mut out.by_size[size_bin(size)];
            bin[0] += 1;
            bin[1] += u64::from(found[g].is_some());
            bin[2] += u64::from(found[g] == Some(label));
        }
        out.labels.sort_unstable();
        out.labels.dedup();
        out
    }
}

/// The class confusion of one group of images (see the [module docs](self)).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct ClassConfusion {
    /// Every label seen, ascending: the GT labels of the group and the labels of the
    /// predictions taking part (score > `score_thresh`), matched or not.
    pub labels: Vec<u32>,
    /// `counts[i][j]`: GT objects of label `labels[i]` matched to a prediction of label
    /// `labels[j]`. Rows are GT, columns predicted; the diagonal holds the correct labels.
    pub counts: Vec<Vec<u64>>,
    /// `missed[i]`: GT objects of label `labels[i]` that no prediction matched.
    pub missed: Vec<u64>,
    /// Number of matched pairs (the sum of `counts`).
    pub matched: u64,
    /// Number of matched pairs with the GT label (the trace of `counts`).
    pub correct: u64,
    /// `correct / matched`, the label accuracy of the localised objects; `None` when
    /// nothing is matched.
    pub accuracy: Option<f64>,
    /// The GT objects by size bin ([`SIZE_EDGES_PX`], smallest first), and how many of each
    /// were found. Empty in reports written without it.
    #[serde(default)]
    pub recall_by_size: Vec<SizeRecall>,
}

impl ClassConfusion {
    /// The number of GT objects missed, all labels together.
    pub fn missed_total(&self) -> u64 {
        self.missed.iter().sum()
    }

    /// The `k` most frequent confusions as `(gt_label, predicted_label, count)`: the
    /// non-zero off-diagonal cells, largest count first, ties by GT label then predicted
    /// label ascending.
    pub fn top_confusions(&self, k: usize) -> Vec<(u32, u32, u64)> {
        let mut cells: Vec<(u32, u32, u64)> = self
            .labels
            .iter()
            .zip(&self.counts)
            .flat_map(|(&g, row)| {
                self.labels
                    .iter()
                    .zip(row)
                    .filter(move |&(&p, &n)| p != g && n > 0)
                    .map(move |(&p, &n)| (g, p, n))
            })
            .collect();
        cells.sort_by(|a, b| b.2.cmp(&a.2).then(a.0.cmp(&b.0)).then(a.1.cmp(&b.1)));
        cells.truncate(k);
        cells
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matching_ignores_labels_and_applies_the_score_threshold() {
        let gt = [[0.0, 0.0, 100.0, 100.0], [0.0, 0.0, 100.0, 90.0]];
        // as in relation_quality: slot 1 (0.9) takes GT 0, slot 0 falls back to GT 1
        let preds = [[0.0, 0.0, 100.0, 96.0], [0.0, 0.0, 100.0, 100.0]];
        assert_eq!(
            match_ignoring_labels(&gt, &preds, &[0.8, 0.9], 0.5),
            vec![Some(1), Some(0)]
        );
        // a score equal to the threshold does not take part, so slot 0 takes GT 0
        assert_eq!(
            match_ignoring_labels(&gt, &preds, &[0.8, 0.5], 0.5),
            vec![Some(0), None]
        );
        // IoU exactly 0.5 does not match
        assert_eq!(
            match_ignoring_labels(&gt[..1], &[[0.0, 0.0, 100.0, 200.0]], &[0.9], 0.5),
            vec![None]
        );
    }

    #[test]
    fn empty_counts_summarise_to_an_empty_matrix() {
        let c = ConfusionCounts::default().summary();
        assert_eq!(c.labels, Vec::<u32>::new());
        assert_eq!(c.accuracy, None);
        assert!(c.top_confusions(5).is_empty());
        assert_eq!(c.recall_by_size.len(), SIZE_EDGES_PX.len() + 1);
        assert!(c
            .recall_by_size
            .iter()
            .all(|b| b.gt == 0 && b.recall().is_none()));
    }

    #[test]
    fn recall_by_size_bins_the_gt_boxes_by_the_root_of_their_area() {
        // GT sides √(w·h): 10 (bin 0), 16 (bin 1: edges are inclusive below), 20 (bin 1),
        // 40 (bin 3), 60 (bin 4). Found: the 10 with the wrong label, the 20 with its own,
        // the 60 with its own; the 16 and the 40 are missed.
        let gt = [
            [0.0, 0.0, 10.0, 10.0],
            [100.0, 0.0, 116.0, 16.0],
            [0.0, 100.0, 40.0, 110.0],
            [200.0, 200.0, 240.0, 240.0],
            [300.0, 300.0, 360.0, 360.0],
        ];
        let labels = [1, 2, 3, 4, 5];
        let preds = [
            [0.0, 0.0, 10.0, 10.0],
            [0.0, 100.0, 40.0, 110.0],
            [300.0, 300.0, 360.0, 360.0],
            [200.0, 200.0, 240.0, 240.0],
        ];
        let mut counts = ConfusionCounts::default();
        // The last prediction (on the 40) is below the score threshold.
        counts.add_image(
            &gt,
            &labels,
            &preds,
            &[9, 3, 5, 4],
            &[0.9, 0.8, 0.7, 0.5],
            0.5,
        );
        let mut other = ConfusionCounts::default();
        other.add_image(&gt[..1], &labels[..1], &preds[..1], &[1], &[0.9], 0.5);
        counts.merge(&other);
        let bins = counts.summary().recall_by_size;
        let got: Vec<(f64, Option<f64>, u64, u64, u64)> = bins
            .iter()
            .map(|b| (b.min_px, b.max_px, b.gt, b.found, b.found_right_label))
            .collect();
        assert_eq!(
            got,
            vec![
                (0.0, Some(16.0), 2, 2, 1),
                (16.0, Some(24.0), 2, 1, 1),
                (24.0, Some(32.0), 0, 0, 0),
                (32.0, Some(48.0), 1, 0, 0),
                (48.0, None, 1, 1, 1),
            ]
        );
        assert_eq!(bins[0].recall(), Some(1.0));
        assert_eq!(bins[0].recall_right_label(), Some(0.5));
        assert_eq!(bins[2].recall(), None);
    }
}
