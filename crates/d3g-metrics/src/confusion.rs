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
//!    accuracy of the matched objects, and [`ClassConfusion::top_confusions`].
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
        let mut found = vec![false; gt_boxes.len()];
        for (p, m) in matches.iter().enumerate() {
            if pred_scores[p] > score_thresh {
                self.labels.insert(pred_labels[p]);
            }
            if let Some(g) = *m {
                found[g] = true;
                *self
                    .pairs
                    .entry((gt_labels[g], pred_labels[p]))
                    .or_default() += 1;
            }
        }
        for (g, &label) in gt_labels.iter().enumerate() {
            self.labels.insert(label);
            if !found[g] {
                *self.missed.entry(label).or_default() += 1;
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
        ClassConfusion {
            labels,
            counts,
            missed,
            matched,
            correct,
            accuracy: (matched > 0).then(|| correct as f64 / matched as f64),
        }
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
        assert_eq!(c, ClassConfusion::default());
        assert_eq!(c.accuracy, None);
        assert!(c.top_confusions(5).is_empty());
    }
}
