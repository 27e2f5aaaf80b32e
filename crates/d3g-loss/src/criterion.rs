//! The D3G training objective over every decoder layer: `SetCriterion`.
//!
//! Mirrors facebookresearch/detr `models/detr.py::SetCriterion.forward` together with
//! paolotron/D3G `models/detr_graph.py::GraphSetCriterion` (losses `labels`, `boxes`,
//! `graph`) and the two-stage branch of `deformable_detr.py::SetCriterion.forward`:
//!
//! - every layer is matched on its own (DETR rematches each `aux_outputs` entry);
//! - `num_boxes` = total number of targets in the batch, at least 1;
//! - the class term follows [`LossConfig::class_loss`]: DETR's softmax cross-entropy
//!   ([`loss_labels`]) or Deformable DETR's sigmoid focal loss ([`loss_labels_focal`]),
//!   with the matching class cost to go with it, at every layer; its key is `loss_ce`
//!   either way (the reference keeps the name for the focal term);
//! - keys: the final layer gives `loss_ce`, `loss_bbox`, `loss_giou`, `loss_graph`;
//!   auxiliary layer `i` (first decoder layer = 0) the same with suffix `_i`; two-stage
//!   encoder proposals the node terms with suffix `_enc`; plus `class_error` and
//!   `cardinality_error` of the final layer (logged only, no gradient, as DETR);
//! - `total = Σ_layers (weight_ce·ce + weight_bbox·l1 + weight_giou·giou)
//!   + weight_relation · Σ_layers graph`: D3G scales every layer's graph loss (aux
//!   included) by `GRAPH_WEIGHT` inside `loss_graph`, and detectron2 sums the dict.
//!   `terms` hold the unweighted values.
//!
//! Two-stage proposals: Deformable DETR's reference matches them against class-agnostic
//! copies of the targets (`bin_targets`, labels zeroed, for its sigmoid focal loss) and
//! D3G's graph model never enables two-stage. Our detector uses DETR's softmax over
//! `num_classes + 1` with a shared class head, so the proposals are matched and supervised
//! with the **real labels** (as the project's two-stage design specifies), under either
//! class loss; they get no relation loss unless `blocked_by_logits` is given for them.

use candle_core::{DType, Tensor};

use crate::config::RelationLoss;
use crate::config::{ClassLoss, LossConfig};
use crate::egtr::{relation_losses, RelationPrediction};
use crate::error::{LossError, Result};
use crate::losses::{
    loss_boxes, loss_graph_weighted, loss_labels, loss_labels_assigned, loss_labels_focal,
};
use crate::matcher::{dims3, HostPredictions, HungarianMatcher};
use crate::target::{HostTarget, Target};

/// The outputs of one prediction layer.
#[derive(Debug, Clone, Copy)]
pub struct LayerPrediction<'a> {
    /// Class logits: `(B, Q, num_classes + 1)` under the softmax cross-entropy, the last
    /// column being "no object"; `(B, Q, num_classes)` under the sigmoid focal loss.
    pub logits: &'a Tensor,
    /// `(B, Q, 4)` boxes, normalized `cx, cy, w, h`.
    pub boxes: &'a Tensor,
    /// `(B, Q, Q)` relation logits in our convention (`[i][j]`: query i is blocked by
    /// query j), i.e. `d3g_model::graph_head::blocked_by_logits(raw)` of this layer.
    pub blocked_by_logits: Option<&'a Tensor>,
}

impl<'a> LayerPrediction<'a> {
    /// A layer of class logits and boxes without relation logits.
    pub fn nodes(logits: &'a Tensor, boxes: &'a Tensor) -> Self {
        Self {
            logits,
            boxes,
            blocked_by_logits: None,
        }
    }
}

/// Result of [`SetCriterion::loss`].
#[derive(Debug, Clone)]
pub struct LossOutput {
    /// The weighted total, a scalar to call `backward` on.
    pub total: Tensor,
    /// Every unweighted term by DETR's key (`loss_ce`, `loss_bbox_0`, `loss_giou_enc`, …).
    pub terms: Vec<(String, f32)>,
    /// The final layer's `(query, target)` pairs per image, sorted by query.
    pub indices: Vec<Vec<(usize, usize)>>,
}

