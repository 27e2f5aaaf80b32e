//! The individual loss terms of one prediction layer, given its matching.
//!
//! - [`loss_labels`] mirrors DETR `SetCriterion.loss_labels` (`loss_ce`);
//!   [`loss_labels_assigned`] is its form over assigned queries only (DN-DETR's denoising);
//!   [`loss_labels_focal`] mirrors Deformable DETR's sigmoid focal `loss_labels`.
//! - [`loss_boxes`] mirrors DETR `SetCriterion.loss_boxes` (`loss_bbox`, `loss_giou`).
//! - [`loss_graph`] mirrors paolotron/D3G `GraphSetCriterion.loss_graph`
//!   (`bce_densegraph_loss`), the relation loss through the selection matrix.
//!
//! `indices[b]` are the `(query, target)` pairs of image `b`; targets are the validated host
//! copies (labels, boxes) plus, for the graph, the target tensors.

use candle_core::{DType, Device, Tensor};

use crate::box_ops::{box_cxcywh_to_xyxy, generalized_box_iou_paired};
use crate::error::{LossError, Result};
use crate::ops::{
    binary_cross_entropy_with_logits_weighted, log_softmax_last_dim, sigmoid_focal_loss,
};
use crate::target::{HostTarget, Target};

/// Cross-entropy over `num_classes + 1` classes, `logits` `(B, Q, C+1)`.
///
/// Unmatched queries target the no-object class `num_classes`. Each query's negative
/// log-likelihood is weighted by `empty_weight[target]` (1 for real classes, `eos_coef` for
/// no-object) and the result is the weighted mean `Σ w·nll / Σ w`, exactly
/// `F.cross_entropy(logits, classes, weight=empty_weight)`. If every weight is 0 (only when
/// `eos_coef = 0` and there are no targets) the loss is 0 instead of PyTorch's NaN.
pub fn loss_labels(
    logits: &Tensor,
    indices: &[Vec<(usize, usize)>],
    targets: &[HostTarget],
    eos_coef: f32,
) -> Result<Tensor> {
    let (b, q, c1) = logits.dims3()?;
    let no_object = (c1 - 1) as u32;
    let mut classes = vec![no_object; b * q];
    let mut weights = vec![eos_coef; b * q];
    for (image, pairs) in indices.iter().enumerate() {
        for &(query, target) in pairs {
            classes[image * q + query] = targets[image].labels[target];
            weights[image * q + query] = 1.0;
        }
    }
    let denom: f64 = weights.iter().map(|&w| f64::from(w)).sum();
    if denom == 0.0 {
        return Ok(Tensor::zeros((), logits.dtype(), logits.device())?);
    }
    let dev = logits.device();
    let logp = log_softmax_last_dim(&logits.reshape((b * q, c1))?)?;
    let picked = logp
        .gather(&Tensor::from_vec(classes, (b * q, 1), dev)?, 1)?
        .squeeze(1)?;
    let w = Tensor::from_vec(weights, b * q, dev)?.to_dtype(logits.dtype())?;
    Ok(((picked * w)?.sum_all()?.neg()? / denom)?)
}

/// Sigmoid focal loss over `num_classes` logits, `logits` `(B, Q, C)` (no no-object
/// column), Deformable DETR's `SetCriterion.loss_labels`.
///
/// The targets are one-hot: a matched query's row has a 1 in its target's label column, an
/// unmatched query's row is all 0. The element-wise [`sigmoid_focal_loss`] is summed over
/// every image, query and class and divided by `num_boxes`; the reference writes this as
/// `loss.mean(1).sum() / num_boxes * num_queries`, the same value. A label of `C` or above
/// is a [`LossError::LabelOutOfRange`].
pub fn loss_labels_focal(
    logits: &Tensor,
    indices: &[Vec<(usize, usize)>],
    targets: &[HostTarget],
    num_boxes: f64,
    alpha: f32,
    gamma: f32,
) -> Result<Tensor> {
    let (b, q, c) = logits.dims3()?;
    let mut onehot = vec![0f32; b * q * c];
    for (image, pairs) in indices.iter().enumerate() {
        for &(query, target) in pairs {
            let label = targets[image].labels[target];
            if label as usize >= c {
                return Err(LossError::LabelOutOfRange {
                    image,
                    object: target,
                    label,
                    num_classes: c,
                });
            }
            onehot[(image * q + query) * c + label as usize] = 1.0;
        }
    }
    let t = Tensor::from_vec(onehot, (b, q, c), logits.device())?.to_dtype(logits.dtype())?;
    let loss = sigmoid_focal_loss(logits, &t, f64::from(alpha), f64::from(gamma))?;
    Ok((loss.sum_all()? / num_boxes)?)
}

/// Cross-entropy of the assigned queries alone, `logits` `(B, Q, C+1)`: the mean of
/// `−log p(label)` over every `(query, target)` pair of `indices`; queries without a pair
/// take no part (the denoising loss, whose unassigned rows are padding). 0 without pairs.
pub fn loss_labels_assigned(
    logits: &Tensor,
    indices: &[Vec<(usize, usize)>],
    targets: &[HostTarget],
) -> Result<Tensor> {
    let (b, q, c1) = logits.dims3()?;
    let mut rows = Vec::new();
    let mut classes = Vec::new();
    for (image, pairs) in indices.iter().enumerate() {
        for &(query, target) in pairs {
            rows.push((image * q + query) as u32);
            classes.push(targets[image].labels[target]);
        }
    }
    let dev = logits.device();
    if rows.is_empty() {
        return Ok(Tensor::zeros((), logits.dtype(), dev)?);
    }
    let m = rows.len();
    let picked_rows = logits
        .reshape((b * q, c1))?
        .index_select(&Tensor::from_vec(rows, m, dev)?, 0)?;
    let logp = log_softmax_last_dim(&picked_rows)?;
    let picked = logp
        .gather(&Tensor::from_vec(classes, (m, 1), dev)?, 1)?
        .squeeze(1)?;
    Ok((picked.sum_all()?.neg()? / m as f64)?)
}

