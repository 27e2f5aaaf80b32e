//! Hungarian matching between the queries of one prediction layer and the targets.
//!
//! Mirrors facebookresearch/detr `models/matcher.py::HungarianMatcher.forward`. Per image
//! the cost of query `i` and target `j` is
//!
//! `C[i][j] = cost_bbox·L1(cxcywh) − cost_class·softmax(logits_i)[label_j] − cost_giou·GIoU`
//!
//! solved as a linear sum assignment. Under the sigmoid focal class loss the class term is
//! Deformable DETR's (`models/matcher.py`): with `p = σ(logits_i[label_j])`,
//! `cost_class·[α(1 − p)^γ·(−log(p + 1e-8)) − (1 − α)p^γ·(−log(1 − p + 1e-8))]`, where
//! `α`, `γ` are the configured ones (the reference hard-codes 0.25 and 2, the preset's).
//!
//! DETR calls SciPy's `linear_sum_assignment` on the detached CPU cost; here the cost is
//! built in plain `f32` (the focal class term in `f64`, see `focal_class_cost`) from host
//! copies of the detached tensors and solved with `pathfinding`'s Kuhn–Munkres, which needs
//! integer weights and at most as many rows as columns. Costs are therefore shifted and scaled to `0..=2^40`
//! (exact far beyond `f32` precision; shifting every entry by one constant cannot change the
//! optimum because every row of the smaller side is assigned), and the matrix is transposed
//! so that the smaller side forms the rows.
//!
//! Unlike DETR, non-finite costs (NaN or infinite predictions) are an error, not an endless
//! loop, and an image with no targets (or no queries) simply has no pairs.

use candle_core::{DType, Tensor};
use pathfinding::prelude::{kuhn_munkres, Matrix};

use crate::box_ops::plain;
use crate::config::{ClassLoss, MatcherConfig};
use crate::error::{LossError, Result};
use crate::target::{HostTarget, Target};

/// Resolution of the integer weights handed to Kuhn–Munkres.
const SCALE: f64 = (1u64 << 40) as f64;

/// The Hungarian matcher of DETR (and of Deformable DETR, with the focal class cost).
#[derive(Debug, Clone)]
pub struct HungarianMatcher {
    cfg: MatcherConfig,
    class_loss: ClassLoss,
}

/// Detached CPU copy of one layer's predictions: `(B, Q, columns)` raw logits and
/// `(B, Q, 4)` boxes. The logits stay raw for either class loss: the softmax cost
/// normalizes each row once, the focal cost takes the sigmoid of the one logit it reads.
#[derive(Debug, Clone)]
pub(crate) struct HostPredictions {
    pub batch: usize,
    pub queries: usize,
    pub classes: usize,
    pub logits: Vec<f32>,
    pub boxes: Vec<f32>,
}

impl HostPredictions {
    /// Copies `logits` and `boxes` (shapes already checked by the caller) to the host.
    pub fn new(logits: &Tensor, boxes: &Tensor) -> Result<Self> {
        let (batch, queries, classes) = logits.dims3()?;
        Ok(Self {
            batch,
            queries,
            classes,
            logits: logits
                .detach()
                .to_dtype(DType::F32)?
                .flatten_all()?
                .to_vec1()?,
            boxes: boxes
                .detach()
                .to_dtype(DType::F32)?
                .flatten_all()?
                .to_vec1()?,
        })
    }

    fn image_logits(&self, b: usize) -> &[f32] {
        let n = self.queries * self.classes;
        &self.logits[b * n..(b + 1) * n]
    }

    fn image_boxes(&self, b: usize) -> &[f32] {
        let n = self.queries * 4;
        &self.boxes[b * n..(b + 1) * n]
    }
}

impl HungarianMatcher {
    /// A matcher with the given costs (validated) and DETR's softmax class cost.
    pub fn new(cfg: MatcherConfig) -> Result<Self> {
        Self::with_class_loss(cfg, ClassLoss::SoftmaxCrossEntropy)
    }

    /// A matcher with the given costs and the class cost of `class_loss` (both validated).
    pub fn with_class_loss(cfg: MatcherConfig, class_loss: ClassLoss) -> Result<Self> {
        cfg.validate()?;
        class_loss.validate()?;
        Ok(Self { cfg, class_loss })
    }

    /// The matching costs.
    pub fn config(&self) -> &MatcherConfig {
        &self.cfg
    }

    /// The class loss whose class cost the matcher uses.
    pub fn class_loss(&self) -> ClassLoss {
        self.class_loss
    }

