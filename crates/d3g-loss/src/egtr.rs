//! EGTR's relation and connectivity losses (Im et al., CVPR 2024), for one relation class.
//!
//! Mirrors naver-ai/egtr `model/egtr.py::SceneGraphGenerationLoss.loss_relations` in
//! training mode (`rel_sample_negatives`, `rel_sample_nonmatching`, both "largest"), with
//! the final layer's matching:
//!
//! - **relation smoothing**: the target of entry `(i, j)` is `t_ij·w_i·w_j`, with `t_ij` the
//!   hard target of the two matched objects and `w_i = 1 − σ(c_i)`, `c_i` the matching
//!   cost of query i shifted so that a perfect match (class probability 1, L1 0, GIoU 1)
//!   costs `logit(smoothing)` ([`shifted_cost`]); an unmatched query gets the official
//!   large constant ([`nonmatching_cost`]), `w ≈ 0` (its targets are 0 anyway);
//! - **hard-negative sampling** per image ([`sample_entries`]): every positive; the
//!   `negatives_per_positive·P` highest-logit negatives among matched × matched pairs,
//!   the diagonal included; the `nonmatching_per_positive·P` highest-logit entries with an
//!   unmatched query; nothing when the image has no positive (`P = 0`);
//! - `loss_rel`: BCE-with-logits over every sampled entry of the batch, one mean (0 when
//!   nothing is sampled in the batch, where the reference's mean of nothing is NaN);
//! - `loss_connectivity`: BCE-with-logits over all `Q × Q` entries against 1 where the two
//!   matched objects are related, no smoothing, no sampling; the mean per image, then over
//!   the batch.
//!
//! Orientation: as everywhere in this crate, the logits come in the blocked-by orientation
//! (`[i][j]`: query i is blocked by query j, i.e. EGTR's subject j lies on object i) and
//! the targets are [`Target::graph`]. Both losses are unchanged by transposing logits and
//! targets together (every sampled set is closed under it), so this equals the reference
//! computed on its own subject-object orientation.
//!
//! Ties among the top-k logits are broken by the lower flat index (`torch.topk` leaves the
//! order unspecified).

use candle_core::{DType, Tensor};

use crate::config::{ClassLoss, EgtrLossConfig, MatcherConfig};
use crate::error::Result;
use crate::ops::binary_cross_entropy_with_logits;
use crate::target::Target;

/// EGTR's two relation logits of the final layer, `(B, Q, Q)` each, blocked-by orientation
/// (`d3g_model::graph_head::blocked_by_logits` of the model's subject-object logits).
#[derive(Debug, Clone, Copy)]
pub struct RelationPrediction<'a> {
    /// The relation logit.
    pub relation: &'a Tensor,
    /// The connectivity logit.
    pub connectivity: &'a Tensor,
}

/// `ln(1e-8)`, the focal matching cost's epsilon (the official `bias_epsilon`).
fn ln_epsilon() -> f64 {
    1e-8f64.ln()
}

fn logit(p: f64) -> f64 {
    (p / (1.0 - p)).ln()
}

/// The lowest cost a match can have: class probability 1, L1 0, GIoU 1. Under the focal
/// cost `cost_class·(1 − α)·ln(1e-8) − cost_giou` (the official `cost_min`, with its
/// hard-coded α = 0.25 replaced by the configured α); under the softmax cost (EGTR on a
/// softmax class head, which the official code does not have) `−cost_class − cost_giou`.
pub fn best_cost(matcher: &MatcherConfig, class_loss: ClassLoss) -> f64 {
    let class = match class_loss {
        ClassLoss::SigmoidFocal { alpha, .. } => (1.0 - f64::from(alpha)) * ln_epsilon(),
        ClassLoss::SoftmaxCrossEntropy => -1.0,
    };
    f64::from(matcher.cost_class) * class - f64::from(matcher.cost_giou)
}

/// A match's cost shifted so that [`best_cost`] maps to `logit(smoothing)`.
pub fn shifted_cost(cost: f64, best: f64, smoothing: f64) -> f64 {
    cost - best + logit(smoothing)
}

/// The cost the official loss gives an unmatched query:
/// `−ln(1e-8)·cost_class + 4·cost_bbox + 2·cost_giou − ln(1/smoothing − 1)`.
pub fn nonmatching_cost(matcher: &MatcherConfig, smoothing: f64) -> f64 {
    -ln_epsilon() * f64::from(matcher.cost_class)
        + 4.0 * f64::from(matcher.cost_bbox)
        + 2.0 * f64::from(matcher.cost_giou)
        + logit(smoothing)
}

/// The smoothing weight `1 − σ(c)` of a (shifted) cost, computed as `σ(−c)`.
pub fn smoothing_weight(shifted: f64) -> f64 {
    1.0 / (1.0 + shifted.exp())
}

