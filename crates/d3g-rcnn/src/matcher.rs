//! detectron2's `Matcher`: each prediction (anchor or proposal) gets the ground-truth box
//! it overlaps most and a label from IoU thresholds.
//!
//! With thresholds `[t0, t1, …]` and labels `[l0, l1, l2, …]`, a prediction whose best IoU
//! `v` lies in `[−∞, t0)` gets `l0`, in `[t0, t1)` `l1`, and so on (the last interval is
//! `[t_last, +∞)`). With `allow_low_quality_matches`, every prediction that reaches some
//! ground truth's highest IoU (ties included, even when that IoU is 0) is labelled 1, its
//! matched index unchanged. Without ground truth every prediction gets `l0` and index 0.
//! The RPN uses `[0.3, 0.7]`, labels `[0, −1, 1]`, low-quality matches on; the box head
//! `[0.5]`, labels `[0, 1]`, off.

use crate::error::{RcnnError, Result};

/// A matcher's thresholds and labels.
#[derive(Debug, Clone, PartialEq)]
pub struct Matcher {
    /// Ascending IoU thresholds.
    pub thresholds: Vec<f32>,
    /// One label more than thresholds, each −1 (ignore), 0 (background) or 1 (foreground).
    pub labels: Vec<i8>,
    /// Promote each ground truth's best predictions to foreground.
    pub allow_low_quality_matches: bool,
}

/// The result of [`Matcher::assign`] for each prediction.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Matches {
    /// The index of the ground truth with the highest IoU (the first on ties).
    pub gt_index: Vec<usize>,
    /// −1 (ignore), 0 (background) or 1 (foreground).
    pub labels: Vec<i8>,
}

impl Matcher {
    /// A matcher after checking that the thresholds ascend and the labels fit.
    ///
    /// # Errors
    /// [`RcnnError::Param`] if not.
    pub fn new(
        thresholds: Vec<f32>,
        labels: Vec<i8>,
        allow_low_quality_matches: bool,
    ) -> Result<Self> {
        if labels.len() != thresholds.len() + 1 {
            return Err(RcnnError::Param(format!(
                "matcher: {} labels for {} thresholds (need one more label)",
                labels.len(),
                thresholds.len()
            )));
        }
        if thresholds.windows(2).any(|w| w[0] > w[1]) || thresholds.iter().any(|t| t.is_nan()) {
            return Err(RcnnError::Param(format!(
                "matcher thresholds {thresholds:?} do not ascend"
            )));
        }
        if labels.iter().any(|l| !(-1..=1).contains(l)) {
            return Err(RcnnError::Param(format!(
                "matcher labels {labels:?}: each must be -1, 0 or 1"
            )));
        }
        Ok(Self {
            thresholds,
            labels,
            allow_low_quality_matches,
        })
    }

    /// The RPN's matcher: IoU below 0.3 background, from 0.7 foreground, between ignored;
    /// low-quality matches on.
    pub fn rpn() -> Self {
        Self::new(vec![0.3, 0.7], vec![0, -1, 1], true).expect("valid constants")
    }

    /// The box head's matcher: IoU from 0.5 foreground, else background.
    pub fn roi_heads() -> Self {
        Self::new(vec![0.5], vec![0, 1], false).expect("valid constants")
    }

    /// Matches `n_pred` predictions against `n_gt` ground truths, from their IoU matrix
    /// `iou` (row-major `n_gt × n_pred`, as [`crate::boxes::pairwise_iou`] of the ground
    /// truth against the predictions).
    ///
    /// # Errors
    /// [`RcnnError::LengthMismatch`] if `iou` is not `n_gt × n_pred`; [`RcnnError::NaN`] for
    /// a NaN IoU.
    pub fn assign(&self, iou: &[f32], n_gt: usize, n_pred: usize) -> Result<Matches> {
        if iou.len() != n_gt * n_pred {
            return Err(RcnnError::LengthMismatch {
                what: "IoU matrix",
                got: iou.len(),
                expected: n_gt * n_pred,
            });
        }
        if let Some(index) = iou.iter().position(|v| v.is_nan()) {
            return Err(RcnnError::NaN { what: "IoU", index });
        }
        if n_gt == 0 {
            return Ok(Matches {
                gt_index: vec![0; n_pred],
                labels: vec![self.labels[0]; n_pred],
            });
        }
        let mut gt_index = vec![0usize; n_pred];
        let mut best = vec![f32::NEG_INFINITY; n_pred];
        for g in 0..n_gt {
            for p in 0..n_pred {
                let v = iou[g * n_pred + p];
                if v > best[p] {
                    best[p] = v;
                    gt_index[p] = g;
                }
            }
        }
        let mut labels: Vec<i8> = best
            .iter()
            .map(|&v| self.labels[self.thresholds.iter().filter(|&&t| v >= t).count()])
            .collect();
        if self.allow_low_quality_matches {
            for g in 0..n_gt {
                let row = &iou[g * n_pred..(g + 1) * n_pred];
                let highest = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                for (p, &v) in row.iter().enumerate() {
                    if v == highest {
                        labels[p] = 1;
                    }
                }
            }
        }
        Ok(Matches { gt_index, labels })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rpn_thresholds_and_low_quality_matches() {
        // 2 ground truths × 5 predictions.
        #[rustfmt::skip]
        let iou = [
            0.8, 0.5, 0.1, 0.2, 0.0,
            0.1, 0.6, 0.29, 0.2, 0.0,
        ];
        let m = Matcher::rpn().assign(&iou, 2, 5).unwrap();
        assert_eq!(m.gt_index, vec![0, 1, 1, 0, 0]);
        // 0.8 ≥ 0.7 fg; 0.6 ignored, but it is gt 1's best: promoted; 0.29 bg; 0.2 bg;
        // prediction 4 is bg (no gt has 0 as its highest).
        assert_eq!(m.labels, vec![1, 1, 0, 0, 0]);
        // Ties of a gt's highest IoU are all promoted, threshold 0.3 itself ignored.
        let m = Matcher::rpn().assign(&[0.3, 0.3, 0.1], 1, 3).unwrap();
        assert_eq!(m.labels, vec![1, 1, 0]);
        let m = Matcher::new(vec![0.3, 0.7], vec![0, -1, 1], false).unwrap();
        assert_eq!(
            m.assign(&[0.3, 0.7, 0.1], 1, 3).unwrap().labels,
            vec![-1, 1, 0]
        );
    }

    #[test]
    fn roi_heads_and_empty_ground_truth() {
        let m = Matcher::roi_heads()
            .assign(&[0.5, 0.49, 0.0], 1, 3)
            .unwrap();
        assert_eq!(m.labels, vec![1, 0, 0]);
        let m = Matcher::roi_heads().assign(&[], 0, 2).unwrap();
        assert_eq!(
            m,
            Matches {
                gt_index: vec![0, 0],
                labels: vec![0, 0]
            }
        );
        assert!(Matcher::roi_heads().assign(&[0.1], 2, 2).is_err());
        assert!(Matcher::roi_heads().assign(&[f32::NAN], 1, 1).is_err());
        assert!(Matcher::new(vec![0.7, 0.3], vec![0, -1, 1], true).is_err());
        assert!(Matcher::new(vec![0.5], vec![0], true).is_err());
    }
}
