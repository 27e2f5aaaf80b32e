//! Two-stage query selection with per-layer box refinement (our CPU speed-up; not in the
//! paper preset).
//!
//! Plain DETR needs hundreds of epochs; on a 2-core CPU budget it learns nothing useful (see
//! `notes/detr-convergence-notes.md`). Following Deformable-/DINO-DETR's two-stage scheme,
//! restricted to one feature level and DETR's dense attention:
//! 1. **Proposals.** Every encoder token `t` (memory row) goes through
//!    `enc_output_norm(enc_output(t))`; `enc_class_embed` (`num_classes + 1` logits, same
//!    convention as `class_embed`) scores it and `enc_bbox_embed` (3-layer MLP) predicts a
//!    box delta added, in inverse-sigmoid space, to the token's anchor (its cell centre,
//!    w = h = 0.05). The top `num_queries` tokens by max real-class probability are kept; their
//!    logits and boxes are returned as `enc_outputs` for the loss crate's matched encoder loss.
//! 2. **Queries.** Reference boxes = the selected proposal boxes, detached. Content queries
//!    are learned (`tgt_embed.weight`, `Q × d`) or, with
//!    [`TwoStageQueries::with_memory_content`], the selected tokens' proposal features
//!    `enc_output_norm(enc_output(t))`, detached (RT-DETR); the query position of every
//!    decoder layer is `ref_point_head(box_sine_embed(ref))` (2-layer MLP `2d → d → d`).
//! 3. **Refinement.** After decoder layer `l`, `hs_l = decoder.norm(x_l)`, the detector's
//!    shared `bbox_embed` gives a delta and `box_l = sigmoid(delta + inverse_sigmoid(ref_l))`
//!    (gradient through the delta only); `ref_{l+1} = box_l.detach()`.
//!
//! Extra parameters (all under `transformer.`): `enc_output.{weight,bias}`,
//! `enc_output_norm.{weight,bias}`, `enc_class_embed.{weight,bias}`,
//! `enc_bbox_embed.layers.{0,1,2}.*`, `tgt_embed.weight`,
//! `decoder.ref_point_head.layers.{0,1}.*`. `query_embed.weight` does not exist in this mode.

use candle_core::{DType, Module, Result, Tensor, D};
use candle_nn::{Init, VarBuilder};

use crate::layer_norm::LayerNorm;
use crate::mlp::{linear, Linear, Mlp};
use crate::ops;
use crate::position_encoding::box_sine_embed;
use crate::transformer::TransformerDecoder;

/// Side of the anchor box every encoder token starts from (normalized).
const ANCHOR_WH: f64 = 0.05;
const INV_SIGMOID_EPS: f64 = 1e-5;

/// Deformable DETR's `inverse_sigmoid`: `x` clamped to `[0, 1]`, then `log(x₁ / x₂)` with
/// `x₁ = max(x, eps)` and `x₂ = max(1 − x, eps)`.
pub fn inverse_sigmoid(x: &Tensor) -> Result<Tensor> {
    let x = x.clamp(0.0, 1.0)?;
    let x1 = x.maximum(INV_SIGMOID_EPS)?;
    let x2 = (1.0 - &x)?.maximum(INV_SIGMOID_EPS)?;
    (x1 / x2)?.log()
}

/// What two-stage decoding produces.
#[derive(Debug, Clone)]
pub struct TwoStageOutput {
    /// Normed decoder outputs `(L, B, Q, d)`.
    pub hs: Tensor,
    /// Refined boxes of every layer `(L, B, Q, 4)`, normalized cxcywh.
    pub boxes: Tensor,
    /// Selected proposals: logits `(B, Q, C + 1)` and boxes `(B, Q, 4)`.
    pub enc_outputs: (Tensor, Tensor),
    /// Every token's proposal: logits `(B, h*w, C + 1)` and boxes `(B, h*w, 4)` (the
    /// selected ones are rows of these).
    pub proposals: (Tensor, Tensor),
    /// The denoising queries' normed outputs `(L, B, N, d)` and refined boxes
    /// `(L, B, N, 4)`, when [`TwoStageQueries::forward`] was given some.
    pub denoising: Option<(Tensor, Tensor)>,
}

/// Denoising queries to decode beside the matching ones ([`crate::denoising`]).
#[derive(Debug, Clone, Copy)]
pub struct DenoisingInputs<'a> {
    /// Content queries `(B, N, d)`: the label embeddings of the noised labels.
    pub content: &'a Tensor,
    /// Reference boxes `(B, N, 4)`: the noised boxes.
    pub reference: &'a Tensor,
    /// Self-attention mask `(B, 1, N + Q, N + Q)` over `[denoising | matching]`.
    pub attn_mask: &'a Tensor,
}

