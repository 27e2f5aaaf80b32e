//! The R-CNN relation baselines assembled: detectron2's Mask R-CNN R50-FPN
//! ([`RcnnBackbone`], [`Rpn`], [`RoiHeads`]) with one relation head (VMRN, GVMRN or GGNN)
//! on the box pooler's 7×7 maps of object and union boxes (spec §1–§5, §7).
//!
//! - **Training** ([`RcnnModel::losses`]): the five detectron2 losses (`loss_rpn_cls`,
//!   `loss_rpn_loc`, `loss_cls`, `loss_box_reg`, and `loss_mask` for images with masks),
//!   each with weight 1, plus in stage 2 the weighted relation cross-entropy
//!   (`loss_relation`, class weights 0.1 / 1 / 1) of the head run on the **ground-truth**
//!   boxes, as the reference trains it.
//! - **Inference** ([`RcnnModel::predict`]): the detections (score > 0.05, per-class NMS,
//!   at most the configured count per image), the relation head run on **them**, and the
//!   relation scores in our convention: `blocked_by[i][j]` is the probability that
//!   detection j lies on detection i. VMRN's triu pair `(i, j)` gives
//!   `blocked_by[j][i] = P(class 1)` and `blocked_by[i][j] = P(class 2)`; for GVMRN and
//!   GGNN, whose nodes are ordered pairs, `A[s][d]` scores
//!   `max(P_(s,d)(class 1), P_(d,s)(class 2))`, the probabilistic form of their OR rule.
//!
//! Classes: the detector's class index is the category id (as DETR's "max id + 1"
//! `num_classes`), so predictions carry the dataset's ids unchanged.

use std::path::Path;

use candle_core::{DType, Device, Tensor, D};
use candle_nn::{VarBuilder, VarMap};
use serde::{Deserialize, Serialize};

use crate::backbone::{detectron2_pixels, RcnnBackbone, RcnnBackboneConfig};
use crate::error::{RcnnError, Result};
use crate::ggnn_head::{GgnnHead, GgnnHeadConfig};
use crate::graph_input::triu_union_boxes;
use crate::gvmrn_head::{GvmrnHead, GvmrnHeadConfig};
use crate::pairs::{ggnn_labels, gvmrn_labels, triu_pairs, vmrn_labels, Box4};
use crate::relation_loss::relation_loss;
use crate::roi_heads::{RoiHeads, RoiHeadsConfig};
use crate::rpn::{Rpn, RpnConfig};
use crate::targets::ImageTargets;
use crate::vmrn_head::{VmrnHead, VmrnHeadConfig};
use crate::weights::D3G_RELATION_HEAD_PREFIXES;

/// Which relation head a model carries.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RelationKind {
    /// VMRN: pair maps → 3-way classifier (spec §2).
    Vmrn,
    /// GVMRN: a GCN over object and relation nodes (spec §3).
    Gvmrn,
    /// GGNN: per ordered pair, optionally gated graph propagation (spec §4).
    Ggnn,
}

impl RelationKind {
    /// `"vmrn"`, `"gvmrn"` or `"ggnn"`.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Vmrn => "vmrn",
            Self::Gvmrn => "gvmrn",
            Self::Ggnn => "ggnn",
        }
    }
}

/// The relation head's configuration.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RelationHeadConfig {
    /// VMRN's head.
    Vmrn(VmrnHeadConfig),
    /// GVMRN's head.
    Gvmrn(GvmrnHeadConfig),
    /// GGNN's head.
    Ggnn(GgnnHeadConfig),
}

impl RelationHeadConfig {
    /// Which head.
    pub fn kind(&self) -> RelationKind {
        match self {
            Self::Vmrn(_) => RelationKind::Vmrn,
            Self::Gvmrn(_) => RelationKind::Gvmrn,
            Self::Ggnn(_) => RelationKind::Ggnn,
        }
    }

    fn in_channels(&self) -> usize {
        match self {
            Self::Vmrn(c) => c.in_channels,
            Self::Gvmrn(c) => c.in_channels,
            Self::Ggnn(c) => c.in_channels,
        }
    }
}

