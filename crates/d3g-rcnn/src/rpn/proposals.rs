//! The RPN's proposals (detectron2's `find_top_rpn_proposals`), without gradient: per image
//! and level, the `pre_nms_topk` anchors of highest objectness, decoded with
//! [`BoxCoder::rpn`] from the detached deltas; the levels concatenated; boxes clipped to the
//! image; non-finite boxes or logits and boxes whose width or height is not above
//! `min_box_size` dropped; [`batched_nms`] with the level as the group (so boxes of different
//! levels never suppress each other); the first `post_nms_topk` kept, by descending
//! objectness as [`batched_nms`] returns them.
//!
//! The top-k is stable: equal logits keep the lower anchor index first (PyTorch's `topk`
//! leaves that order unspecified); a NaN logit counts as the largest, as in PyTorch. A
//! non-finite box or logit fails in training (detectron2 raises "training has diverged") and
//! is dropped at test time.

use std::cmp::Ordering;

use candle_core::{DType, Tensor};

use crate::anchors::Anchors;
use crate::box_coder::BoxCoder;
use crate::boxes::{clip, nonempty, Box4};
use crate::error::{RcnnError, Result};
use crate::nms::batched_nms;
use crate::targets::Proposals;

/// The selection parameters of [`find_top_proposals`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ProposalParams {
    /// Anchors kept per level before NMS.
    pub pre_nms_topk: usize,
    /// Proposals kept per image after NMS.
    pub post_nms_topk: usize,
    /// NMS IoU threshold.
    pub nms_thresh: f32,
    /// Boxes whose width or height is not above this are dropped.
    pub min_box_size: f32,
}

/// The indices of the `k` largest of `logits`, descending, ties by ascending index, NaN
/// first.
pub fn stable_topk(logits: &[f32], k: usize) -> Vec<usize> {
    let cmp = |&a: &usize, &b: &usize| {
        let (x, y) = (logits[a], logits[b]);
        let by_value = match (x.is_nan(), y.is_nan()) {
            (true, true) => Ordering::Equal,
            (true, false) => Ordering::Less,
            (false, true) => Ordering::Greater,
            (false, false) => y.partial_cmp(&x).expect("not NaN"),
        };
        by_value.then(a.cmp(&b))
    };
    let mut idx: Vec<usize> = (0..logits.len()).collect();
    let k = k.min(idx.len());
    if k == 0 {
        return Vec::new();
    }
    if k < idx.len() {
        idx.select_nth_unstable_by(k - 1, cmp);
        idx.truncate(k);
    }
    idx.sort_unstable_by(cmp);
    idx
}

/// One image's proposals from its objectness `logits` and `deltas` (one per anchor of
/// `anchors`), for an image of `(height, width)`; see the [module docs](self).
///
/// # Errors
/// [`RcnnError::LengthMismatch`] if `logits` or `deltas` are not one per anchor;
/// [`RcnnError::NaN`] for a non-finite box or logit among the top-k in training.
pub fn image_proposals(
    anchors: &Anchors,
    logits: &[f32],
    deltas: &[[f32; 4]],
    image_size: (usize, usize),
    params: &ProposalParams,
    train: bool,
) -> Result<Proposals> {
    let r = anchors.boxes.len();
    for (what, len) in [
        ("objectness logits", logits.len()),
        ("anchor deltas", deltas.len()),
    ] {
        if len != r {
            return Err(RcnnError::LengthMismatch {
                what,
                got: len,
                expected: r,
            });
        }
    }
    let coder = BoxCoder::rpn();
    let hw = (image_size.0 as f32, image_size.1 as f32);
    let mut boxes: Vec<Box4> = Vec::new();
    let mut scores = Vec::new();
    let mut level_ids = Vec::new();
    for (l, range) in anchors.levels.iter().enumerate() {
        let level_logits = &logits[range.clone()];
        for i in stable_topk(level_logits, params.pre_nms_topk) {
            let a = range.start + i;
            let b = coder.decode(&anchors.boxes[a], &deltas[a]);
            let s = logits[a];
            if !(s.is_finite() && b.iter().all(|v| v.is_finite())) {
                if train {
                    return Err(RcnnError::NaN {
                        what: "RPN proposal of a non-finite box or logit (training has diverged), anchor",
                        index: a,
                    });
                }
                continue;
            }
            let b = clip(&b, hw);
            if !nonempty(&b, params.min_box_size) {
                continue;
            }
            boxes.push(b);
            scores.push(s);
            level_ids.push(l as i64);
        }
    }
    let keep = batched_nms(&boxes, &scores, &level_ids, f64::from(params.nms_thresh))?;
    let keep = &keep[..keep.len().min(params.post_nms_topk)];
    Ok(Proposals {
        boxes: keep.iter().map(|&i| boxes[i]).collect(),
        objectness: keep.iter().map(|&i| scores[i]).collect(),
    })
}

/// The proposals of every image from the head's flattened `objectness` `(N, R)` and
/// `deltas` `(N, R, 4)`, detached (no gradient flows into the proposals).
///
/// # Errors
/// [`RcnnError::Shape`] if the shapes do not fit `anchors`; otherwise as
/// [`image_proposals`].
pub fn find_top_proposals(
    anchors: &Anchors,
    objectness: &Tensor,
    deltas: &Tensor,
    image_size: (usize, usize),
    params: &ProposalParams,
    train: bool,
) -> Result<Vec<Proposals>> {
    let r = anchors.boxes.len();
    let n = objectness.dims().first().copied().unwrap_or(0);
    if objectness.dims() != [n, r] || deltas.dims() != [n, r, 4] {
        return Err(RcnnError::Shape(format!(
            "objectness {:?} and deltas {:?} do not fit (N, {r}) and (N, {r}, 4)",
            objectness.dims(),
            deltas.dims()
        )));
    }
    let logits: Vec<Vec<f32>> = objectness.detach().to_dtype(DType::F32)?.to_vec2()?;
    let deltas: Vec<f32> = deltas
        .detach()
        .to_dtype(DType::F32)?
        .flatten_all()?
        .to_vec1()?;
    logits
        .iter()
        .enumerate()
        .map(|(img, l)| {
            let d: Vec<[f32; 4]> = deltas[img * r * 4..(img + 1) * r * 4]
                .chunks_exact(4)
                .map(|c| [c[0], c[1], c[2], c[3]])
                .collect();
            image_proposals(anchors, l, &d, image_size, params, train)
        })
        .collect()
}