/// The two-stage proposal head and query generator.
#[derive(Debug, Clone)]
pub struct TwoStageQueries {
    enc_output: Linear,
    enc_output_norm: LayerNorm,
    enc_class_embed: Linear,
    enc_bbox_embed: Mlp,
    /// Learned content queries; `None`: the selected tokens' detached proposal features.
    tgt_embed: Option<Tensor>,
    ref_point_head: Mlp,
    hidden_dim: usize,
    num_queries: usize,
    num_classes: usize,
    /// IoU above which a proposal overlapping a selected one is passed over.
    nms_iou: Option<f64>,
}

impl TwoStageQueries {
    /// The same selection with class-agnostic non-maximum suppression at `iou`
    /// ([`crate::config::DetrConfig::query_nms_iou`]); `None`: plain top-k.
    pub fn with_nms(self, iou: Option<f64>) -> Self {
        Self {
            nms_iou: iou,
            ..self
        }
    }

    /// Loads the extra parameters under `vb` = `transformer` (learned content queries).
    pub fn new(
        hidden_dim: usize,
        num_queries: usize,
        num_classes: usize,
        vb: VarBuilder,
    ) -> Result<Self> {
        Self::build(hidden_dim, num_queries, num_classes, true, vb)
    }

    /// Like [`TwoStageQueries::new`], but the content queries are the selected tokens'
    /// detached proposal features (no `tgt_embed.weight`).
    pub fn with_memory_content(
        hidden_dim: usize,
        num_queries: usize,
        num_classes: usize,
        vb: VarBuilder,
    ) -> Result<Self> {
        Self::build(hidden_dim, num_queries, num_classes, false, vb)
    }

    fn build(
        hidden_dim: usize,
        num_queries: usize,
        num_classes: usize,
        learned_content: bool,
        vb: VarBuilder,
    ) -> Result<Self> {
        let d = hidden_dim;
        let tgt_embed = if learned_content {
            Some(vb.pp("tgt_embed").get_with_hints(
                (num_queries, d),
                "weight",
                Init::Randn {
                    mean: 0.0,
                    stdev: 1.0,
                },
            )?)
        } else {
            None
        };
        Ok(Self {
            enc_output: linear(d, d, vb.pp("enc_output"))?,
            enc_output_norm: LayerNorm::new(d, 1e-5, vb.pp("enc_output_norm"))?,
            enc_class_embed: linear(d, num_classes + 1, vb.pp("enc_class_embed"))?,
            enc_bbox_embed: Mlp::new(d, d, 4, 3, vb.pp("enc_bbox_embed"))?,
            tgt_embed,
            ref_point_head: Mlp::new(2 * d, d, d, 2, vb.pp("decoder").pp("ref_point_head"))?,
            hidden_dim,
            num_queries,
            num_classes,
            nms_iou: None,
        })
    }

    /// Inverse-sigmoid anchors `(1, h*w, 4)`: cell centres with side [`ANCHOR_WH`].
    fn anchors(h: usize, w: usize, dtype: DType, dev: &candle_core::Device) -> Result<Tensor> {
        let logit = |p: f64| (p / (1.0 - p)).ln();
        let mut v = Vec::with_capacity(h * w * 4);
        for y in 0..h {
            for x in 0..w {
                v.extend_from_slice(&[
                    logit((x as f64 + 0.5) / w as f64),
                    logit((y as f64 + 0.5) / h as f64),
                    logit(ANCHOR_WH),
                    logit(ANCHOR_WH),
                ]);
            }
        }
        Tensor::from_vec(v, (1, h * w, 4), dev)?.to_dtype(dtype)
    }

    /// Indices of the `k` highest scores of each row, ties broken by the lower index; with
    /// `nms = Some((boxes, iou))` (`boxes[b][t]`: token `t`'s cxcywh proposal), greedy in that
    /// order, a token whose box overlaps a kept one at IoU > `iou` is passed over, and the
    /// passed-over ones, in the same order, fill the rows that keep fewer than `k`.
    fn select(
        scores: &[Vec<f32>],
        k: usize,
        nms: Option<(&[Vec<Vec<f32>>], f64)>,
    ) -> Vec<Vec<u32>> {
        let Some((boxes, iou)) = nms else {
            return Self::top_k(scores, k);
        };
        let order = Self::top_k(scores, scores.first().map_or(0, Vec::len));
        order
            .into_iter()
            .zip(boxes)
            .map(|(row, boxes)| {
                let xyxy = |t: u32| {
                    let b = &boxes[t as usize];
                    let (cx, cy, w, h) = (b[0] as f64, b[1] as f64, b[2] as f64, b[3] as f64);
                    [cx - w / 2.0, cy - h / 2.0, cx + w / 2.0, cy + h / 2.0]
                };
                let (mut kept, mut passed): (Vec<u32>, Vec<u32>) = (Vec::new(), Vec::new());
                for t in row {
                    if kept.len() == k {
                        break;
                    }
                    let b = xyxy(t);
                    if kept.iter().any(|&s| box_iou(&b, &xyxy(s)) > iou) {
                        passed.push(t);
                    } else {
                        kept.push(t);
                    }
                }
                let missing = k - kept.len();
                kept.extend(passed.into_iter().take(missing));
                kept
            })
            .collect()
    }