/// The name prefixes of the relation heads' parameters: the reference's module names,
/// inside its `StandardROIHeads` subclass ([`D3G_RELATION_HEAD_PREFIXES`]).
pub const RELATION_PREFIXES: [&str; 7] = D3G_RELATION_HEAD_PREFIXES;

/// Everything that defines an R-CNN baseline.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RcnnConfig {
    /// ResNet + FPN.
    pub backbone: RcnnBackboneConfig,
    /// The region proposal network.
    pub rpn: RpnConfig,
    /// Box and mask heads.
    pub roi_heads: RoiHeadsConfig,
    /// The relation head.
    pub relation: RelationHeadConfig,
    /// Side of the square model input in pixels.
    pub image_size: usize,
}

impl RcnnConfig {
    /// The paper's baseline: R50-FPN, the reference's RPN and ROI heads, 98 classes
    /// (MetaGraspNetV2's ids run to 97), the paper-size head, 512² input.
    pub fn paper(kind: RelationKind) -> Self {
        let relation = match kind {
            RelationKind::Vmrn => RelationHeadConfig::Vmrn(VmrnHeadConfig::paper()),
            RelationKind::Gvmrn => RelationHeadConfig::Gvmrn(GvmrnHeadConfig::paper()),
            RelationKind::Ggnn => RelationHeadConfig::Ggnn(GgnnHeadConfig::paper()),
        };
        Self {
            backbone: RcnnBackboneConfig::r50_fpn(),
            rpn: RpnConfig::paper(),
            roi_heads: RoiHeadsConfig::paper(98),
            relation,
            image_size: 512,
        }
    }

    /// The small CPU baseline for 128² synthetic images trained from scratch: the small
    /// backbone (FPN 64), RPN and ROI heads of their modules, a mask head of two 32-channel
    /// convolutions (the paper's four of 256 cost ~20× more here, for an auxiliary loss), at
    /// most 20 detections per image (the paper's 50 make 1,225 pairs for the relation head),
    /// and relation heads scaled to 64 channels.
    pub fn small(kind: RelationKind) -> Self {
        let backbone = RcnnBackboneConfig::small();
        let c = backbone.fpn_channels;
        let mut roi_heads = RoiHeadsConfig::small(98);
        roi_heads.mask_conv_dim = 32;
        roi_heads.mask_num_conv = 2;
        // The relation heads run on every pair of detections: 50 detections are 1,225 pairs,
        // about 3 s per image on two cores; 20 are 190.
        roi_heads.detections_per_image = 20;
        Self {
            relation: small_head(kind, c),
            backbone,
            rpn: RpnConfig::small(),
            roi_heads,
            image_size: 128,
        }
    }

    /// A very small baseline for tests: 64² input, a 16-channel FPN on a one-block-per-stage
    /// ResNet, the small RPN, ROI heads with FC 64, 64 ROIs per image and a one-convolution
    /// mask head, and 16-channel relation heads.
    pub fn tiny(kind: RelationKind) -> Self {
        let backbone = RcnnBackboneConfig {
            stem_channels: 8,
            bottleneck_channels: [8, 8, 16, 16],
            out_channels: [16, 32, 48, 64],
            fpn_channels: 16,
            ..RcnnBackboneConfig::small()
        };
        let c = backbone.fpn_channels;
        let rpn = RpnConfig {
            in_channels: c,
            pre_nms_topk_train: 200,
            pre_nms_topk_test: 100,
            post_nms_topk_train: 100,
            post_nms_topk_test: 50,
            ..RpnConfig::small()
        };
        let roi_heads = RoiHeadsConfig {
            in_channels: c,
            canonical_box_size: 28.0,
            fc_dim: 64,
            batch_size_per_image: 64,
            mask_conv_dim: c,
            mask_num_conv: 1,
            ..RoiHeadsConfig::small(98)
        };
        Self {
            relation: small_head(kind, c),
            backbone,
            rpn,
            roi_heads,
            image_size: 64,
        }
    }

