//! detectron2's `StandardROIHeads` of Mask R-CNN R50-FPN: the box head on 7×7 ROIAlignV2
//! pools of p2–p5 and the mask head on 14×14 pools, trained on sampled proposals, and the box
//! head's inference.
//!
//! Training ([`RoiHeads::forward`] with `train`): per image [`RoiSampling::sample`] (the
//! proposals plus the ground truth, matched at IoU 0.5, subsampled with the seed
//! [`image_seed`]`(seed, i)`); the box pooler and head on all sampled ROIs; `loss_cls` and
//! `loss_box_reg` of [`fast_rcnn_losses`]; with the mask head on, for the images whose targets
//! carry masks, the mask pooler and head on their foreground ROIs and `loss_mask` of
//! [`mask_rcnn_loss`] against the 28×28 [`mask_targets`] of each ROI's matched object (no
//! `loss_mask` when no image has masks, as those images contribute none).
//!
//! Inference: the box pooler and head on all proposals, then [`fast_rcnn_inference`] per image.
//! Masks are not predicted at inference (no metric of this project uses them; the mask head
//! only adds its auxiliary training loss).

use candle_core::Tensor;
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

use crate::box_coder::BoxCoder;
use crate::box_head::{
    fast_rcnn_inference, fast_rcnn_losses, BoxHead, Detections, InferenceParams,
};
use crate::boxes::Box4;
use crate::error::{RcnnError, Result};
use crate::mask_head::{mask_rcnn_loss, mask_targets, MaskHead};
use crate::pooler::RoiPooler;
use crate::roi_sampling::{RoiSampling, SampledRois};
pub use crate::sampling::image_seed;
use crate::targets::{ImageTargets, Proposals};

/// The ROI heads' configuration (detectron2's `MODEL.ROI_HEADS`, `ROI_BOX_HEAD`,
/// `ROI_MASK_HEAD` and `TEST.DETECTIONS_PER_IMAGE` of D3G's Mask R-CNN R50-FPN).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RoiHeadsConfig {
    /// Object classes `K` (without background; the box head has `K + 1` logits).
    pub num_classes: usize,
    /// Channels of the FPN maps (256).
    pub in_channels: usize,
    /// Strides of the pooled FPN levels, finest first (p2–p5: 4, 8, 16, 32).
    pub strides: Vec<usize>,
    /// The box size the pooler maps to level 4 (224).
    pub canonical_box_size: f64,
    /// Bins per side of the box pooler (7).
    pub box_pooler_resolution: usize,
    /// Width of the box head's two FC layers (1024).
    pub fc_dim: usize,
    /// Sampled ROIs per image (512).
    pub batch_size_per_image: usize,
    /// Largest foreground fraction of them (0.25).
    pub positive_fraction: f32,
    /// Whether the ground-truth boxes join the proposals in training (true).
    pub proposal_append_gt: bool,
    /// Test-time score threshold (0.05).
    pub score_thresh: f32,
    /// Test-time per-class NMS threshold (0.5).
    pub nms_thresh: f64,
    /// Detections kept per image (50).
    pub detections_per_image: usize,
    /// Whether the mask head is built and trained.
    pub mask_on: bool,
    /// Bins per side of the mask pooler (14; the masks are twice that).
    pub mask_pooler_resolution: usize,
    /// Channels of the mask head's convolutions (256).
    pub mask_conv_dim: usize,
    /// Number of 3×3 convolutions of the mask head (4).
    pub mask_num_conv: usize,
}

impl RoiHeadsConfig {
    /// detectron2's Mask R-CNN R50-FPN heads as D3G configures them: 256 channels on p2–p5,
    /// canonical box 224, 7×7 box pools, FC 1024, 512 ROIs per image at 0.25 foreground, score
    /// 0.05, NMS 0.5, 50 detections, mask head on (14×14 pools, 4 convolutions of 256, 28×28
    /// masks).
    pub fn paper(num_classes: usize) -> Self {
        Self {
            num_classes,
            in_channels: 256,
            strides: vec![4, 8, 16, 32],
            canonical_box_size: 224.0,
            box_pooler_resolution: 7,
            fc_dim: 1024,
            batch_size_per_image: 512,
            positive_fraction: 0.25,
            proposal_append_gt: true,
            score_thresh: 0.05,
            nms_thresh: 0.5,
            detections_per_image: 50,
            mask_on: true,
            mask_pooler_resolution: 14,
            mask_conv_dim: 256,
            mask_num_conv: 4,
        }
    }