    /// Indices of the `k` highest scores of each row, ties broken by the lower index.
    fn top_k(scores: &[Vec<f32>], k: usize) -> Vec<Vec<u32>> {
        scores
            .iter()
            .map(|row| {
                let mut idx: Vec<u32> = (0..row.len() as u32).collect();
                idx.sort_by(|&a, &b| row[b as usize].total_cmp(&row[a as usize]).then(a.cmp(&b)));
                idx.truncate(k);
                idx
            })
            .collect()
    }

    /// Proposals, selection and refined decoding over `memory (B, h*w, d)` with image
    /// positions `pos (1, h*w, d)`; `bbox_embed` is the detector's shared box head.
    /// `denoising` queries, if any, are decoded in front of the matching queries under
    /// their attention mask and returned apart.
    #[allow(clippy::too_many_arguments)]
    pub fn forward(
        &self,
        memory: &Tensor,
        pos: &Tensor,
        (h, w): (usize, usize),
        decoder: &TransformerDecoder,
        bbox_embed: &Mlp,
        denoising: Option<DenoisingInputs>,
        train: bool,
    ) -> Result<TwoStageOutput> {
        let (b, l, _) = memory.dims3()?;
        let q = self.num_queries;
        let out_mem = self
            .enc_output_norm
            .forward(&self.enc_output.forward(memory)?)?;
        let enc_logits = self.enc_class_embed.forward(&out_mem)?; // (B, L, C+1)
        let anchors = Self::anchors(h, w, memory.dtype(), memory.device())?;
        let enc_unact = self
            .enc_bbox_embed
            .forward(&out_mem)?
            .broadcast_add(&anchors)?;

        let probs = ops::softmax(&enc_logits.detach(), D::Minus1)?;
        let scores = probs.narrow(2, 0, self.num_classes)?.max(D::Minus1)?;
        let scores = scores.to_dtype(DType::F32)?.to_vec2::<f32>()?;
        let all_boxes = candle_nn::ops::sigmoid(&enc_unact)?;
        let host_boxes = match self.nms_iou {
            Some(_) => Some(all_boxes.detach().to_dtype(DType::F32)?.to_vec3::<f32>()?),
            None => None,
        };
        let nms = host_boxes.as_deref().zip(self.nms_iou);
        let flat: Vec<u32> = Self::select(&scores, q, nms)
            .into_iter()
            .enumerate()
            .flat_map(|(bi, row)| row.into_iter().map(move |i| bi as u32 * l as u32 + i))
            .collect();
        let flat = Tensor::from_vec(flat, b * q, memory.device())?;
        let select = |t: &Tensor| -> Result<Tensor> {
            let c = t.dim(2)?;
            t.reshape((b * l, c))?
                .index_select(&flat, 0)?
                .reshape((b, q, c))
        };
        let proposals = (enc_logits.clone(), all_boxes.clone());
        let enc_logits = select(&enc_logits)?;
        let enc_boxes = select(&all_boxes)?;

        let mut reference = enc_boxes.detach();
        let mut x = match &self.tgt_embed {
            Some(t) => t
                .unsqueeze(0)?
                .broadcast_as((b, q, self.hidden_dim))?
                .contiguous()?,
            None => select(&out_mem)?.detach(),
        };
        let mut attn_mask = None;
        let mut dn_len = 0;
        if let Some(dn) = denoising {
            dn_len = dn.reference.dim(1)?;
            x = Tensor::cat(&[dn.content, &x], 1)?;
            reference = Tensor::cat(&[&dn.reference.to_dtype(reference.dtype())?, &reference], 1)?;
            attn_mask = Some(dn.attn_mask);
        }
        let mut hs = Vec::with_capacity(decoder.layers.len());
        let mut boxes = Vec::with_capacity(decoder.layers.len());
        for layer in &decoder.layers {
            let sine = box_sine_embed(&reference, self.hidden_dim / 2, 10000.0)?;
            let query_pos = self.ref_point_head.forward(&sine)?;
            x = layer.forward_masked(&x, memory, Some(pos), Some(&query_pos), attn_mask, train)?;
            let normed = decoder.norm.forward(&x)?;
            let delta = bbox_embed.forward(&normed)?;
            let refined = candle_nn::ops::sigmoid(&(delta + inverse_sigmoid(&reference)?)?)?;
            reference = refined.detach();
            hs.push(normed);
            boxes.push(refined);
        }
        let (hs, boxes) = (Tensor::stack(&hs, 0)?, Tensor::stack(&boxes, 0)?);
        if denoising.is_none() {
            return Ok(TwoStageOutput {
                hs,
                boxes,
                enc_outputs: (enc_logits, enc_boxes),
                proposals,
                denoising: None,
            });
        }
        // Queries are laid out [denoising | matching] along dim 2 of (L, B, N + Q, ·).
        let part = |t: &Tensor, start: usize, len: usize| t.narrow(2, start, len);
        Ok(TwoStageOutput {
            hs: part(&hs, dn_len, q)?,
            boxes: part(&boxes, dn_len, q)?,
            enc_outputs: (enc_logits, enc_boxes),
            proposals,
            denoising: Some((part(&hs, 0, dn_len)?, part(&boxes, 0, dn_len)?)),
        })
    }
}