    /// This configuration with `planes` input planes (4: RGB-D, the depth plane's stem
    /// weights start at zero).
    pub fn with_input_channels(mut self, planes: usize) -> Self {
        self.backbone.input_channels = planes;
        self
    }

    /// Which relation head.
    pub fn kind(&self) -> RelationKind {
        self.relation.kind()
    }

    /// Planes of the input: 3 (RGB) or 4 (RGB-D).
    pub fn input_channels(&self) -> usize {
        self.backbone.input_channels
    }

    /// Whether the detector trains a mask head (and so the loader must read masks).
    pub fn uses_masks(&self) -> bool {
        self.roi_heads.mask_on
    }

    /// The class count of the box head (category ids below it).
    pub fn num_classes(&self) -> usize {
        self.roi_heads.num_classes
    }

    /// Whether parameter `name` belongs to the relation head.
    pub fn is_relation_parameter(&self, name: &str) -> bool {
        RELATION_PREFIXES.iter().any(|p| name.starts_with(p))
    }

    /// Checks that the parts fit together.
    ///
    /// # Errors
    /// [`RcnnError::Param`] naming the mismatch.
    pub fn validate(&self) -> Result<()> {
        self.backbone.validate()?;
        self.rpn.validate()?;
        self.roi_heads.validate()?;
        let c = self.backbone.fpn_channels;
        for (what, got) in [
            ("rpn.in_channels", self.rpn.in_channels),
            ("roi_heads.in_channels", self.roi_heads.in_channels),
            ("relation in_channels", self.relation.in_channels()),
        ] {
            if got != c {
                return Err(RcnnError::Param(format!(
                    "{what} is {got} but the FPN has {c} channels"
                )));
            }
        }
        if self.image_size == 0 || !self.image_size.is_multiple_of(64) || self.image_size > 4096 {
            return Err(RcnnError::Param(format!(
                "image_size {} must be a positive multiple of 64 up to 4096 (FPN p6 has stride 64)",
                self.image_size
            )));
        }
        Ok(())
    }
}

/// The paper's relation heads with every width scaled by `c / 256`, at least 16 (VMRN's
/// last convolution, 64 wide in the paper, would otherwise leave a handful of features).
fn small_head(kind: RelationKind, c: usize) -> RelationHeadConfig {
    let scale = |w: usize| (w * c / 256).max(16);
    match kind {
        RelationKind::Vmrn => RelationHeadConfig::Vmrn(VmrnHeadConfig {
            in_channels: c,
            widths: VmrnHeadConfig::paper().widths.map(scale),
            fc: VmrnHeadConfig::paper().fc.map(scale),
        }),
        RelationKind::Gvmrn => RelationHeadConfig::Gvmrn(GvmrnHeadConfig {
            in_channels: c,
            hidden: scale(GvmrnHeadConfig::paper().hidden),
        }),
        RelationKind::Ggnn => RelationHeadConfig::Ggnn(GgnnHeadConfig {
            in_channels: c,
            hidden: c,
            cls_hidden: scale(GgnnHeadConfig::paper().cls_hidden),
            ..GgnnHeadConfig::paper()
        }),
    }
}

enum RelationHead {
    Vmrn(VmrnHead),
    Gvmrn(GvmrnHead),
    Ggnn(GgnnHead),
}

/// One image's detections and relation scores, in the model input's pixel frame.
#[derive(Debug, Clone, PartialEq)]
pub struct RcnnPrediction {
    /// `[x1, y1, x2, y2]` per detection, by descending score.
    pub boxes: Vec<Box4>,
    /// Category id per detection.
    pub labels: Vec<u32>,
    /// Class score per detection.
    pub scores: Vec<f32>,
    /// `blocked_by[i][j]`: the probability that detection j lies on detection i.
    pub blocked_by: Vec<Vec<f64>>,
}

/// An R-CNN baseline.
pub struct RcnnModel {
    config: RcnnConfig,
    backbone: RcnnBackbone,
    rpn: Rpn,
    roi_heads: RoiHeads,
    relation: RelationHead,
    device: Device,
}

