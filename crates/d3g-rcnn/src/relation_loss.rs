//! The relation loss of the R-CNN baselines (`RelCELoss` of the D3G code): a class-weighted
//! cross-entropy over the 3-way relation logits, with the accuracy and edge recall that the
//! reference logs beside it.
//!
//! With class weights `w = (0.1, 1, 1)` ([`RELATION_CLASS_WEIGHTS`]) and labels `y`, the loss is
//! PyTorch's weighted mean `Σ_i w[y_i]·nll_i / Σ_i w[y_i]`, `nll_i = −log softmax(x_i)[y_i]`
//! (`F.cross_entropy(x, y, weight=w)`). The log-softmax is composed of differentiable ops
//! (max-shift, exp, sum, log), so the gradient reaches the logits.
//!
//! The statistics carry no gradient: `rel_acc` is the share of all pairs whose argmax (first
//! maximum on ties, as `torch.argmax`) is the label, `edge_recall` the share of the pairs with
//! label ≠ 0 predicted with their class (0 when there are none, as the reference's
//! `nan_to_num`).

use candle_core::{DType, Tensor, D};

use crate::error::{RcnnError, Result};

/// The class weights of the relation cross-entropy: 0.1 for "no relation", 1 for both
/// directions.
pub const RELATION_CLASS_WEIGHTS: [f64; 3] = [0.1, 1.0, 1.0];

/// The relation loss and its statistics.
#[derive(Debug, Clone)]
pub struct RelationLoss {
    /// The weighted cross-entropy, a scalar tensor of the logits' dtype (differentiable).
    pub loss: Tensor,
    /// The share of pairs whose predicted class is the label.
    pub rel_acc: f32,
    /// The share of pairs with label ≠ 0 whose predicted class is the label (0 without such
    /// pairs).
    pub edge_recall: f32,
}

/// The relation loss of `logits` `(P, 3)` against `labels` (one per row, each 0, 1 or 2); see
/// the [module docs](self). An empty batch (`P = 0`) gives a zero loss and zero statistics
/// (PyTorch would give NaN).
///
/// # Errors
/// [`RcnnError::Shape`] if `logits` is not `(P, 3)`; [`RcnnError::LengthMismatch`] if there is
/// not one label per row; [`RcnnError::BadLabel`] for a label above 2; [`RcnnError::NaN`] for a
/// row with a NaN logit; [`RcnnError::Candle`].
pub fn relation_loss(logits: &Tensor, labels: &[u8]) -> Result<RelationLoss> {
    let p = match *logits.dims() {
        [p, 3] => p,
        ref d => {
            return Err(RcnnError::Shape(format!(
                "relation logits must be (P, 3), got {d:?}"
            )))
        }
    };
    if labels.len() != p {
        return Err(RcnnError::LengthMismatch {
            what: "relation labels",
            got: labels.len(),
            expected: p,
        });
    }
    if let Some(index) = labels.iter().position(|&y| y > 2) {
        return Err(RcnnError::BadLabel {
            index,
            value: labels[index],
        });
    }
    let rows: Vec<Vec<f64>> = logits.to_dtype(DType::F64)?.to_vec2()?;
    if let Some(index) = rows.iter().position(|r| r.iter().any(|v| v.is_nan())) {
        return Err(RcnnError::NaN {
            what: "logit row",
            index,
        });
    }
    let (dtype, dev) = (logits.dtype(), logits.device());
    if p == 0 {
        return Ok(RelationLoss {
            loss: Tensor::zeros((), dtype, dev)?,
            rel_acc: 0.0,
            edge_recall: 0.0,
        });
    }

    // Statistics on the CPU copy.
    let (mut correct, mut edges, mut edges_correct) = (0usize, 0usize, 0usize);
    for (row, &y) in rows.iter().zip(labels) {
        let mut best = 0;
        for c in 1..3 {
            if row[c] > row[best] {
                best = c;
            }
        }
        let hit = best == y as usize;
        correct += usize::from(hit);
        if y > 0 {
            edges += 1;
            edges_correct += usize::from(hit);
        }
    }
    let rel_acc = (correct as f64 / p as f64) as f32;
    let edge_recall = if edges == 0 {
        0.0
    } else {
        (edges_correct as f64 / edges as f64) as f32
    };

    // log softmax, shifted by the (constant) row maximum.
    let shift = logits.max_keepdim(D::Minus1)?.detach();
    let z = logits.broadcast_sub(&shift)?;
    let lse = z.exp()?.sum_keepdim(D::Minus1)?.log()?;
    let log_p = z.broadcast_sub(&lse)?;
    let idx: Vec<u32> = labels.iter().map(|&y| u32::from(y)).collect();
    let idx = Tensor::from_vec(idx, (p, 1), dev)?;
    let picked = log_p.gather(&idx, 1)?.squeeze(1)?;
    let w: Vec<f64> = labels
        .iter()
        .map(|&y| RELATION_CLASS_WEIGHTS[y as usize])
        .collect();
    let w_sum: f64 = w.iter().sum();
    let w = Tensor::from_vec(w, p, dev)?.to_dtype(dtype)?;
    let loss = ((picked * w)?.sum_all()?.neg()? / w_sum)?;
    Ok(RelationLoss {
        loss,
        rel_acc,
        edge_recall,
    })
}