    /// Heads for 128×128 images trained from scratch on the CPU: 64-channel maps, FC 256,
    /// 128 ROIs per image, the mask head on with 64-channel convolutions. The canonical box
    /// is 56 = 224 · 128 / 512, so that a box takes the level its 4× larger counterpart takes
    /// on the paper's 512×512 input; the rest as [`paper`](Self::paper).
    ///
    /// With 97 classes, batch 8 and ~32 foreground ROIs per image, the box path's forward and
    /// backward take ~0.1 s on 2 cores; the mask head (four 3×3 convolutions at 14×14 on every
    /// foreground ROI) ~2 s, so `mask_on = false` is the cheap variant when only detection
    /// matters.
    pub fn small(num_classes: usize) -> Self {
        Self {
            in_channels: 64,
            canonical_box_size: 56.0,
            fc_dim: 256,
            batch_size_per_image: 128,
            mask_conv_dim: 64,
            ..Self::paper(num_classes)
        }
    }

    /// Checks the values.
    ///
    /// # Errors
    /// [`RcnnError::Param`] naming the first bad field.
    pub fn validate(&self) -> Result<()> {
        let bad = |what: &str| Err(RcnnError::Param(format!("ROI heads config: {what}")));
        if self.num_classes == 0 {
            return bad("num_classes must be positive");
        }
        if self.in_channels == 0 || self.fc_dim == 0 || self.box_pooler_resolution == 0 {
            return bad("in_channels, fc_dim and box_pooler_resolution must be positive");
        }
        if self.batch_size_per_image == 0 {
            return bad("batch_size_per_image must be positive");
        }
        if !(0.0..=1.0).contains(&self.positive_fraction) {
            return bad("positive_fraction must be in [0, 1]");
        }
        if !self.score_thresh.is_finite() || !(0.0..=1.0).contains(&self.nms_thresh) {
            return bad("score_thresh must be finite and nms_thresh in [0, 1]");
        }
        if self.mask_on && (self.mask_pooler_resolution == 0 || self.mask_conv_dim == 0) {
            return bad("mask_pooler_resolution and mask_conv_dim must be positive");
        }
        RoiPooler::new(
            self.box_pooler_resolution,
            &self.strides,
            self.canonical_box_size,
        )?;
        Ok(())
    }

    /// The sampling parameters.
    pub fn sampling(&self) -> RoiSampling {
        RoiSampling {
            batch_size_per_image: self.batch_size_per_image,
            positive_fraction: self.positive_fraction,
            proposal_append_gt: self.proposal_append_gt,
        }
    }

    /// The test-time parameters.
    pub fn inference(&self) -> InferenceParams {
        InferenceParams {
            score_thresh: self.score_thresh,
            nms_thresh: self.nms_thresh,
            detections_per_image: self.detections_per_image,
        }
    }
}

/// The training losses of the ROI heads (scalars, weight 1 each in the total).
#[derive(Debug, Clone)]
pub struct RoiHeadsLosses {
    /// Softmax cross-entropy of the box classifier.
    pub loss_cls: Tensor,
    /// L1 box regression loss.
    pub loss_box_reg: Tensor,
    /// Mask BCE, when the mask head is on and some image has masks.
    pub loss_mask: Option<Tensor>,
}

/// What [`RoiHeads::forward`] returns.
#[derive(Debug, Clone)]
pub enum RoiHeadsOutput {
    /// Training: the losses.
    Losses(RoiHeadsLosses),
    /// Inference: the detections of each image.
    Detections(Vec<Detections>),
}

/// detectron2's `StandardROIHeads` (box head, optional mask head); see the [module
/// docs](self).
#[derive(Debug, Clone)]
pub struct RoiHeads {
    config: RoiHeadsConfig,
    box_pooler: RoiPooler,
    box_head: BoxHead,
    mask_pooler: Option<RoiPooler>,
    mask_head: Option<MaskHead>,
    coder: BoxCoder,
}