    /// Matches a batch: `logits` `(B, Q, C+1)` under the softmax cost or `(B, Q, C)` under
    /// the focal cost, `boxes` `(B, Q, 4)` normalized `cx, cy, w, h`, one [`Target`] per
    /// image (labels below `C`). Returns per image the `(query, target)` pairs, sorted by
    /// query, `min(Q, P)` of them.
    pub fn forward(
        &self,
        logits: &Tensor,
        boxes: &Tensor,
        targets: &[Target],
    ) -> Result<Vec<Vec<(usize, usize)>>> {
        let layer = "predictions";
        let expected = match self.class_loss {
            ClassLoss::SoftmaxCrossEntropy => "(B, Q, C+1)",
            ClassLoss::SigmoidFocal { .. } => "(B, Q, C)",
        };
        let (b, q, c) = dims3(logits, layer, "logits", expected)?;
        if boxes.dims() != [b, q, 4] {
            return Err(LossError::PredictionShape {
                layer: layer.into(),
                field: "boxes",
                got: boxes.dims().to_vec(),
                expected: format!("[{b}, {q}, 4]"),
            });
        }
        if targets.len() != b {
            return Err(LossError::PredictionShape {
                layer: layer.into(),
                field: "logits",
                got: logits.dims().to_vec(),
                expected: format!("batch size {} (one per target)", targets.len()),
            });
        }
        let host: Vec<HostTarget> = targets
            .iter()
            .enumerate()
            .map(|(i, t)| HostTarget::new(t, i, self.class_loss.num_classes(c)))
            .collect::<Result<_>>()?;
        self.match_host(layer, &HostPredictions::new(logits, boxes)?, &host)
    }

    /// Matches host copies of a layer (the criterion's entry point).
    pub(crate) fn match_host(
        &self,
        layer: &str,
        preds: &HostPredictions,
        targets: &[HostTarget],
    ) -> Result<Vec<Vec<(usize, usize)>>> {
        (0..preds.batch)
            .map(|b| {
                let t = &targets[b];
                let cost = self.cost_matrix(
                    preds.image_logits(b),
                    preds.classes,
                    preds.image_boxes(b),
                    &t.labels,
                    &t.boxes,
                );
                let p = t.labels.len();
                if let Some(k) = cost.iter().position(|c| !c.is_finite()) {
                    return Err(LossError::NonFiniteCost {
                        layer: layer.into(),
                        image: b,
                        query: k / p,
                        target: k % p,
                        value: cost[k],
                    });
                }
                Ok(solve(&cost, preds.queries, p))
            })
            .collect()
    }

    /// The cost of every matched pair of `indices` (the result of
    /// [`HungarianMatcher::match_host`] on the same predictions and targets), per image in
    /// the same order: EGTR's relation smoothing reads them.
    pub(crate) fn matching_costs(
        &self,
        preds: &HostPredictions,
        targets: &[HostTarget],
        indices: &[Vec<(usize, usize)>],
    ) -> Vec<Vec<f32>> {
        indices
            .iter()
            .enumerate()
            .map(|(b, pairs)| {
                let t = &targets[b];
                let p = t.labels.len();
                let cost = self.cost_matrix(
                    preds.image_logits(b),
                    preds.classes,
                    preds.image_boxes(b),
                    &t.labels,
                    &t.boxes,
                );
                pairs.iter().map(|&(q, j)| cost[q * p + j]).collect()
            })
            .collect()
    }

    /// The `Q × P` cost matrix (row-major) of one image: `logits` is `Q × classes`
    /// (row-major; including the no-object column under the softmax cost), `boxes` is
    /// `Q × 4` normalized `cx, cy, w, h`; target boxes are normalized `cx, cy, w, h` too.
    pub fn cost_matrix(
        &self,
        logits: &[f32],
        classes: usize,
        boxes: &[f32],
        tgt_labels: &[u32],
        tgt_boxes: &[[f32; 4]],
    ) -> Vec<f32> {
        let queries = boxes.len() / 4;
        let tgt_xyxy: Vec<[f32; 4]> = tgt_boxes
            .iter()
            .map(|&b| plain::box_cxcywh_to_xyxy(b))
            .collect();
        let mut cost = Vec::with_capacity(queries * tgt_labels.len());
        for q in 0..queries {
            let row = &logits[q * classes..(q + 1) * classes];
            let class_cost = RowClassCost::new(self.class_loss, row);
            let pb = [
                boxes[4 * q],
                boxes[4 * q + 1],
                boxes[4 * q + 2],
                boxes[4 * q + 3],
            ];
            let pb_xyxy = plain::box_cxcywh_to_xyxy(pb);
            for (t, (&label, tb)) in tgt_labels.iter().zip(tgt_boxes).enumerate() {
                let class = class_cost.cost(row[label as usize]);
                let l1: f32 = (0..4).map(|k| (pb[k] - tb[k]).abs()).sum();
                let giou = plain::generalized_box_iou(pb_xyxy, tgt_xyxy[t]);
                cost.push(
                    self.cfg.cost_bbox * l1 + self.cfg.cost_class * class
                        - self.cfg.cost_giou * giou,
                );
            }
        }
        cost
    }
}

