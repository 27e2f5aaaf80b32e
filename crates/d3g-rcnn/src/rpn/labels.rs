//! The RPN's training targets (detectron2's `RPN.label_and_sample_anchors`): per image, the
//! IoU of every ground truth with every anchor, the matcher's labels, then a seeded sample of
//! `batch_size_per_image` anchors (at most `positive_fraction` of them foreground); every
//! anchor outside the sample is ignored (−1). No anchor is dropped at the image border
//! (detectron2's `BOUNDARY_THRESH = −1`). An image without ground truth has only background
//! and ignored anchors.

use crate::boxes::{pairwise_iou, Box4};
use crate::error::{RcnnError, Result};
use crate::matcher::{Matcher, Matches};
pub use crate::sampling::image_seed;
use crate::sampling::subsample_labels;

/// One image's anchor labels and matched ground truth.
#[derive(Debug, Clone, PartialEq)]
pub struct AnchorTargets {
    /// Per anchor: 1 sampled foreground, 0 sampled background, −1 not in the loss.
    pub labels: Vec<i8>,
    /// Per anchor, the matched ground-truth box (all zeros for an image without ground
    /// truth); only the foreground entries are used.
    pub matched_boxes: Vec<Box4>,
}

/// The matcher's result for `anchors` against `gt` (IoU matrix `gt × anchors`).
///
/// # Errors
/// [`RcnnError::NaN`] for a non-finite ground-truth box.
pub fn match_anchors(anchors: &[Box4], gt: &[Box4], matcher: &Matcher) -> Result<Matches> {
    if let Some(index) = gt.iter().position(|b| b.iter().any(|v| !v.is_finite())) {
        return Err(RcnnError::NaN {
            what: "ground-truth box",
            index,
        });
    }
    let iou = pairwise_iou(gt, anchors);
    matcher.assign(&iou, gt.len(), anchors.len())
}

/// `labels` with only a seeded sample kept ([`subsample_labels`]): the chosen foreground 1,
/// the chosen background 0, everything else −1.
pub fn sample_anchor_labels(
    labels: &[i8],
    batch_size_per_image: usize,
    positive_fraction: f32,
    seed: u64,
) -> Vec<i8> {
    let s = subsample_labels(labels, batch_size_per_image, positive_fraction, seed);
    let mut out = vec![-1i8; labels.len()];
    for &i in &s.foreground {
        out[i] = 1;
    }
    for &i in &s.background {
        out[i] = 0;
    }
    out
}

/// One image's [`AnchorTargets`]: [`match_anchors`], then [`sample_anchor_labels`] with
/// `seed`.
///
/// # Errors
/// As [`match_anchors`].
pub fn label_and_sample_anchors(
    anchors: &[Box4],
    gt: &[Box4],
    matcher: &Matcher,
    batch_size_per_image: usize,
    positive_fraction: f32,
    seed: u64,
) -> Result<AnchorTargets> {
    let m = match_anchors(anchors, gt, matcher)?;
    let labels = sample_anchor_labels(&m.labels, batch_size_per_image, positive_fraction, seed);
    let matched_boxes = if gt.is_empty() {
        vec![[0.0; 4]; anchors.len()]
    } else {
        m.gt_index.iter().map(|&g| gt[g]).collect()
    };
    Ok(AnchorTargets {
        labels,
        matched_boxes,
    })
}