impl RcnnModel {
    /// Builds the model from `vb` (at the root; detectron2's and the reference heads'
    /// parameter names).
    ///
    /// # Errors
    /// An invalid configuration, or missing / misshapen parameters.
    pub fn new(config: &RcnnConfig, vb: VarBuilder) -> Result<Self> {
        config.validate()?;
        // The reference's relation heads live in its `StandardROIHeads` subclass.
        let head_vb = vb.pp("roi_heads");
        let relation = match config.relation {
            RelationHeadConfig::Vmrn(c) => RelationHead::Vmrn(VmrnHead::new(c, head_vb)?),
            RelationHeadConfig::Gvmrn(c) => RelationHead::Gvmrn(GvmrnHead::new(c, head_vb)?),
            RelationHeadConfig::Ggnn(c) => RelationHead::Ggnn(GgnnHead::new(c, head_vb)?),
        };
        Ok(Self {
            backbone: RcnnBackbone::new(&config.backbone, vb.clone())?,
            rpn: Rpn::new(config.rpn.clone(), vb.clone())?,
            roi_heads: RoiHeads::new(config.roi_heads.clone(), vb.clone())?,
            relation,
            device: vb.device().clone(),
            config: config.clone(),
        })
    }

    /// The configuration.
    pub fn config(&self) -> &RcnnConfig {
        &self.config
    }

    /// The device of the weights.
    pub fn device(&self) -> &Device {
        &self.device
    }

    fn check_images(&self, images: &Tensor) -> Result<()> {
        let s = self.config.image_size;
        let c = self.config.input_channels();
        match images.dims() {
            &[_, ch, h, w] if ch == c && h == s && w == s => Ok(()),
            d => Err(RcnnError::Shape(format!(
                "images must be (B, {c}, {s}, {s}), got {d:?}"
            ))),
        }
    }

    /// The relation head's logits for `boxes` (one list per image), from the box pooler's 7×7
    /// maps of the boxes and of their triu pairs' union boxes: one row per pair node in the
    /// head's order, image after image.
    fn relation_logits(
        &self,
        features: &[Tensor],
        boxes: &[Vec<Box4>],
        train: bool,
    ) -> Result<Tensor> {
        let pooler = self.roi_heads.box_pooler();
        let counts: Vec<usize> = boxes.iter().map(Vec::len).collect();
        let objects = pooler.forward(features, boxes)?;
        let unions: Vec<Vec<Box4>> = boxes
            .iter()
            .map(|b| triu_union_boxes(b))
            .collect::<Result<_>>()?;
        let union_maps = pooler.forward(features, &unions)?;
        match &self.relation {
            RelationHead::Vmrn(head) => {
                let (mut subject, mut object) = (Vec::new(), Vec::new());
                let mut offset = 0u32;
                for &n in &counts {
                    for (i, j) in triu_pairs(n)? {
                        subject.push(offset + i as u32);
                        object.push(offset + j as u32);
                    }
                    offset += n as u32;
                }
                if subject.is_empty() {
                    return Ok(Tensor::zeros((0, 3), objects.dtype(), objects.device())?);
                }
                let index = |v: Vec<u32>| {
                    let len = v.len();
                    Tensor::from_vec(v, len, objects.device())
                };
                let x = Tensor::cat(
                    &[
                        objects.index_select(&index(subject)?, 0)?,
                        objects.index_select(&index(object)?, 0)?,
                        union_maps,
                    ],
                    1,
                )?;
                head.forward(&x, train)
            }
            RelationHead::Gvmrn(head) => head.forward(&objects, &union_maps, &counts, train),
            RelationHead::Ggnn(head) => head.forward(&objects, &union_maps, &counts, train),
        }
    }