impl RoiHeads {
    /// Builds the heads from `vb` at the model root (parameters under `roi_heads.`).
    ///
    /// # Errors
    /// An invalid config; missing or misshapen parameters.
    pub fn new(config: RoiHeadsConfig, vb: VarBuilder) -> Result<Self> {
        config.validate()?;
        let vb = vb.pp("roi_heads");
        let box_pooler = RoiPooler::new(
            config.box_pooler_resolution,
            &config.strides,
            config.canonical_box_size,
        )?;
        let box_head = BoxHead::new(
            config.in_channels,
            config.box_pooler_resolution,
            config.fc_dim,
            config.num_classes,
            vb.clone(),
        )?;
        let (mask_pooler, mask_head) = if config.mask_on {
            let pooler = RoiPooler::new(
                config.mask_pooler_resolution,
                &config.strides,
                config.canonical_box_size,
            )?;
            let head = MaskHead::new(
                config.in_channels,
                config.mask_conv_dim,
                config.mask_num_conv,
                config.num_classes,
                vb.pp("mask_head"),
            )?;
            (Some(pooler), Some(head))
        } else {
            (None, None)
        };
        Ok(Self {
            config,
            box_pooler,
            box_head,
            mask_pooler,
            mask_head,
            coder: BoxCoder::roi_heads(),
        })
    }

    /// The configuration.
    pub fn config(&self) -> &RoiHeadsConfig {
        &self.config
    }

    /// The box head's pooler (7×7 ROIAlignV2 on p2–p5; the relation heads pool with it too).
    pub fn box_pooler(&self) -> &RoiPooler {
        &self.box_pooler
    }

    /// The box head's layers.
    pub fn box_head(&self) -> &BoxHead {
        &self.box_head
    }

    /// The mask head, when on.
    pub fn mask_head(&self) -> Option<&MaskHead> {
        self.mask_head.as_ref()
    }

    fn check_features(&self, features: &[Tensor], n: usize) -> Result<()> {
        if features.len() != self.config.strides.len() {
            return Err(RcnnError::LengthMismatch {
                what: "ROI heads feature maps",
                got: features.len(),
                expected: self.config.strides.len(),
            });
        }
        for (l, f) in features.iter().enumerate() {
            let d = f.dims();
            if d.len() != 4 || d[0] != n || d[1] != self.config.in_channels {
                return Err(RcnnError::Shape(format!(
                    "ROI heads level {l}: {d:?}, expected ({n}, {}, H, W)",
                    self.config.in_channels
                )));
            }
        }
        Ok(())
    }

    /// The losses of one training step on `features` (p2–p5, `(N, C, H_l, W_l)`),
    /// `proposals` and `targets` (one per image), sampled with `seed`.
    ///
    /// # Errors
    /// As [`forward`](Self::forward).
    pub fn losses(
        &self,
        features: &[Tensor],
        proposals: &[Proposals],
        image_size: (usize, usize),
        targets: &[ImageTargets],
        seed: u64,
    ) -> Result<RoiHeadsLosses> {
        if targets.len() != proposals.len() {
            return Err(RcnnError::LengthMismatch {
                what: "targets",
                got: targets.len(),
                expected: proposals.len(),
            });
        }
        let sampling = self.config.sampling();
        let k = self.config.num_classes;
        let sampled = proposals
            .iter()
            .zip(targets)
            .enumerate()
            .map(|(i, (p, t))| sampling.sample(&p.boxes, t, k, image_seed(seed, i)))
            .collect::<Result<Vec<SampledRois>>>()?;
        let boxes: Vec<&[Box4]> = sampled.iter().map(|s| s.boxes.as_slice()).collect();
        let pooled = self.box_pooler.forward(features, &boxes)?;
        let (logits, deltas) = self.box_head.forward(&pooled)?;
        let (loss_cls, loss_box_reg) = fast_rcnn_losses(&logits, &deltas, &sampled, &self.coder)?;
        let loss_mask = match (&self.mask_pooler, &self.mask_head) {
            (Some(pooler), Some(head)) if targets.iter().any(|t| t.masks.is_some()) => {
                Some(self.mask_loss(pooler, head, features, image_size, targets, &sampled)?)
            }
            _ => None,
        };
        Ok(RoiHeadsLosses {
            loss_cls,
            loss_box_reg,
            loss_mask,
        })
    }