impl LossOutput {
    /// The value of the term `name`, if it was computed.
    pub fn term(&self, name: &str) -> Option<f32> {
        self.terms.iter().find(|(k, _)| k == name).map(|&(_, v)| v)
    }
}

/// DETR's set criterion with D3G's relation loss.
#[derive(Debug, Clone)]
pub struct SetCriterion {
    num_classes: usize,
    cfg: LossConfig,
    matcher: HungarianMatcher,
}

impl SetCriterion {
    /// A criterion for `num_classes` real classes (DETR's meaning: max id + 1; logits have
    /// `num_classes + 1` columns under the softmax cross-entropy, the last being no-object,
    /// and `num_classes` under the sigmoid focal loss). Validates `cfg`.
    pub fn new(num_classes: usize, cfg: LossConfig) -> Result<Self> {
        cfg.validate()?;
        if num_classes == 0 {
            return Err(LossError::Config {
                field: "num_classes",
                value: 0.0,
                reason: "needs at least one real class",
            });
        }
        Ok(Self {
            num_classes,
            cfg,
            matcher: HungarianMatcher::with_class_loss(cfg.matcher, cfg.class_loss)?,
        })
    }

    /// The loss configuration.
    pub fn config(&self) -> &LossConfig {
        &self.cfg
    }

    /// The matcher (the same costs are used for every layer).
    pub fn matcher(&self) -> &HungarianMatcher {
        &self.matcher
    }

    /// Computes every term: `layers` are the decoder layers, first to last (the last is the
    /// final prediction, the others auxiliary), `enc` the optional two-stage proposals,
    /// `targets` one per image.
    pub fn loss(
        &self,
        layers: &[LayerPrediction],
        enc: Option<LayerPrediction>,
        targets: &[Target],
    ) -> Result<LossOutput> {
        let Some(last) = layers.len().checked_sub(1) else {
            return Err(LossError::NoLayers);
        };
        let host = self.host_targets(targets)?;
        let num_boxes = (host.iter().map(|t| t.labels.len()).sum::<usize>()).max(1) as f64;

        let mut named: Vec<(String, String, LayerPrediction)> =
            vec![("final layer".into(), String::new(), layers[last])];
        for (i, layer) in layers[..last].iter().enumerate() {
            named.push((format!("aux layer {i}"), format!("_{i}"), *layer));
        }
        if let Some(enc) = enc {
            named.push(("enc proposals".into(), "_enc".into(), enc));
        }
        // The encoder's targets under a one-to-many assignment: each object listed
        // `repeats` times (copy c of object j is c·P + j).
        let repeats = self.cfg.encoder.repeats;
        let repeated: Vec<HostTarget> = match repeats {
            1 => Vec::new(),
            r => host.iter().map(|t| t.repeated(r)).collect(),
        };

        let mut total: Option<Tensor> = None;
        let mut terms = Vec::new();
        let mut final_indices = Vec::new();
        for (k, (layer_name, suffix, pred)) in named.iter().enumerate() {
            self.check_layer(layer_name, pred, targets.len())?;
            let (host, num_boxes) = match suffix.as_str() {
                "_enc" if repeats > 1 => (&repeated, num_boxes * repeats as f64),
                _ => (&host, num_boxes),
            };
            let host_pred = HostPredictions::new(pred.logits, pred.boxes)?;
            let indices = self.matcher.match_host(layer_name, &host_pred, host)?;
            let ce = match self.cfg.class_loss {
                ClassLoss::SoftmaxCrossEntropy => {
                    loss_labels(pred.logits, &indices, host, self.cfg.eos_coef)?
                }
                ClassLoss::SigmoidFocal { alpha, gamma } => {
                    loss_labels_focal(pred.logits, &indices, host, num_boxes, alpha, gamma)?
                }
            };
            let (l1, giou) = loss_boxes(pred.boxes, &indices, host, num_boxes)?;
            let mut layer_total = self.node_total(&ce, &l1, &giou)?;
            terms.push((format!("loss_ce{suffix}"), scalar(&ce)?));
            terms.push((format!("loss_bbox{suffix}"), scalar(&l1)?));
            terms.push((format!("loss_giou{suffix}"), scalar(&giou)?));
            if let Some(graph_logits) = pred.blocked_by_logits {
                if !self.cfg.relation.is_dense() {
                    return Err(LossError::RelationLossUnsupported {
                        operation: "a relation loss on every decoder layer",
                        relation_loss: "egtr",
                    });
                }
                let pos_weight = f64::from(self.cfg.relation_pos_weight);
                let graph = loss_graph_weighted(graph_logits, &indices, targets, pos_weight)?;
                terms.push((format!("loss_graph{suffix}"), scalar(&graph)?));
                layer_total =
                    (layer_total + graph.affine(f64::from(self.cfg.weight_relation), 0.0)?)?;
            }
            total = Some(match total {
                Some(t) => (t + layer_total)?,
                None => layer_total,
            });
            if k == 0 {
                terms.push((
                    "class_error".into(),
                    class_error(&host_pred, &indices, host),
                ));
                terms.push((
                    "cardinality_error".into(),
                    cardinality_error(&host_pred, host, self.cfg.class_loss),
                ));
                final_indices = indices;
            }
        }
        let total = total.ok_or(LossError::NoLayers)?;
        Ok(LossOutput {
            total,
            terms,
            indices: final_indices,
        })
    }