/// The class cost of one query as a function of its logit of the target class.
enum RowClassCost {
    /// `−softmax(row)[label] = −exp(row[label] − max) / Σ exp(row − max)`, the row's max and
    /// sum computed once.
    Softmax { max: f32, sum: f32 },
    /// Deformable DETR's focal cost (see [`focal_class_cost`]).
    Focal { alpha: f32, gamma: f32 },
}

impl RowClassCost {
    fn new(class_loss: ClassLoss, row: &[f32]) -> Self {
        match class_loss {
            ClassLoss::SoftmaxCrossEntropy => {
                let max = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                let sum: f32 = row.iter().map(|&x| (x - max).exp()).sum();
                Self::Softmax { max, sum }
            }
            ClassLoss::SigmoidFocal { alpha, gamma } => Self::Focal { alpha, gamma },
        }
    }

    fn cost(&self, logit: f32) -> f32 {
        match *self {
            Self::Softmax { max, sum } => -((logit - max).exp() / sum),
            Self::Focal { alpha, gamma } => focal_class_cost(logit, alpha, gamma),
        }
    }
}

/// Deformable DETR's matching class cost of one logit: `p = σ(logit)`,
/// `pos = α(1 − p)^γ·(−log(p + 1e-8))`, `neg = (1 − α)p^γ·(−log(1 − p + 1e-8))`, cost
/// `pos − neg` (lower for a confident correct class; finite even for infinite logits).
///
/// Evaluated in `f64`: in `f32` (the reference's precision) `1 − p` is a few ulps where `σ`
/// saturates, e.g. `σ(15) = 1 − 3.1e-7`, and the cost is off by 0.11 there; elsewhere the two
/// agree to `f32` rounding.
fn focal_class_cost(logit: f32, alpha: f32, gamma: f32) -> f32 {
    let (x, alpha, gamma) = (f64::from(logit), f64::from(alpha), f64::from(gamma));
    // p and 1 − p = σ(−x), each to full relative precision.
    let (p, q) = (1.0 / (1.0 + (-x).exp()), 1.0 / (1.0 + x.exp()));
    let pos = alpha * q.powf(gamma) * -(p + 1e-8).ln();
    let neg = (1.0 - alpha) * p.powf(gamma) * -(q + 1e-8).ln();
    (pos - neg) as f32
}

/// Minimum-cost assignment of a `rows × cols` row-major cost matrix: `min(rows, cols)`
/// `(row, col)` pairs sorted by row (SciPy's `linear_sum_assignment`).
pub fn linear_sum_assignment(
    cost: &[f32],
    rows: usize,
    cols: usize,
) -> Result<Vec<(usize, usize)>> {
    let bad = |reason: String| LossError::CostMatrix {
        rows,
        cols,
        len: cost.len(),
        reason,
    };
    if rows.checked_mul(cols) != Some(cost.len()) {
        return Err(bad("entry count is not rows × cols".into()));
    }
    if let Some(k) = cost.iter().position(|c| !c.is_finite()) {
        return Err(bad(format!(
            "entry [{}][{}] = {} is not finite",
            k / cols,
            k % cols,
            cost[k]
        )));
    }
    Ok(solve(cost, rows, cols))
}

/// Kuhn–Munkres on a finite `rows × cols` cost matrix.
fn solve(cost: &[f32], rows: usize, cols: usize) -> Vec<(usize, usize)> {
    if rows == 0 || cols == 0 {
        return Vec::new();
    }
    let (min, max) = cost
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &c| {
            (lo.min(f64::from(c)), hi.max(f64::from(c)))
        });
    let range = max - min;
    let scale = if range > 0.0 { SCALE / range } else { 0.0 };
    // Maximize −cost: the weight of entry c is −round((c − min) · scale).
    let weight =
        |r: usize, c: usize| -((f64::from(cost[r * cols + c]) - min) * scale).round() as i64;
    let mut pairs: Vec<(usize, usize)> = if cols >= rows {
        let m = Matrix::from_fn(rows, cols, |(r, c)| weight(r, c));
        let (_, assignment) = kuhn_munkres(&m);
        assignment.into_iter().enumerate().collect()
    } else {
        let m = Matrix::from_fn(cols, rows, |(c, r)| weight(r, c));
        let (_, assignment) = kuhn_munkres(&m);
        assignment
            .into_iter()
            .enumerate()
            .map(|(c, r)| (r, c))
            .collect()
    };
    pairs.sort_unstable();
    pairs
}

/// `dims3` with a named shape error.
pub(crate) fn dims3(
    t: &Tensor,
    layer: &str,
    field: &'static str,
    expected: &str,
) -> Result<(usize, usize, usize)> {
    match t.dims() {
        &[a, b, c] => Ok((a, b, c)),
        other => Err(LossError::PredictionShape {
            layer: layer.into(),
            field,
            got: other.to_vec(),
            expected: expected.into(),
        }),
    }
}