    fn mask_loss(
        &self,
        pooler: &RoiPooler,
        head: &MaskHead,
        features: &[Tensor],
        image_size: (usize, usize),
        targets: &[ImageTargets],
        sampled: &[SampledRois],
    ) -> Result<Tensor> {
        let side = 2 * self.config.mask_pooler_resolution;
        let mut boxes: Vec<Vec<Box4>> = Vec::with_capacity(sampled.len());
        let mut classes = Vec::new();
        let mut goal = Vec::new();
        for (i, (s, t)) in sampled.iter().zip(targets).enumerate() {
            let Some(masks) = &t.masks else {
                boxes.push(Vec::new());
                continue;
            };
            if masks.size != image_size {
                return Err(RcnnError::Shape(format!(
                    "image {i}: masks of {:?} on an image of {image_size:?}",
                    masks.size
                )));
            }
            let fg: Vec<usize> = (0..s.len()).filter(|&j| s.gt_index[j].is_some()).collect();
            let b: Vec<Box4> = fg.iter().map(|&j| s.boxes[j]).collect();
            let objects: Vec<usize> = fg.iter().filter_map(|&j| s.gt_index[j]).collect();
            goal.extend(mask_targets(masks, &objects, &b, side)?);
            classes.extend(fg.iter().map(|&j| s.classes[j]));
            boxes.push(b);
        }
        let f = classes.len();
        let pooled = pooler.forward(features, &boxes)?;
        let logits = head.forward(&pooled)?;
        let goal = Tensor::from_vec(goal, (f, side, side), logits.device())?;
        mask_rcnn_loss(&logits, &classes, &goal)
    }

    /// The detections of each image from `features` and `proposals`.
    ///
    /// # Errors
    /// As [`forward`](Self::forward).
    pub fn detect(
        &self,
        features: &[Tensor],
        proposals: &[Proposals],
        image_size: (usize, usize),
    ) -> Result<Vec<Detections>> {
        let boxes: Vec<&[Box4]> = proposals.iter().map(|p| p.boxes.as_slice()).collect();
        let pooled = self.box_pooler.forward(features, &boxes)?;
        let (logits, deltas) = self.box_head.forward(&pooled)?;
        let params = self.config.inference();
        let mut start = 0;
        let mut out = Vec::with_capacity(proposals.len());
        for p in proposals {
            let n = p.boxes.len();
            out.push(fast_rcnn_inference(
                &logits.narrow(0, start, n)?,
                &deltas.narrow(0, start, n)?,
                &p.boxes,
                image_size,
                &params,
                &self.coder,
            )?);
            start += n;
        }
        Ok(out)
    }

    /// Training (`train`, with `targets`): the losses; inference: the detections. `features`
    /// are p2–p5 `(N, C, H_l, W_l)`, `proposals` one per image, `image_size` the `(height,
    /// width)` of the model input, `seed` the ROI subsampling seed.
    ///
    /// # Errors
    /// Maps of the wrong count or shape, a proposal or target list not one per image, training
    /// without targets, bad targets or proposals, masks of another size than the image.
    pub fn forward(
        &self,
        features: &[Tensor],
        proposals: &[Proposals],
        image_size: (usize, usize),
        targets: Option<&[ImageTargets]>,
        train: bool,
        seed: u64,
    ) -> Result<RoiHeadsOutput> {
        self.check_features(features, proposals.len())?;
        if train {
            let targets = targets
                .ok_or_else(|| RcnnError::Param("ROI heads training needs targets".into()))?;
            Ok(RoiHeadsOutput::Losses(
                self.losses(features, proposals, image_size, targets, seed)?,
            ))
        } else {
            Ok(RoiHeadsOutput::Detections(
                self.detect(features, proposals, image_size)?,
            ))
        }
    }
}