/// The sampled flat entries `i·Q + j` of one image's `Q × Q` relation logits `logits`,
/// given the hard targets `target` (1 for an edge between two matched queries, else 0) and
/// which queries are `matched`: every positive, then the top
/// `negatives_per_positive·P` matched × matched negatives and the top
/// `nonmatching_per_positive·P` entries with an unmatched query, highest logit first (ties:
/// lower index first). Empty when there is no positive.
pub fn sample_entries(
    logits: &[f32],
    target: &[f32],
    matched: &[bool],
    cfg: &EgtrLossConfig,
) -> Vec<usize> {
    let q = matched.len();
    let positives: Vec<usize> = (0..q * q).filter(|&k| target[k] == 1.0).collect();
    let p = positives.len();
    if p == 0 {
        return Vec::new();
    }
    let both = |k: usize| matched[k / q] && matched[k % q];
    let negatives: Vec<usize> = (0..q * q)
        .filter(|&k| both(k) && target[k] != 1.0)
        .collect();
    let nonmatching: Vec<usize> = (0..q * q).filter(|&k| !both(k)).collect();
    let top = |mut pool: Vec<usize>, k: usize| -> Vec<usize> {
        pool.sort_by(|&a, &b| logits[b].total_cmp(&logits[a]).then(a.cmp(&b)));
        pool.truncate(k.min(pool.len()));
        pool
    };
    let mut out = positives;
    out.extend(top(negatives, cfg.negatives_per_positive.saturating_mul(p)));
    out.extend(top(
        nonmatching,
        cfg.nonmatching_per_positive.saturating_mul(p),
    ));
    out
}

/// `loss_rel` and `loss_connectivity` (unweighted scalars) of a batch: `relation` as the
/// criterion checked it, `indices` the final layer's `(query, target)` pairs per image and
/// `costs` their matching costs (same order), `targets` one per image.
pub(crate) fn relation_losses(
    relation: RelationPrediction,
    indices: &[Vec<(usize, usize)>],
    costs: &[Vec<f32>],
    targets: &[Target],
    (matcher, class_loss, cfg): (&MatcherConfig, ClassLoss, &EgtrLossConfig),
) -> Result<(Tensor, Tensor)> {
    let (b, q, _) = relation.relation.dims3()?;
    let dev = relation.relation.device();
    let host_logits = relation
        .relation
        .detach()
        .to_dtype(DType::F32)?
        .flatten_all()?
        .to_vec1::<f32>()?;
    let best = best_cost(matcher, class_loss);
    let mut hard = vec![0f32; b * q * q];
    let mut picked: Vec<u32> = Vec::new();
    let mut soft: Vec<f32> = Vec::new();
    for image in 0..b {
        let graph = targets[image]
            .graph
            .to_dtype(DType::F32)?
            .flatten_all()?
            .to_vec1::<f32>()?;
        let p = targets[image].len();
        let mut object = vec![None; q];
        let mut weight = vec![smoothing_weight(nonmatching_cost(matcher, cfg.smoothing)); q];
        for (&(query, target), &cost) in indices[image].iter().zip(&costs[image]) {
            object[query] = Some(target);
            let shifted = shifted_cost(f64::from(cost), best, cfg.smoothing);
            weight[query] = smoothing_weight(shifted);
        }
        let t = &mut hard[image * q * q..(image + 1) * q * q];
        for i in 0..q {
            for j in 0..q {
                if let (Some(a), Some(c)) = (object[i], object[j]) {
                    t[i * q + j] = if graph[a * p + c] > 0.5 { 1.0 } else { 0.0 };
                }
            }
        }
        let matched: Vec<bool> = object.iter().map(Option::is_some).collect();
        let logits = &host_logits[image * q * q..(image + 1) * q * q];
        for k in sample_entries(logits, t, &matched, cfg) {
            let (i, j) = (k / q, k % q);
            picked.push((image * q * q + k) as u32);
            soft.push((f64::from(t[k]) * weight[i] * weight[j]) as f32);
        }
    }
    let dtype = relation.relation.dtype();
    let loss_rel = if picked.is_empty() {
        Tensor::zeros((), dtype, dev)?
    } else {
        let n = picked.len();
        let index = Tensor::from_vec(picked, n, dev)?;
        let x = relation.relation.flatten_all()?.index_select(&index, 0)?;
        let y = Tensor::from_vec(soft, n, dev)?.to_dtype(dtype)?;
        binary_cross_entropy_with_logits(&x, &y)?.mean_all()?
    };
    let y = Tensor::from_vec(hard, (b, q, q), dev)?.to_dtype(dtype)?;
    // Equal-size images: the mean of the per-image means is the mean of everything.
    let loss_connectivity =
        binary_cross_entropy_with_logits(relation.connectivity, &y)?.mean_all()?;
    Ok((loss_rel, loss_connectivity))
}
