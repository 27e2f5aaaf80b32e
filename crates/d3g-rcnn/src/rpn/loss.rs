//! The RPN's losses (detectron2's `RPN.losses` with `smooth_l1_beta = 0`):
//!
//! - `loss_rpn_cls`: the sum over the sampled anchors (label ≥ 0) of the binary cross-entropy
//!   of the objectness logit `x` with the label `t`, written `max(x, 0) − x·t + ln(1 + e^−|x|)`
//!   (stable for large `|x|`, and made of ops that all have a backward);
//! - `loss_rpn_loc`: the sum over the foreground anchors of `|pred − gt|` over the four
//!   deltas, the ground-truth deltas [`BoxCoder::rpn`] of the anchor and its matched box;
//!
//! both divided by `batch_size_per_image × N`. The sampled entries are gathered with
//! `index_select`, so the gradient reaches exactly those entries of the head's outputs.

use candle_core::Tensor;

use crate::box_coder::BoxCoder;
use crate::boxes::Box4;
use crate::error::{RcnnError, Result};
use crate::rpn::labels::AnchorTargets;

/// The two RPN losses, scalars of the predictions' dtype.
#[derive(Debug, Clone)]
pub struct RpnLosses {
    /// Objectness binary cross-entropy.
    pub loss_rpn_cls: Tensor,
    /// Anchor-delta L1 loss.
    pub loss_rpn_loc: Tensor,
}

/// The losses of `objectness` `(N, R)` and `deltas` `(N, R, 4)` (the head's flattened
/// outputs) against one [`AnchorTargets`] per image over the `R` `anchors`.
///
/// # Errors
/// [`RcnnError::Shape`] / [`RcnnError::LengthMismatch`] if the shapes, the target count or
/// the per-image target lengths disagree; [`RcnnError::Param`] for a zero
/// `batch_size_per_image`, or a foreground anchor with a side that is not positive.
pub fn rpn_losses(
    objectness: &Tensor,
    deltas: &Tensor,
    anchors: &[Box4],
    targets: &[AnchorTargets],
    batch_size_per_image: usize,
) -> Result<RpnLosses> {
    let r = anchors.len();
    let n = targets.len();
    if objectness.dims() != [n, r] {
        return Err(RcnnError::Shape(format!(
            "objectness {:?}, expected ({n}, {r}) for {n} images and {r} anchors",
            objectness.dims()
        )));
    }
    if deltas.dims() != [n, r, 4] {
        return Err(RcnnError::Shape(format!(
            "anchor deltas {:?}, expected ({n}, {r}, 4)",
            deltas.dims()
        )));
    }
    if batch_size_per_image == 0 {
        return Err(RcnnError::Param(
            "batch_size_per_image must be positive".into(),
        ));
    }
    let coder = BoxCoder::rpn();
    let mut sampled = Vec::new();
    let mut sampled_t = Vec::new();
    let mut fg = Vec::new();
    let mut gt_deltas = Vec::new();
    for (img, t) in targets.iter().enumerate() {
        for (what, len) in [
            ("anchor labels", t.labels.len()),
            ("matched boxes", t.matched_boxes.len()),
        ] {
            if len != r {
                return Err(RcnnError::LengthMismatch {
                    what,
                    got: len,
                    expected: r,
                });
            }
        }
        for (a, &l) in t.labels.iter().enumerate() {
            if l < 0 {
                continue;
            }
            let flat = (img * r + a) as u32;
            sampled.push(flat);
            sampled_t.push(f64::from(l));
            if l > 0 {
                fg.push(flat);
                gt_deltas.extend(coder.encode(&anchors[a], &t.matched_boxes[a])?);
            }
        }
    }
    let dtype = objectness.dtype();
    let dev = objectness.device();
    let norm = 1.0 / (batch_size_per_image * n.max(1)) as f64;
    let zero = || Tensor::zeros((), dtype, dev);
    let loss_rpn_cls = if sampled.is_empty() {
        zero()?
    } else {
        let k = sampled.len();
        let x = objectness
            .flatten_all()?
            .index_select(&Tensor::from_vec(sampled, k, dev)?, 0)?;
        let t = Tensor::from_vec(sampled_t, k, dev)?.to_dtype(dtype)?;
        let softplus = x.abs()?.neg()?.exp()?.affine(1.0, 1.0)?.log()?;
        (x.relu()? - (&x * &t)?)?
            .add(&softplus)?
            .sum_all()?
            .affine(norm, 0.0)?
    };
    let loss_rpn_loc = if fg.is_empty() {
        zero()?
    } else {
        let k = fg.len();
        let pred = deltas
            .reshape((n * r, 4))?
            .index_select(&Tensor::from_vec(fg, k, dev)?, 0)?;
        let gt = Tensor::from_vec(gt_deltas, (k, 4), dev)?.to_dtype(dtype)?;
        (pred - gt)?.abs()?.sum_all()?.affine(norm, 0.0)?
    };
    Ok(RpnLosses {
        loss_rpn_cls,
        loss_rpn_loc,
    })
}