    /// The EGTR baseline's objective on the final layer `last` and its relation logits
    /// `relation` (naver-ai/egtr `SceneGraphGenerationLoss` in training mode, no auxiliary
    /// layers): `weight_ce·ce + weight_bbox·l1 + weight_giou·giou + weight_relation·rel +
    /// weight_connectivity·connectivity`, the relation terms as [`crate::egtr`] describes.
    /// Terms: `loss_ce`, `loss_bbox`, `loss_giou`, `loss_rel`, `loss_connectivity`,
    /// `class_error`, `cardinality_error`. The configuration's relation loss must be
    /// [`RelationLoss::Egtr`]; `last.blocked_by_logits` is not read.
    pub fn egtr_loss(
        &self,
        last: LayerPrediction,
        relation: RelationPrediction,
        targets: &[Target],
    ) -> Result<LossOutput> {
        let RelationLoss::Egtr(egtr) = self.cfg.relation else {
            return Err(LossError::RelationLossUnsupported {
                operation: "the EGTR loss",
                relation_loss: "dense",
            });
        };
        let layer = "final layer";
        self.check_layer(layer, &last, targets.len())?;
        let (b, q) = (last.logits.dim(0)?, last.logits.dim(1)?);
        for (field, t) in [
            ("relation logits", relation.relation),
            ("connectivity logits", relation.connectivity),
        ] {
            if t.dims() != [b, q, q] {
                return Err(LossError::PredictionShape {
                    layer: layer.into(),
                    field,
                    got: t.dims().to_vec(),
                    expected: format!("[{b}, {q}, {q}]"),
                });
            }
        }
        let host = self.host_targets(targets)?;
        let num_boxes = (host.iter().map(|t| t.labels.len()).sum::<usize>()).max(1) as f64;
        let host_pred = HostPredictions::new(last.logits, last.boxes)?;
        let indices = self.matcher.match_host(layer, &host_pred, &host)?;
        let costs = self.matcher.matching_costs(&host_pred, &host, &indices);
        let ce = match self.cfg.class_loss {
            ClassLoss::SoftmaxCrossEntropy => {
                loss_labels(last.logits, &indices, &host, self.cfg.eos_coef)?
            }
            ClassLoss::SigmoidFocal { alpha, gamma } => {
                loss_labels_focal(last.logits, &indices, &host, num_boxes, alpha, gamma)?
            }
        };
        let (l1, giou) = loss_boxes(last.boxes, &indices, &host, num_boxes)?;
        let settings = (&self.cfg.matcher, self.cfg.class_loss, &egtr);
        let (rel, connectivity) = relation_losses(relation, &indices, &costs, targets, settings)?;
        let total = ((self.node_total(&ce, &l1, &giou)?
            + rel.affine(f64::from(self.cfg.weight_relation), 0.0)?)?
            + connectivity.affine(f64::from(egtr.weight_connectivity), 0.0)?)?;
        let terms = vec![
            ("loss_ce".to_string(), scalar(&ce)?),
            ("loss_bbox".to_string(), scalar(&l1)?),
            ("loss_giou".to_string(), scalar(&giou)?),
            ("loss_rel".to_string(), scalar(&rel)?),
            ("loss_connectivity".to_string(), scalar(&connectivity)?),
            (
                "class_error".to_string(),
                class_error(&host_pred, &indices, &host),
            ),
            (
                "cardinality_error".to_string(),
                cardinality_error(&host_pred, &host, self.cfg.class_loss),
            ),
        ];
        Ok(LossOutput {
            total,
            terms,
            indices,
        })
    }