/// IoU of two xyxy boxes (0 when either is empty).
fn box_iou(a: &[f64; 4], b: &[f64; 4]) -> f64 {
    let w = (a[2].min(b[2]) - a[0].max(b[0])).max(0.0);
    let h = (a[3].min(b[3]) - a[1].max(b[1])).max(0.0);
    let inter = w * h;
    let area = |x: &[f64; 4]| (x[2] - x[0]).max(0.0) * (x[3] - x[1]).max(0.0);
    let union = area(a) + area(b) - inter;
    if union > 0.0 {
        inter / union
    } else {
        0.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn top_k_orders_by_score_then_index() {
        let s = vec![vec![0.1, 0.9, 0.5, 0.9], vec![0.0, 0.0, 1.0, 0.2]];
        assert_eq!(
            TwoStageQueries::top_k(&s, 3),
            vec![vec![1, 3, 2], vec![2, 3, 0]]
        );
    }

    #[test]
    fn selection_nms_passes_over_overlapping_proposals_and_refills() {
        // Tokens by score: 1 (0.9), 3 (0.8), 2 (0.5), 0 (0.1). Token 3's box is token 1's
        // shifted a little (IoU 0.6), token 2's is far away, token 0's overlaps token 2's.
        let scores = vec![vec![0.1, 0.9, 0.5, 0.8]];
        let boxes = vec![vec![
            vec![0.8, 0.8, 0.2, 0.2],
            vec![0.3, 0.3, 0.2, 0.2],
            vec![0.75, 0.8, 0.2, 0.2],
            vec![0.3, 0.35, 0.2, 0.2],
        ]];
        // IoU(1, 3) = 0.15·0.2 / (2·0.04 − 0.03) = 0.6; IoU(2, 0) = 0.6 too.
        let nms = |iou| TwoStageQueries::select(&scores, 2, Some((&boxes, iou)));
        assert_eq!(nms(0.5), vec![vec![1, 2]], "3 is passed over for 2");
        assert_eq!(
            nms(0.7),
            vec![vec![1, 3]],
            "below the threshold nothing is passed over"
        );
        // Three queries out of two separated pairs: 1, 2, then the best passed-over (3).
        assert_eq!(
            TwoStageQueries::select(&scores, 3, Some((&boxes, 0.5))),
            vec![vec![1, 2, 3]]
        );
        assert_eq!(TwoStageQueries::select(&scores, 2, None), vec![vec![1, 3]]);
    }

    #[test]
    fn inverse_sigmoid_inverts_sigmoid() -> Result<()> {
        let x = Tensor::new(&[-3.0f64, 0.0, 2.5], &candle_core::Device::Cpu)?;
        let y = inverse_sigmoid(&candle_nn::ops::sigmoid(&x)?)?.to_vec1::<f64>()?;
        for (a, b) in y.iter().zip([-3.0, 0.0, 2.5]) {
            assert!((a - b).abs() < 1e-9);
        }
        // Near 1 only the denominator is clamped, as the reference does: x stays x.
        let x = Tensor::new(&[1.0 - 1e-7, 2.0, -1.0, 1e-7], &candle_core::Device::Cpu)?;
        let y = inverse_sigmoid(&x)?.to_vec1::<f64>()?;
        let expected = [
            ((1.0 - 1e-7) / 1e-5f64).ln(),
            (1.0 / 1e-5f64).ln(),
            (1e-5f64).ln(),
            (1e-5f64 / (1.0 - 1e-7)).ln(),
        ];
        for (a, b) in y.iter().zip(expected) {
            assert!((a - b).abs() < 1e-12, "{a} vs {b}");
        }
        Ok(())
    }
}