    /// The 3-way labels of each image's ground-truth graph, in the head's node order.
    fn relation_labels(&self, graphs: &[Vec<Vec<u8>>]) -> Result<Vec<u8>> {
        let mut labels = Vec::new();
        for g in graphs {
            labels.extend(match self.config.kind() {
                RelationKind::Vmrn => vmrn_labels(g)?,
                RelationKind::Gvmrn => gvmrn_labels(g)?,
                RelationKind::Ggnn => ggnn_labels(g)?,
            });
        }
        Ok(labels)
    }

    /// The losses of one training step: `images` `(B, C, S, S)` as the loader gives them
    /// (ImageNet-normalised), one target and one blocked-by graph per image; with
    /// `with_relation` (stage 2) also the relation loss; `seed` drives the anchor and ROI
    /// subsampling. Named scalar tensors, each to be added with weight 1.
    ///
    /// # Errors
    /// Inputs that do not match the configuration, bad targets, candle failures.
    pub fn losses(
        &self,
        images: &Tensor,
        targets: &[ImageTargets],
        graphs: &[Vec<Vec<u8>>],
        with_relation: bool,
        seed: u64,
    ) -> Result<Vec<(String, Tensor)>> {
        self.check_images(images)?;
        let b = images.dim(0)?;
        for (what, got) in [("targets", targets.len()), ("graphs", graphs.len())] {
            if got != b {
                return Err(RcnnError::LengthMismatch {
                    what,
                    got,
                    expected: b,
                });
            }
        }
        for (t, g) in targets.iter().zip(graphs) {
            t.validate(self.config.num_classes())?;
            if g.len() != t.boxes.len() {
                return Err(RcnnError::BadGraph(format!(
                    "a graph of {} objects for {} boxes",
                    g.len(),
                    t.boxes.len()
                )));
            }
        }
        let size = (self.config.image_size, self.config.image_size);
        let x = detectron2_pixels(images)?;
        let features = self.backbone.forward(&x, true)?;
        let rpn = self
            .rpn
            .forward(&features, size, Some(targets), true, seed)?;
        let rpn_losses = rpn
            .losses
            .ok_or_else(|| RcnnError::Param("the RPN returned no losses".into()))?;
        let roi =
            self.roi_heads
                .losses(&features[..4], &rpn.proposals, size, targets, seed ^ 0x5eed)?;
        let mut terms = vec![
            ("loss_rpn_cls".to_string(), rpn_losses.loss_rpn_cls),
            ("loss_rpn_loc".to_string(), rpn_losses.loss_rpn_loc),
            ("loss_cls".to_string(), roi.loss_cls),
            ("loss_box_reg".to_string(), roi.loss_box_reg),
        ];
        if let Some(mask) = roi.loss_mask {
            terms.push(("loss_mask".to_string(), mask));
        }
        if with_relation {
            let boxes: Vec<Vec<Box4>> = targets.iter().map(|t| t.boxes.clone()).collect();
            let logits = self.relation_logits(&features[..4], &boxes, true)?;
            let labels = self.relation_labels(graphs)?;
            terms.push((
                "loss_relation".to_string(),
                relation_loss(&logits, &labels)?.loss,
            ));
        }
        Ok(terms)
    }

    /// The relation scores of given boxes (one list per image, in the model input's pixels):
    /// the relation head alone on them (eval mode), as it trains on ground-truth boxes
    /// ("predicate classification"). `blocked_by[i][j]` is the probability that box j lies
    /// on box i.
    ///
    /// # Errors
    /// Images that do not match the configuration, a box list per image missing, candle
    /// failures.
    pub fn relation_scores_of(
        &self,
        images: &Tensor,
        boxes: &[Vec<Box4>],
    ) -> Result<Vec<Vec<Vec<f64>>>> {
        self.check_images(images)?;
        if boxes.len() != images.dim(0)? {
            return Err(RcnnError::LengthMismatch {
                what: "box lists",
                got: boxes.len(),
                expected: images.dim(0)?,
            });
        }
        let x = detectron2_pixels(images)?;
        let features = self.backbone.forward(&x, false)?;
        let counts: Vec<usize> = boxes.iter().map(Vec::len).collect();
        self.scores_per_image(
            &self.relation_logits(&features[..4], boxes, false)?,
            &counts,
        )
    }