    /// DN-DETR's denoising loss: `layers` are the denoising queries' predictions at every
    /// decoder layer, first to last, and `assignment[b]` the `(query, target)` pair of every
    /// real denoising query of image `b` (no matching: each query reconstructs the object it
    /// was noised from). Per layer: cross-entropy over the assigned queries (mean), L1 and
    /// `1 − GIoU` divided by the number of pairs, weighted as the matching terms.
    /// Terms: `loss_ce_dn`, `loss_bbox_dn`, `loss_giou_dn` for the final layer and
    /// `…_dn_{i}` for decoder layer `i` before it. `indices` of the result is `assignment`.
    ///
    /// Defined for the softmax cross-entropy only (Deformable DETR has no denoising
    /// queries): under the sigmoid focal loss it is a [`LossError::ClassLossUnsupported`].
    pub fn denoising_loss(
        &self,
        layers: &[LayerPrediction],
        assignment: &[Vec<(usize, usize)>],
        targets: &[Target],
    ) -> Result<LossOutput> {
        if self.cfg.class_loss != ClassLoss::SoftmaxCrossEntropy {
            return Err(LossError::ClassLossUnsupported {
                operation: "the denoising loss",
                class_loss: self.cfg.class_loss.name(),
                reason: "it supervises softmax logits with a no-object column",
            });
        }
        let Some(last) = layers.len().checked_sub(1) else {
            return Err(LossError::NoLayers);
        };
        let host = self.host_targets(targets)?;
        if assignment.len() != host.len() {
            return Err(LossError::Batch {
                what: "denoising assignment",
                got: assignment.len(),
                expected: host.len(),
            });
        }
        for (image, pairs) in assignment.iter().enumerate() {
            if let Some(&(_, t)) = pairs.iter().find(|&&(_, t)| t >= host[image].labels.len()) {
                return Err(LossError::Batch {
                    what: "denoising target index",
                    got: t,
                    expected: host[image].labels.len(),
                });
            }
        }
        let pairs = (assignment.iter().map(Vec::len).sum::<usize>()).max(1) as f64;
        let mut total: Option<Tensor> = None;
        let mut terms = Vec::new();
        for (i, pred) in layers.iter().enumerate() {
            let name = if i == last {
                "dn final layer".to_string()
            } else {
                format!("dn layer {i}")
            };
            self.check_layer(&name, pred, targets.len())?;
            let q = pred.logits.dim(1)?;
            if let Some(&(query, _)) = assignment.iter().flatten().find(|&&(query, _)| query >= q) {
                return Err(LossError::Batch {
                    what: "denoising query index",
                    got: query,
                    expected: q,
                });
            }
            let suffix = if i == last {
                "_dn".to_string()
            } else {
                format!("_dn_{i}")
            };
            let ce = loss_labels_assigned(pred.logits, assignment, &host)?;
            let (l1, giou) = loss_boxes(pred.boxes, assignment, &host, pairs)?;
            let layer_total = self.node_total(&ce, &l1, &giou)?;
            terms.push((format!("loss_ce{suffix}"), scalar(&ce)?));
            terms.push((format!("loss_bbox{suffix}"), scalar(&l1)?));
            terms.push((format!("loss_giou{suffix}"), scalar(&giou)?));
            total = Some(match total {
                Some(t) => (t + layer_total)?,
                None => layer_total,
            });
        }
        Ok(LossOutput {
            total: total.ok_or(LossError::NoLayers)?,
            terms,
            indices: assignment.to_vec(),
        })
    }

    /// The validated host copies of `targets`.
    fn host_targets(&self, targets: &[Target]) -> Result<Vec<HostTarget>> {
        targets
            .iter()
            .enumerate()
            .map(|(i, t)| HostTarget::new(t, i, self.num_classes))
            .collect()
    }

    /// `weight_ce·ce + weight_bbox·l1 + weight_giou·giou`, a layer's node terms weighted.
    fn node_total(&self, ce: &Tensor, l1: &Tensor, giou: &Tensor) -> Result<Tensor> {
        Ok(((ce.affine(f64::from(self.cfg.weight_ce), 0.0)?
            + l1.affine(f64::from(self.cfg.weight_bbox), 0.0)?)?
            + giou.affine(f64::from(self.cfg.weight_giou), 0.0)?)?)
    }

