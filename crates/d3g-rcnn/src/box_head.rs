//! detectron2's box head (`FastRCNNConvFCHead` with two FC layers and `FastRCNNOutputLayers`):
//! its layers ([`BoxHead`]), its training losses ([`fast_rcnn_losses`]) and its inference
//! ([`fast_rcnn_inference`]).
//!
//! Layers, under detectron2's state-dict names below `roi_heads`: the pooled `(R, C, s, s)`
//! maps flattened (channel-major, as `torch.flatten(x, 1)`) → `box_head.fc1` (`fc_dim`) ReLU →
//! `box_head.fc2` (`fc_dim`) ReLU, then `box_predictor.cls_score` (`K + 1` logits, the last one
//! background) and `box_predictor.bbox_pred` (`4K` class-specific deltas, class `k` at columns
//! `4k..4k + 4`). Initialisation as detectron2: the FC layers `c2_xavier_fill`
//! (`kaiming_uniform_(a = 1)`: `U(±sqrt(3 / fan_in))`), `cls_score` normal with std 0.01,
//! `bbox_pred` normal with std 0.001, every bias 0 (applied through the `VarBuilder`'s hints,
//! so a loaded checkpoint overrides them).
//!
//! Losses (`FastRCNNOutputLayers.losses`): `loss_cls`, the mean softmax cross-entropy over all
//! sampled ROIs of the batch (log-softmax composed of differentiable ops); `loss_box_reg`, the
//! sum over foreground ROIs of the L1 distance (smooth L1 with beta 0) between the gt class's
//! four predicted deltas and [`BoxCoder::encode`] of (ROI box, matched gt box), divided by the
//! number of sampled ROIs (at least 1).
//!
//! Inference (`fast_rcnn_inference_single_image`): softmax scores; class-specific boxes decoded
//! on the proposals; ROIs with a non-finite predicted box or score dropped; boxes clipped to
//! the image; every (ROI, class) pair with score above the threshold (background excluded) is
//! a candidate, in (ROI, class) order; [`batched_nms`] per class; the first
//! `detections_per_image` kept by descending score.

use candle_core::{DType, Module, Tensor, D};
use candle_nn::{Init, Linear, VarBuilder};

use crate::box_coder::BoxCoder;
use crate::boxes::{clip, Box4};
use crate::error::{RcnnError, Result};
use crate::nms::batched_nms;
use crate::roi_sampling::SampledRois;

/// The box head's layers; see the [module docs](self).
#[derive(Debug, Clone)]
pub struct BoxHead {
    fc1: Linear,
    fc2: Linear,
    cls_score: Linear,
    bbox_pred: Linear,
    in_features: usize,
    num_classes: usize,
}

fn linear(fan_in: usize, fan_out: usize, init: Init, vb: VarBuilder) -> Result<Linear> {
    let w = vb.get_with_hints((fan_out, fan_in), "weight", init)?;
    let b = vb.get_with_hints(fan_out, "bias", Init::Const(0.0))?;
    Ok(Linear::new(w, Some(b)))
}

impl BoxHead {
    /// The head for `(R, in_channels, resolution, resolution)` pooled maps, `fc_dim` wide, for
    /// `num_classes` classes, built from `vb` at `roi_heads` (names `box_head.fc{1,2}` and
    /// `box_predictor.{cls_score,bbox_pred}`).
    ///
    /// # Errors
    /// [`RcnnError::Param`] for a zero size; [`RcnnError::Candle`] for missing or misshapen
    /// parameters.
    pub fn new(
        in_channels: usize,
        resolution: usize,
        fc_dim: usize,
        num_classes: usize,
        vb: VarBuilder,
    ) -> Result<Self> {
        if in_channels == 0 || resolution == 0 || fc_dim == 0 || num_classes == 0 {
            return Err(RcnnError::Param(format!(
                "box head sizes must be positive: {in_channels} channels, {resolution}² bins, fc {fc_dim}, {num_classes} classes"
            )));
        }
        let in_features = in_channels * resolution * resolution;
        let xavier = |fan_in: usize| {
            let bound = (3.0 / fan_in as f64).sqrt();
            Init::Uniform {
                lo: -bound,
                up: bound,
            }
        };
        let head = vb.pp("box_head");
        let fc1 = linear(in_features, fc_dim, xavier(in_features), head.pp("fc1"))?;
        let fc2 = linear(fc_dim, fc_dim, xavier(fc_dim), head.pp("fc2"))?;
        let pred = vb.pp("box_predictor");
        let normal = |stdev| Init::Randn { mean: 0.0, stdev };
        let cls_score = linear(fc_dim, num_classes + 1, normal(0.01), pred.pp("cls_score"))?;
        let bbox_pred = linear(fc_dim, 4 * num_classes, normal(0.001), pred.pp("bbox_pred"))?;
        Ok(Self {
            fc1,
            fc2,
            cls_score,
            bbox_pred,
            in_features,
            num_classes,
        })
    }