    /// The head's logits (one row per pair node, image after image) as each image's
    /// blocked-by scores.
    fn scores_per_image(&self, logits: &Tensor, counts: &[usize]) -> Result<Vec<Vec<Vec<f64>>>> {
        let probs = if logits.dim(0)? == 0 {
            Vec::new()
        } else {
            candle_nn::ops::softmax(&logits.to_dtype(DType::F64)?, D::Minus1)?.to_vec2::<f64>()?
        };
        let mut out = Vec::with_capacity(counts.len());
        let mut row = 0;
        for &n in counts {
            let nodes = match self.config.kind() {
                RelationKind::Vmrn => n * n.saturating_sub(1) / 2,
                _ => n * n.saturating_sub(1),
            };
            let p = probs
                .get(row..row + nodes)
                .ok_or_else(|| RcnnError::LengthMismatch {
                    what: "relation logit rows",
                    got: probs.len(),
                    expected: row + nodes,
                })?;
            row += nodes;
            out.push(relation_scores(self.config.kind(), n, p)?);
        }
        Ok(out)
    }

    /// Detections and relation scores of `images` `(B, C, S, S)` (eval mode).
    ///
    /// # Errors
    /// Images that do not match the configuration, candle failures.
    pub fn predict(&self, images: &Tensor) -> Result<Vec<RcnnPrediction>> {
        self.check_images(images)?;
        let size = (self.config.image_size, self.config.image_size);
        let x = detectron2_pixels(images)?;
        let features = self.backbone.forward(&x, false)?;
        let rpn = self.rpn.forward(&features, size, None, false, 0)?;
        let detections = self
            .roi_heads
            .detect(&features[..4], &rpn.proposals, size)?;
        let boxes: Vec<Vec<Box4>> = detections.iter().map(|d| d.boxes.clone()).collect();
        let logits = self.relation_logits(&features[..4], &boxes, false)?;
        let counts: Vec<usize> = boxes.iter().map(Vec::len).collect();
        let scores = self.scores_per_image(&logits, &counts)?;
        Ok(detections
            .into_iter()
            .zip(scores)
            .map(|(d, blocked_by)| RcnnPrediction {
                blocked_by,
                labels: d.classes.iter().map(|&c| c as u32).collect(),
                scores: d.scores,
                boxes: d.boxes,
            })
            .collect())
    }
}

/// The blocked-by scores of `n` detections from the head's class probabilities (one row of
/// 3 per pair node, in the head's order); see the [module docs](self).
///
/// # Errors
/// [`RcnnError::LengthMismatch`] for a row count that does not fit `n`.
pub fn relation_scores(kind: RelationKind, n: usize, probs: &[Vec<f64>]) -> Result<Vec<Vec<f64>>> {
    let mut a = vec![vec![0.0f64; n]; n]; // a[s][d]: s lies on d
    match kind {
        RelationKind::Vmrn => {
            let pairs = triu_pairs(n)?;
            check_rows(probs.len(), pairs.len())?;
            for (&(i, j), p) in pairs.iter().zip(probs) {
                a[i][j] = p[1];
                a[j][i] = p[2];
            }
        }
        RelationKind::Gvmrn | RelationKind::Ggnn => {
            let pairs = crate::pairs::ordered_pairs(n)?;
            check_rows(probs.len(), pairs.len())?;
            let index: std::collections::HashMap<(usize, usize), usize> =
                pairs.iter().enumerate().map(|(k, &p)| (p, k)).collect();
            for (&(s, d), p) in pairs.iter().zip(probs) {
                let reverse = &probs[index[&(d, s)]];
                a[s][d] = p[1].max(reverse[2]);
            }
        }
    }
    // blocked_by[i][j] = a[j][i]: j lies on i.
    Ok((0..n).map(|i| (0..n).map(|j| a[j][i]).collect()).collect())
}

