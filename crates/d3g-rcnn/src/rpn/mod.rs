//! detectron2's region proposal network (`RPN` with `StandardRPNHead`) on the FPN levels
//! p2 … p6.
//!
//! - [`config`]: [`RpnConfig`] (`paper()`, `small()`).
//! - [`head`]: [`RpnHead`], the shared 3×3 conv + objectness and delta 1×1 convs, and the
//!   flattening of its outputs into anchor order.
//! - [`labels`]: the per-image anchor labels and their seeded sample ([`AnchorTargets`]).
//! - [`loss`]: `loss_rpn_cls` and `loss_rpn_loc` ([`RpnLosses`]).
//! - [`proposals`]: the top-k, clip, NMS selection of proposals ([`find_top_proposals`]).
//!
//! [`Rpn::forward`] runs them in detectron2's order: anchors for the feature sizes
//! ([`crate::anchors`]), the head, the losses when ground truth is given, the proposals.

pub mod config;
pub mod head;
pub mod labels;
pub mod loss;
pub mod proposals;

use std::sync::Arc;

use candle_core::Tensor;
use candle_nn::VarBuilder;

pub use config::RpnConfig;
pub use head::{flatten_deltas, flatten_objectness, RpnHead};
pub use labels::{
    image_seed, label_and_sample_anchors, match_anchors, sample_anchor_labels, AnchorTargets,
};
pub use loss::{rpn_losses, RpnLosses};
pub use proposals::{find_top_proposals, image_proposals, stable_topk, ProposalParams};

use crate::anchors::{AnchorGenerator, Anchors};
use crate::error::{RcnnError, Result};
use crate::matcher::Matcher;
use crate::targets::{ImageTargets, Proposals};

/// What [`Rpn::forward`] returns.
#[derive(Debug, Clone)]
pub struct RpnOutput {
    /// One image's proposals each, by descending objectness.
    pub proposals: Vec<Proposals>,
    /// The losses, when ground truth was given.
    pub losses: Option<RpnLosses>,
    /// The head's objectness logits, `(N, R)` in anchor order.
    pub objectness: Tensor,
    /// The head's anchor deltas, `(N, R, 4)` in anchor order.
    pub deltas: Tensor,
    /// The anchors, `R` of them over all levels.
    pub anchors: Arc<Anchors>,
}

/// The region proposal network; see the [module docs](self).
#[derive(Debug, Clone)]
pub struct Rpn {
    config: RpnConfig,
    anchor_generator: AnchorGenerator,
    head: RpnHead,
    matcher: Matcher,
}

impl Rpn {
    /// The RPN of `config`, its head's parameters under `vb` (at the model root) as
    /// `proposal_generator.rpn_head.*`.
    ///
    /// # Errors
    /// [`RcnnError::Param`] for an invalid configuration; [`RcnnError::Candle`] for missing
    /// or misshapen parameters.
    pub fn new(config: RpnConfig, vb: VarBuilder) -> Result<Self> {
        config.validate()?;
        let anchor_generator = AnchorGenerator::new(config.anchors.clone())?;
        let head = RpnHead::new(
            config.in_channels,
            anchor_generator.num_cell_anchors(),
            vb.pp("proposal_generator").pp("rpn_head"),
        )?;
        let [lo, hi] = config.iou_thresholds;
        let matcher = Matcher::new(vec![lo, hi], vec![0, -1, 1], true)?;
        Ok(Self {
            config,
            anchor_generator,
            head,
            matcher,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &RpnConfig {
        &self.config
    }

    /// The head.
    pub fn head(&self) -> &RpnHead {
        &self.head
    }

    /// The anchor generator.
    pub fn anchor_generator(&self) -> &AnchorGenerator {
        &self.anchor_generator
    }

    /// The anchor labels of one image against its ground-truth boxes `gt`, sampled with
    /// `seed`.
    ///
    /// # Errors
    /// As [`label_and_sample_anchors`].
    pub fn anchor_targets(
        &self,
        anchors: &Anchors,
        gt: &[[f32; 4]],
        seed: u64,
    ) -> Result<AnchorTargets> {
        label_and_sample_anchors(
            &anchors.boxes,
            gt,
            &self.matcher,
            self.config.batch_size_per_image,
            self.config.positive_fraction,
            seed,
        )
    }

    /// Runs the RPN on `features` (p2 … p6, each `(N, C, Hi, Wi)`) of images of `image_size`
    /// `(height, width)`. With `targets` (one per image) the losses are computed, image `i`
    /// sampling its anchors with [`image_seed`]`(seed, i)`; `train` picks the training or the
    /// test top-k values.
    ///
    /// # Errors
    /// [`RcnnError::LengthMismatch`] if the feature count differs from the anchor levels or
    /// the targets from the batch; [`RcnnError::Shape`] for features that are not
    /// `(N, C, H, W)` with the configured channels and one batch size; [`RcnnError::Param`]
    /// for an empty image size; [`RcnnError::NaN`] for non-finite ground truth, or non-finite
    /// proposals in training.
    pub fn forward(
        &self,
        features: &[Tensor],
        image_size: (usize, usize),
        targets: Option<&[ImageTargets]>,
        train: bool,
        seed: u64,
    ) -> Result<RpnOutput> {
        let levels = self.config.anchors.num_levels();
        if features.len() != levels {
            return Err(RcnnError::LengthMismatch {
                what: "RPN feature levels",
                got: features.len(),
                expected: levels,
            });
        }
        if image_size.0 == 0 || image_size.1 == 0 {
            return Err(RcnnError::Param(format!("empty image size {image_size:?}")));
        }
        let mut sizes = Vec::with_capacity(levels);
        let mut batch = None;
        for (l, x) in features.iter().enumerate() {
            let &[n, c, h, w] = x.dims() else {
                return Err(RcnnError::Shape(format!(
                    "feature level {l} has shape {:?}, expected (N, C, H, W)",
                    x.dims()
                )));
            };
            if c != self.config.in_channels || *batch.get_or_insert(n) != n {
                return Err(RcnnError::Shape(format!(
                    "feature level {l} has shape {:?}, expected ({}, {}, H, W)",
                    x.dims(),
                    batch.unwrap_or(n),
                    self.config.in_channels
                )));
            }
            sizes.push((h, w));
        }
        let n = batch.unwrap_or(0);
        if let Some(t) = targets {
            if t.len() != n {
                return Err(RcnnError::LengthMismatch {
                    what: "RPN targets",
                    got: t.len(),
                    expected: n,
                });
            }
        }
        let anchors = self.anchor_generator.anchors(&sizes)?;
        let (objectness, deltas) = self.head.forward(features)?;
        let losses = match targets {
            Some(t) => {
                let per_image = t
                    .iter()
                    .enumerate()
                    .map(|(i, t)| self.anchor_targets(&anchors, &t.boxes, image_seed(seed, i)))
                    .collect::<Result<Vec<_>>>()?;
                Some(rpn_losses(
                    &objectness,
                    &deltas,
                    &anchors.boxes,
                    &per_image,
                    self.config.batch_size_per_image,
                )?)
            }
            None => None,
        };
        let params = ProposalParams {
            pre_nms_topk: self.config.pre_nms_topk(train),
            post_nms_topk: self.config.post_nms_topk(train),
            nms_thresh: self.config.nms_thresh,
            min_box_size: self.config.min_box_size,
        };
        let proposals =
            find_top_proposals(&anchors, &objectness, &deltas, image_size, &params, train)?;
        Ok(RpnOutput {
            proposals,
            losses,
            objectness,
            deltas,
            anchors,
        })
    }
}