    /// The class count `K` (without background).
    pub fn num_classes(&self) -> usize {
        self.num_classes
    }

    /// The class logits `(R, K + 1)` and box deltas `(R, 4K)` of pooled maps `(R, C, s, s)`.
    ///
    /// # Errors
    /// [`RcnnError::Shape`] when `C · s · s` is not the head's input width; candle failures.
    pub fn forward(&self, pooled: &Tensor) -> Result<(Tensor, Tensor)> {
        let dims = pooled.dims();
        let r = dims.first().copied().unwrap_or(0);
        let feat: usize = dims.iter().skip(1).product();
        if dims.len() < 2 || feat != self.in_features {
            return Err(RcnnError::Shape(format!(
                "box head input {dims:?}, expected (R, …) with {} features per ROI",
                self.in_features
            )));
        }
        let (dtype, dev) = (pooled.dtype(), pooled.device());
        if r == 0 {
            return Ok((
                Tensor::zeros((0, self.num_classes + 1), dtype, dev)?,
                Tensor::zeros((0, 4 * self.num_classes), dtype, dev)?,
            ));
        }
        let x = pooled.reshape((r, feat))?;
        let x = self.fc1.forward(&x)?.relu()?;
        let x = self.fc2.forward(&x)?.relu()?;
        Ok((self.cls_score.forward(&x)?, self.bbox_pred.forward(&x)?))
    }
}

/// Row-wise `log_softmax` of `(R, N)` logits from differentiable ops (the row maximum,
/// detached, is subtracted for stability).
pub fn log_softmax_rows(logits: &Tensor) -> Result<Tensor> {
    let max = logits.max_keepdim(D::Minus1)?.detach();
    let shifted = logits.broadcast_sub(&max)?;
    let lse = shifted.exp()?.sum_keepdim(D::Minus1)?.log()?;
    Ok(shifted.broadcast_sub(&lse)?)
}

/// `FastRCNNOutputLayers.losses` for the sampled ROIs of a batch: `(loss_cls, loss_box_reg)`
/// (scalars) from `class_logits` `(R, K + 1)` and `box_deltas` `(R, 4K)`, `R` the ROIs of
/// `sampled` concatenated in image order; see the [module docs](self). With no ROI both are
/// 0.
///
/// # Errors
/// Shapes that do not match `sampled`, an invalid [`SampledRois`], a foreground ROI with a
/// side that is not positive ([`BoxCoder::encode`]), candle failures.
pub fn fast_rcnn_losses(
    class_logits: &Tensor,
    box_deltas: &Tensor,
    sampled: &[SampledRois],
    coder: &BoxCoder,
) -> Result<(Tensor, Tensor)> {
    let (r, k1) = class_logits.dims2()?;
    let k = k1
        .checked_sub(1)
        .filter(|&k| k > 0)
        .ok_or_else(|| RcnnError::Shape(format!("class logits ({r}, {k1})")))?;
    let total: usize = sampled.iter().map(SampledRois::len).sum();
    if total != r {
        return Err(RcnnError::LengthMismatch {
            what: "class logit rows",
            got: r,
            expected: total,
        });
    }
    if box_deltas.dims() != [r, 4 * k] {
        return Err(RcnnError::Shape(format!(
            "box deltas {:?}, expected ({r}, {})",
            box_deltas.dims(),
            4 * k
        )));
    }
    for s in sampled {
        s.validate(k)?;
    }
    let (dtype, dev) = (class_logits.dtype(), class_logits.device());
    if r == 0 {
        let zero = Tensor::zeros((), dtype, dev)?;
        return Ok((zero.clone(), zero));
    }
    let classes: Vec<u32> = sampled
        .iter()
        .flat_map(|s| s.classes.iter().map(|&c| c as u32))
        .collect();
    let target = Tensor::from_vec(classes, (r, 1), dev)?;
    let nll = log_softmax_rows(class_logits)?.gather(&target, 1)?.neg()?;
    let loss_cls = nll.mean_all()?;

    let mut index = Vec::new();
    let mut goal = Vec::new();
    let mut row = 0usize;
    for s in sampled {
        for i in 0..s.len() {
            if let Some(gt) = s.gt_boxes[i] {
                let c = s.classes[i];
                let d = coder.encode(&s.boxes[i], &gt)?;
                for (j, &v) in d.iter().enumerate() {
                    index.push((row * 4 * k + 4 * c + j) as u32);
                    goal.push(v);
                }
            }
            row += 1;
        }
    }
    let loss_box_reg = if index.is_empty() {
        (box_deltas.sum_all()? * 0.0)?
    } else {
        let len = index.len();
        let index = Tensor::from_vec(index, len, dev)?;
        let goal = Tensor::from_vec(goal, len, dev)?.to_dtype(dtype)?;
        let picked = box_deltas.flatten_all()?.index_select(&index, 0)?;
        ((picked - goal)?.abs()?.sum_all()? / r.max(1) as f64)?
    };
    Ok((loss_cls, loss_box_reg))
}