    /// Shape checks of one layer against the batch and the class loss.
    fn check_layer(&self, layer: &str, pred: &LayerPrediction, batch: usize) -> Result<()> {
        let columns = self.cfg.class_loss.logit_columns(self.num_classes);
        let expected = format!("[{batch}, Q ≥ 1, {columns}]");
        let (b, q, c) = dims3(pred.logits, layer, "logits", &expected)?;
        let shape_err = |field, got: &Tensor, expected: String| LossError::PredictionShape {
            layer: layer.into(),
            field,
            got: got.dims().to_vec(),
            expected,
        };
        if b != batch || q == 0 {
            return Err(shape_err(
                "logits",
                pred.logits,
                format!("{expected} ({batch} targets)"),
            ));
        }
        if c != columns {
            return Err(LossError::LogitColumns {
                layer: layer.into(),
                shape: pred.logits.dims().to_vec(),
                got: c,
                expected: columns,
                num_classes: self.num_classes,
                class_loss: self.cfg.class_loss.name(),
            });
        }
        if pred.boxes.dims() != [b, q, 4] {
            return Err(shape_err("boxes", pred.boxes, format!("[{b}, {q}, 4]")));
        }
        if let Some(g) = pred.blocked_by_logits {
            if g.dims() != [b, q, q] {
                return Err(shape_err(
                    "blocked_by_logits",
                    g,
                    format!("[{b}, {q}, {q}]"),
                ));
            }
        }
        Ok(())
    }
}

fn scalar(t: &Tensor) -> Result<f32> {
    Ok(t.to_dtype(DType::F32)?.to_scalar::<f32>()?)
}

fn argmax(row: &[f32]) -> usize {
    row.iter()
        .enumerate()
        .fold((0, f32::NEG_INFINITY), |best, (i, &v)| {
            if v > best.1 {
                (i, v)
            } else {
                best
            }
        })
        .0
}

/// `100 − top-1 accuracy (%)` of the matched queries (DETR `class_error`; 100 when none).
/// The argmax runs over every column: under the focal loss these are the real classes, as
/// in Deformable DETR's `accuracy(src_logits[idx], target_classes_o)`.
fn class_error(
    pred: &HostPredictions,
    indices: &[Vec<(usize, usize)>],
    host: &[HostTarget],
) -> f32 {
    let (mut correct, mut total) = (0usize, 0usize);
    for (image, pairs) in indices.iter().enumerate() {
        for &(query, target) in pairs {
            let start = (image * pred.queries + query) * pred.classes;
            let row = &pred.logits[start..start + pred.classes];
            correct += usize::from(argmax(row) == host[image].labels[target] as usize);
            total += 1;
        }
    }
    if total == 0 {
        100.0
    } else {
        100.0 - 100.0 * correct as f32 / total as f32
    }
}

/// Mean over images of `|#queries predicting an object − P|` (DETR `cardinality_error`).
///
/// A query predicts an object when its argmax is not the no-object column (softmax), or when
/// its highest sigmoid score is above 0.5, i.e. its highest logit above 0 (focal). Deformable
/// DETR keeps DETR's formula for its sigmoid head, so it counts the queries whose argmax is
/// not the **last real class**, which is not a cardinality; the value is only logged, so the
/// meaningful count is used instead.
fn cardinality_error(pred: &HostPredictions, host: &[HostTarget], class_loss: ClassLoss) -> f32 {
    let predicts_object = |row: &[f32]| match class_loss {
        ClassLoss::SoftmaxCrossEntropy => argmax(row) != pred.classes - 1,
        ClassLoss::SigmoidFocal { .. } => row.iter().any(|&x| x > 0.0),
    };
    let sum: f32 = (0..pred.batch)
        .map(|image| {
            let count = (0..pred.queries)
                .filter(|&q| {
                    let start = (image * pred.queries + q) * pred.classes;
                    predicts_object(&pred.logits[start..start + pred.classes])
                })
                .count();
            (count as f32 - host[image].labels.len() as f32).abs()
        })
        .sum();
    sum / pred.batch.max(1) as f32
}
