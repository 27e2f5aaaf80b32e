//! detectron2's `StandardROIHeads.label_and_sample_proposals`: per image, the proposals with
//! the ground-truth boxes appended, matched to the ground truth by IoU and subsampled into the
//! ROIs the box and mask heads train on.
//!
//! Per image: the candidate boxes are the proposals followed by the ground-truth boxes
//! (`proposal_append_gt`); the IoU matrix ground truth × candidates goes through
//! [`Matcher::roi_heads`] (IoU ≥ 0.5 foreground, else background, no low-quality matches); a
//! foreground candidate takes its matched object's class, a background one the background class
//! `K` (the class count); [`subsample_labels`] keeps at most `batch_size_per_image` candidates,
//! at most `positive_fraction` of them foreground. The result lists the chosen foreground
//! candidates first, then the background ones (each group ascending), as detectron2's
//! `cat([sampled_fg_idxs, sampled_bg_idxs])`. An image without ground truth has only
//! background.

use crate::boxes::{pairwise_iou, Box4};
use crate::error::{RcnnError, Result};
use crate::matcher::Matcher;
use crate::sampling::subsample_labels;
use crate::targets::ImageTargets;

/// The sampled ROIs of one image: their boxes and training labels.
#[derive(Debug, Clone, PartialEq)]
pub struct SampledRois {
    /// The ROI boxes (pixel `[x1, y1, x2, y2]`).
    pub boxes: Vec<Box4>,
    /// The class of each ROI: the matched object's class for foreground, `num_classes`
    /// (background) otherwise.
    pub classes: Vec<usize>,
    /// The matched ground-truth object of each foreground ROI (`None` for background).
    pub gt_index: Vec<Option<usize>>,
    /// The matched ground-truth box of each foreground ROI (`None` for background).
    pub gt_boxes: Vec<Option<Box4>>,
}

impl SampledRois {
    /// The number of ROIs.
    pub fn len(&self) -> usize {
        self.boxes.len()
    }

    /// Whether there is no ROI.
    pub fn is_empty(&self) -> bool {
        self.boxes.is_empty()
    }

    /// Checks that every list has one entry per ROI, classes are at most `num_classes`, and
    /// that exactly the foreground ROIs (class below `num_classes`) have a matched object.
    ///
    /// # Errors
    /// [`RcnnError::LengthMismatch`] or [`RcnnError::Param`].
    pub fn validate(&self, num_classes: usize) -> Result<()> {
        let n = self.boxes.len();
        for (what, got) in [
            ("sampled classes", self.classes.len()),
            ("sampled gt_index", self.gt_index.len()),
            ("sampled gt_boxes", self.gt_boxes.len()),
        ] {
            if got != n {
                return Err(RcnnError::LengthMismatch {
                    what,
                    got,
                    expected: n,
                });
            }
        }
        for i in 0..n {
            let c = self.classes[i];
            if c > num_classes {
                return Err(RcnnError::Param(format!(
                    "sampled ROI {i}: class {c} above the background class {num_classes}"
                )));
            }
            let fg = c < num_classes;
            if fg != self.gt_index[i].is_some() || fg != self.gt_boxes[i].is_some() {
                return Err(RcnnError::Param(format!(
                    "sampled ROI {i}: class {c} but a matched object {:?}",
                    self.gt_index[i]
                )));
            }
        }
        Ok(())
    }
}

/// How the ROIs of an image are sampled (detectron2's `ROI_HEADS.BATCH_SIZE_PER_IMAGE`,
/// `POSITIVE_FRACTION`, `PROPOSAL_APPEND_GT`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RoiSampling {
    /// ROIs kept per image (512).
    pub batch_size_per_image: usize,
    /// The largest fraction of them that is foreground (0.25).
    pub positive_fraction: f32,
    /// Whether the ground-truth boxes are added to the proposals (true).
    pub proposal_append_gt: bool,
}

impl RoiSampling {
    /// Labels and samples the ROIs of one image (see the [module docs](self)); `seed` seeds the
    /// subsampling.
    ///
    /// # Errors
    /// Targets that fail [`ImageTargets::validate`], a non-finite proposal coordinate
    /// ([`RcnnError::NaN`]).
    pub fn sample(
        &self,
        proposals: &[Box4],
        targets: &ImageTargets,
        num_classes: usize,
        seed: u64,
    ) -> Result<SampledRois> {
        targets.validate(num_classes)?;
        if let Some(index) = proposals
            .iter()
            .position(|b| b.iter().any(|v| !v.is_finite()))
        {
            return Err(RcnnError::NaN {
                what: "proposal",
                index,
            });
        }
        let mut candidates = proposals.to_vec();
        if self.proposal_append_gt {
            candidates.extend_from_slice(&targets.boxes);
        }
        let n_gt = targets.boxes.len();
        let iou = pairwise_iou(&targets.boxes, &candidates);
        let matches = Matcher::roi_heads().assign(&iou, n_gt, candidates.len())?;
        let sampled = subsample_labels(
            &matches.labels,
            self.batch_size_per_image,
            self.positive_fraction,
            seed,
        );
        let mut out = SampledRois {
            boxes: Vec::new(),
            classes: Vec::new(),
            gt_index: Vec::new(),
            gt_boxes: Vec::new(),
        };
        for &i in &sampled.foreground {
            let g = matches.gt_index[i];
            out.boxes.push(candidates[i]);
            out.classes.push(targets.classes[g]);
            out.gt_index.push(Some(g));
            out.gt_boxes.push(Some(targets.boxes[g]));
        }
        for &i in &sampled.background {
            out.boxes.push(candidates[i]);
            out.classes.push(num_classes);
            out.gt_index.push(None);
            out.gt_boxes.push(None);
        }
        Ok(out)
    }
}