/// The detections of one image.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Detections {
    /// Pixel `[x1, y1, x2, y2]` boxes, clipped to the image, by descending score.
    pub boxes: Vec<Box4>,
    /// The softmax score of each detection's class.
    pub scores: Vec<f32>,
    /// The 0-based class of each detection.
    pub classes: Vec<usize>,
    /// The full `K + 1` softmax row (background last) of each detection's ROI.
    pub probs: Vec<Vec<f32>>,
    /// The proposal (ROI row of the image) each detection comes from.
    pub roi_index: Vec<usize>,
}

/// The test-time thresholds of [`fast_rcnn_inference`] (detectron2's
/// `ROI_HEADS.SCORE_THRESH_TEST`, `NMS_THRESH_TEST`, `TEST.DETECTIONS_PER_IMAGE`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct InferenceParams {
    /// Candidates need a score above this (0.05).
    pub score_thresh: f32,
    /// Per-class NMS IoU threshold (0.5).
    pub nms_thresh: f64,
    /// Detections kept per image (50 in D3G).
    pub detections_per_image: usize,
}

/// `fast_rcnn_inference_single_image` on one image's `class_logits` `(R, K + 1)` and
/// `box_deltas` `(R, 4K)` for `proposals` (`R` boxes) on an image of `(height, width)`; see the
/// [module docs](self).
///
/// # Errors
/// Shapes that do not match, candle failures.
pub fn fast_rcnn_inference(
    class_logits: &Tensor,
    box_deltas: &Tensor,
    proposals: &[Box4],
    image_size: (usize, usize),
    params: &InferenceParams,
    coder: &BoxCoder,
) -> Result<Detections> {
    let (r, k1) = class_logits.dims2()?;
    let k = k1
        .checked_sub(1)
        .filter(|&k| k > 0)
        .ok_or_else(|| RcnnError::Shape(format!("class logits ({r}, {k1})")))?;
    if proposals.len() != r {
        return Err(RcnnError::LengthMismatch {
            what: "proposals",
            got: proposals.len(),
            expected: r,
        });
    }
    if box_deltas.dims() != [r, 4 * k] {
        return Err(RcnnError::Shape(format!(
            "box deltas {:?}, expected ({r}, {})",
            box_deltas.dims(),
            4 * k
        )));
    }
    if r == 0 {
        return Ok(Detections::default());
    }
    let logits = class_logits.to_dtype(DType::F64)?.to_vec2::<f64>()?;
    let deltas = box_deltas.to_dtype(DType::F32)?.to_vec2::<f32>()?;
    let hw = (image_size.0 as f32, image_size.1 as f32);
    let mut cand_boxes = Vec::new();
    let mut cand_scores = Vec::new();
    let mut cand_class = Vec::new();
    let mut cand_roi = Vec::new();
    let mut probs_of_roi: Vec<Vec<f32>> = Vec::with_capacity(r);
    for (i, (row, d)) in logits.iter().zip(&deltas).enumerate() {
        let max = row.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        let e: Vec<f64> = row.iter().map(|v| (v - max).exp()).collect();
        let sum: f64 = e.iter().sum();
        let probs: Vec<f32> = e.iter().map(|v| (v / sum) as f32).collect();
        let boxes: Vec<Box4> = (0..k)
            .map(|c| {
                coder.decode(
                    &proposals[i],
                    &[d[4 * c], d[4 * c + 1], d[4 * c + 2], d[4 * c + 3]],
                )
            })
            .collect();
        let finite =
            probs.iter().all(|p| p.is_finite()) && boxes.iter().flatten().all(|v| v.is_finite());
        if finite {
            for (c, b) in boxes.iter().enumerate() {
                if probs[c] > params.score_thresh {
                    cand_boxes.push(clip(b, hw));
                    cand_scores.push(probs[c]);
                    cand_class.push(c as i64);
                    cand_roi.push(i);
                }
            }
        }
        probs_of_roi.push(probs);
    }
    let mut keep = batched_nms(&cand_boxes, &cand_scores, &cand_class, params.nms_thresh)?;
    keep.truncate(params.detections_per_image);
    let mut out = Detections::default();
    for j in keep {
        out.boxes.push(cand_boxes[j]);
        out.scores.push(cand_scores[j]);
        out.classes.push(cand_class[j] as usize);
        out.probs.push(probs_of_roi[cand_roi[j]].clone());
        out.roi_index.push(cand_roi[j]);
    }
    Ok(out)
}
