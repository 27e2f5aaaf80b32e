//! The RPN's configuration, [`RpnConfig`].

use serde::{Deserialize, Serialize};

use crate::anchors::AnchorConfig;
use crate::error::{RcnnError, Result};

/// Everything the RPN needs besides its weights (detectron2's `MODEL.RPN` and
/// `MODEL.ANCHOR_GENERATOR`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RpnConfig {
    /// Channels of every input feature map (the FPN width).
    pub in_channels: usize,
    /// The anchors (levels, sizes, ratios, strides).
    pub anchors: AnchorConfig,
    /// The matcher's IoU thresholds `[background below, foreground from]` (0.3, 0.7); in
    /// between is ignored, and each ground truth's best anchors are promoted to foreground.
    pub iou_thresholds: [f32; 2],
    /// Anchors sampled per image for the losses (256); also the losses' normaliser per image.
    pub batch_size_per_image: usize,
    /// The largest foreground share of the sample (0.5).
    pub positive_fraction: f32,
    /// Per level, the anchors kept by objectness before NMS in training (2000).
    pub pre_nms_topk_train: usize,
    /// The same at test time (1000).
    pub pre_nms_topk_test: usize,
    /// Proposals kept per image after NMS in training (1000).
    pub post_nms_topk_train: usize,
    /// The same at test time (1000).
    pub post_nms_topk_test: usize,
    /// NMS IoU threshold, applied within each level (0.7).
    pub nms_thresh: f32,
    /// Proposals whose width or height is not above this are dropped (0, in pixels).
    pub min_box_size: f32,
}

impl RpnConfig {
    /// The paper's RPN (detectron2's defaults for R50-FPN): 256 channels, anchors 32 … 512 on
    /// p2 … p6 with ratios 0.5 / 1 / 2, IoU 0.3 / 0.7, 256 anchors per image at half
    /// foreground, pre-NMS top 2000 per level in training and 1000 at test, post-NMS top
    /// 1000 in both, NMS 0.7, no minimum size.
    pub fn paper() -> Self {
        Self {
            in_channels: 256,
            anchors: AnchorConfig::paper(),
            iou_thresholds: [0.3, 0.7],
            batch_size_per_image: 256,
            positive_fraction: 0.5,
            pre_nms_topk_train: 2000,
            pre_nms_topk_test: 1000,
            post_nms_topk_train: 1000,
            post_nms_topk_test: 1000,
            nms_thresh: 0.7,
            min_box_size: 0.0,
        }
    }

    /// An RPN for 128² images trained from scratch on the CPU: 64 channels; anchors 8, 16, 32,
    /// 64, 128 on strides 4 … 64 (the paper's sizes scaled by a quarter, as the image side is
    /// a quarter of 512, so each anchor still spans the same number of its level's cells);
    /// pre-NMS top 600 per level in training and 300 at test (p2 of a 128² image has 3072
    /// anchors); post-NMS top 300 in training and 100 at test (an image holds at most a few
    /// dozen objects); the paper's matcher, sampling and NMS threshold.
    pub fn small() -> Self {
        Self {
            in_channels: 64,
            anchors: AnchorConfig::fpn_with_sizes(&[8.0, 16.0, 32.0, 64.0, 128.0]),
            pre_nms_topk_train: 600,
            pre_nms_topk_test: 300,
            post_nms_topk_train: 300,
            post_nms_topk_test: 100,
            ..Self::paper()
        }
    }

    /// The pre-NMS top-k per level in training (`train`) or at test time.
    pub fn pre_nms_topk(&self, train: bool) -> usize {
        if train {
            self.pre_nms_topk_train
        } else {
            self.pre_nms_topk_test
        }
    }

    /// The post-NMS top-k per image in training (`train`) or at test time.
    pub fn post_nms_topk(&self, train: bool) -> usize {
        if train {
            self.post_nms_topk_train
        } else {
            self.post_nms_topk_test
        }
    }

    /// Checks the configuration.
    ///
    /// # Errors
    /// [`RcnnError::Param`] for zero channels, invalid anchors, thresholds that are not
    /// `0 ≤ lo ≤ hi ≤ 1`, a zero sample size, a positive fraction outside `[0, 1]`, a zero
    /// top-k, an NMS threshold outside `[0, 1]` or a negative or non-finite minimum size.
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(RcnnError::Param(format!("RPN config: {m}")));
        if self.in_channels == 0 {
            return bad("in_channels must be positive".into());
        }
        self.anchors.validate()?;
        let [lo, hi] = self.iou_thresholds;
        if !(0.0 <= lo && lo <= hi && hi <= 1.0) {
            return bad(format!(
                "IoU thresholds {:?} are not 0 <= lo <= hi <= 1",
                [lo, hi]
            ));
        }
        if self.batch_size_per_image == 0 {
            return bad("batch_size_per_image must be positive".into());
        }
        if !(0.0..=1.0).contains(&self.positive_fraction) {
            return bad(format!(
                "positive_fraction {} is not in [0, 1]",
                self.positive_fraction
            ));
        }
        let topk = [
            self.pre_nms_topk_train,
            self.pre_nms_topk_test,
            self.post_nms_topk_train,
            self.post_nms_topk_test,
        ];
        if topk.contains(&0) {
            return bad(format!("top-k values {topk:?} must be positive"));
        }
        if !(0.0..=1.0).contains(&self.nms_thresh) {
            return bad(format!("nms_thresh {} is not in [0, 1]", self.nms_thresh));
        }
        if !(self.min_box_size.is_finite() && self.min_box_size >= 0.0) {
            return bad(format!(
                "min_box_size {} must be finite and not negative",
                self.min_box_size
            ));
        }
        Ok(())
    }
}

impl Default for RpnConfig {
    fn default() -> Self {
        Self::paper()
    }
}