fn check_rows(got: usize, expected: usize) -> Result<()> {
    if got != expected {
        return Err(RcnnError::LengthMismatch {
            what: "relation probability rows",
            got,
            expected,
        });
    }
    Ok(())
}

/// What an R-CNN model file's card (`<name>.json` beside `<name>.safetensors`) holds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RcnnCard {
    /// The network.
    pub rcnn: RcnnConfig,
    /// The training step of the weights.
    pub step: u64,
    /// How the weights were made.
    pub note: String,
}

/// Saves every tensor of `varmap` (safetensors, atomically) and `card` beside it.
///
/// # Errors
/// The files cannot be written.
pub fn save_rcnn(varmap: &VarMap, path: &Path, card: &RcnnCard) -> Result<()> {
    d3g_model::weights::save(varmap, path).map_err(|e| RcnnError::File {
        path: path.to_path_buf(),
        problem: e.to_string(),
    })?;
    let card_path = d3g_model::model_files::card_path(path);
    let text = serde_json::to_vec_pretty(card).map_err(|e| RcnnError::File {
        path: card_path.clone(),
        problem: e.to_string(),
    })?;
    d3g_fsio::write_atomic(&card_path, &text).map_err(|e| RcnnError::File {
        path: card_path.clone(),
        problem: e.to_string(),
    })
}

/// The card of the R-CNN model that `path` names (a model file, its card, a checkpoint or
/// run folder, as `d3g eval --checkpoint` takes them), with the weights' path. `None` when
/// nothing there has an R-CNN card (a D3G model, or nothing at all: the D3G loader then
/// says what is missing).
///
/// # Errors
/// An R-CNN card that does not parse or describes an invalid model.
pub fn find_rcnn(path: &Path) -> Result<Option<(std::path::PathBuf, RcnnCard)>> {
    let Ok(weights) = d3g_model::model_files::resolve_weights(path) else {
        return Ok(None);
    };
    let card_path = d3g_model::model_files::card_path(&weights);
    let Ok(text) = std::fs::read(&card_path) else {
        return Ok(None);
    };
    let Ok(value) = serde_json::from_slice::<serde_json::Value>(&text) else {
        return Ok(None);
    };
    if value.get("rcnn").is_none() {
        return Ok(None);
    }
    let file_err = |problem: String| RcnnError::File {
        path: card_path.clone(),
        problem,
    };
    let card: RcnnCard = serde_json::from_value(value)
        .map_err(|e| file_err(format!("not a valid R-CNN model card: {e}")))?;
    card.rcnn
        .validate()
        .map_err(|e| file_err(format!("invalid R-CNN configuration: {e}")))?;
    Ok(Some((weights, card)))
}

/// The R-CNN model that `path` names ([`find_rcnn`]) on `device`, with its weights
/// (strict: every parameter by name and shape).
///
/// # Errors
/// Not an R-CNN model, or weights that do not match the card.
pub fn load_rcnn(path: &Path, device: &Device) -> Result<(RcnnModel, VarMap)> {
    let Some((weights, card)) = find_rcnn(path)? else {
        return Err(RcnnError::File {
            path: path.to_path_buf(),
            problem: "no R-CNN model card found there (a D3G model, or no model)".into(),
        });
    };
    load_rcnn_files(&weights, &card, device)
}

/// The R-CNN model of `card` on `device` with the weights of `weights` (strict), for a
/// caller that has found both already ([`find_rcnn`]).
///
/// # Errors
/// Weights that do not match the card.
pub fn load_rcnn_files(
    weights: &Path,
    card: &RcnnCard,
    device: &Device,
) -> Result<(RcnnModel, VarMap)> {
    let varmap = VarMap::new();
    let vb = VarBuilder::from_varmap(&varmap, DType::F32, device);
    let model = RcnnModel::new(&card.rcnn, vb)?;
    d3g_model::weights::load_into(&varmap, weights, &d3g_model::weights::LoadOptions::strict())
        .map_err(|e| RcnnError::File {
            path: weights.to_path_buf(),
            problem: e.to_string(),
        })?;
    Ok((model, varmap))
}