/// L1 and `1 − GIoU` on matched boxes, each summed and divided by `num_boxes`;
/// `boxes` `(B, Q, 4)` normalized `cx, cy, w, h`. Returns `(loss_bbox, loss_giou)`.
pub fn loss_boxes(
    boxes: &Tensor,
    indices: &[Vec<(usize, usize)>],
    targets: &[HostTarget],
    num_boxes: f64,
) -> Result<(Tensor, Tensor)> {
    let (b, q, _) = boxes.dims3()?;
    let mut rows = Vec::new();
    let mut tgt = Vec::new();
    for (image, pairs) in indices.iter().enumerate() {
        for &(query, target) in pairs {
            rows.push((image * q + query) as u32);
            tgt.extend_from_slice(&targets[image].boxes[target]);
        }
    }
    let (dtype, dev) = (boxes.dtype(), boxes.device());
    if rows.is_empty() {
        let zero = Tensor::zeros((), dtype, dev)?;
        return Ok((zero.clone(), zero));
    }
    let m = rows.len();
    let src = boxes
        .reshape((b * q, 4))?
        .index_select(&Tensor::from_vec(rows, m, dev)?, 0)?;
    let tgt = Tensor::from_vec(tgt, (m, 4), dev)?.to_dtype(dtype)?;
    let l1 = ((&src - &tgt)?.abs()?.sum_all()? / num_boxes)?;
    let giou = generalized_box_iou_paired(&box_cxcywh_to_xyxy(&src)?, &box_cxcywh_to_xyxy(&tgt)?)?;
    let giou = (giou.affine(-1.0, 1.0)?.sum_all()? / num_boxes)?;
    Ok((l1, giou))
}

/// The relation loss of D3G, `blocked_by_logits` `(B, Q, Q)` in our convention.
///
/// Per image with `P > 0` objects: the selection matrix `T` (`Q × P`, `T[q][j] = 1` when
/// query `q` is matched to object `j`) gives `Ĝ = Tᵀ·E·T` (`P × P`, the logits of the
/// matched queries rearranged in target order); the loss is
/// `mean_{j,k} BCEWithLogits(Ĝ[j][k], G[j][k]) · P`, the mean over **all** `P²` entries
/// (the diagonal included, as the reference's `BCEWithLogitsLoss()(...).mean()`). The batch
/// value is the sum over images divided by the batch size `B`.
///
/// Orientation: the reference compares its raw logits (`[i][j]`: i lies on j) with its own
/// graph; we compare `blocked_by_logits` with `graph` in the blocked-by convention, the same
/// entries transposed on both sides, so the value is identical.
///
/// Two cases the reference does not handle: an image with `P = 0` (its `torch.max` of an
/// empty index fails) contributes 0 but still counts in `B`; with fewer queries than
/// objects the unmatched objects' rows/columns of `Ĝ` are 0 (logit 0, loss `ln 2` per entry,
/// no gradient), where the reference would fail on mismatched shapes.
pub fn loss_graph(
    blocked_by_logits: &Tensor,
    indices: &[Vec<(usize, usize)>],
    targets: &[Target],
) -> Result<Tensor> {
    loss_graph_weighted(blocked_by_logits, indices, targets, 1.0)
}

/// [`loss_graph`] with every edge's (`G[j][k] = 1`) term weighted by `pos_weight`
/// (BCE-with-logits' `pos_weight`): above 1 it trades precision for recall at a fixed
/// threshold. `pos_weight = 1` is the reference loss.
pub fn loss_graph_weighted(
    blocked_by_logits: &Tensor,
    indices: &[Vec<(usize, usize)>],
    targets: &[Target],
    pos_weight: f64,
) -> Result<Tensor> {
    let (b, q, _) = blocked_by_logits.dims3()?;
    let (dtype, dev) = (blocked_by_logits.dtype(), blocked_by_logits.device());
    let mut total = Tensor::zeros((), dtype, dev)?;
    for (image, pairs) in indices.iter().enumerate() {
        let p = targets[image].len();
        if p == 0 {
            continue;
        }
        let (t, tt) = selection(pairs, q, p, dtype, dev)?;
        let e = blocked_by_logits.get(image)?;
        let g_hat = tt.matmul(&e)?.matmul(&t)?;
        let y = targets[image].graph.to_device(dev)?.to_dtype(dtype)?;
        let bce = binary_cross_entropy_with_logits_weighted(&g_hat, &y, pos_weight)?;
        total = (total + (bce.mean_all()? * p as f64)?)?;
    }
    Ok((total / b.max(1) as f64)?)
}

/// The selection matrix `T` (`Q × P`) and its transpose, built on the host.
fn selection(
    pairs: &[(usize, usize)],
    q: usize,
    p: usize,
    dtype: DType,
    dev: &Device,
) -> Result<(Tensor, Tensor)> {
    let mut t = vec![0f32; q * p];
    let mut tt = vec![0f32; p * q];
    for &(query, target) in pairs {
        t[query * p + target] = 1.0;
        tt[target * q + query] = 1.0;
    }
    Ok((
        Tensor::from_vec(t, (q, p), dev)?.to_dtype(dtype)?,
        Tensor::from_vec(tt, (p, q), dev)?.to_dtype(dtype)?,
    ))
}
