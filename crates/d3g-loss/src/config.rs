//! Matcher costs and loss weights, with the paper's presets and validation.
//!
//! Mirrors the loss flags of facebookresearch/detr `main.py` (`set_cost_class`,
//! `set_cost_bbox`, `set_cost_giou`, `eos_coef`, `*_loss_coef`) and of paolotron/D3G
//! `utils/configs.py` (`GIOU_WEIGHT`, `L1_WEIGHT`, `NO_OBJECT_WEIGHT`, `GRAPH_WEIGHT`), and
//! the class loss of fundamentalvision/Deformable-DETR (`focal_alpha`, the sigmoid focal loss
//! and its matching cost). There is no `Default`: pick a preset or write every field.

use serde::{Deserialize, Serialize};

use crate::error::{LossError, Result};

/// Weights of the three terms of the Hungarian matching cost
/// (`models/matcher.py::HungarianMatcher.__init__`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MatcherConfig {
    /// Weight of the class cost: `−p(target class)` under the softmax cross-entropy, the
    /// focal cost of [`ClassLoss::SigmoidFocal`] under the focal loss.
    pub cost_class: f32,
    /// Weight of the L1 distance between normalized `cx, cy, w, h` boxes.
    pub cost_bbox: f32,
    /// Weight of `−GIoU`.
    pub cost_giou: f32,
}

impl MatcherConfig {
    /// DETR's and D3G's costs: class 1, L1 5, GIoU 2.
    pub fn detr() -> Self {
        Self {
            cost_class: 1.0,
            cost_bbox: 5.0,
            cost_giou: 2.0,
        }
    }

    /// Checks that every cost is finite and non-negative and not all are zero
    /// (DETR asserts "all costs cant be 0").
    pub fn validate(&self) -> Result<()> {
        check_weight("matcher.cost_class", self.cost_class)?;
        check_weight("matcher.cost_bbox", self.cost_bbox)?;
        check_weight("matcher.cost_giou", self.cost_giou)?;
        if self.cost_class == 0.0 && self.cost_bbox == 0.0 && self.cost_giou == 0.0 {
            return Err(LossError::Config {
                field: "matcher",
                value: 0.0,
                reason: "all matching costs are zero",
            });
        }
        Ok(())
    }
}

/// Which encoder tokens' two-stage proposals the encoder terms (`loss_*_enc`) supervise.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EncoderTokens {
    /// The `num_queries` proposals selected as decoder queries (DINO's `interm_outputs`).
    /// The other tokens get no supervision, so which tokens score high is learned only
    /// from the ones already chosen: on a 16 × 16 grid the queries cover one token in
    /// thirteen and the selection does not learn within the CPU budget
    /// (docs/experiments/2026-12-24-token-grid.md).
    #[default]
    Selected,
    /// Every encoder token's proposal (Deformable DETR's two-stage loss). Every token that
    /// no target is matched to is pushed to no-object, so the top-k selection is trained
    /// directly.
    All,
}

/// The encoder terms' supervision: which tokens, and how many copies of each target they
/// are matched against.
///
/// TOML: `[loss.encoder]` with `tokens = "selected"` (the default) or `"all"`, and
/// `repeats`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EncoderLoss {
    /// Which tokens' proposals are matched.
    #[serde(default)]
    pub tokens: EncoderTokens,
    /// Copies of each target in the matching: 1 is one-to-one; more (with
    /// [`EncoderTokens::All`] only) a one-to-many assignment that gives each object
    /// `repeats` positive tokens (the reference script's `O2M`).
    #[serde(default = "one_copy")]
    pub repeats: usize,
}

impl Default for EncoderLoss {
    fn default() -> Self {
        Self::SELECTED
    }
}

impl EncoderLoss {
    /// The largest `repeats` accepted.
    pub const MAX_REPEATS: usize = 16;

    /// The selected proposals, one-to-one (the reference two-stage loss).
    pub const SELECTED: Self = Self {
        tokens: EncoderTokens::Selected,
        repeats: 1,
    };

    /// Every token's proposal against `repeats` copies of each target.
    pub fn all(repeats: usize) -> Self {
        Self {
            tokens: EncoderTokens::All,
            repeats,
        }
    }

    /// Checks `repeats` (1 to [`EncoderLoss::MAX_REPEATS`], and 1 for the selected
    /// proposals, which are fewer than the queries).
    pub fn validate(&self) -> Result<()> {
        let r = self.repeats;
        if r == 0 || r > Self::MAX_REPEATS {
            return Err(LossError::Config {
                field: "encoder.repeats",
                value: r as f32,
                reason: "must be between 1 and 16",
            });
        }
        if r > 1 && self.tokens == EncoderTokens::Selected {
            return Err(LossError::Config {
                field: "encoder.repeats",
                value: r as f32,
                reason: "above 1 needs encoder.tokens = \"all\"",
            });
        }
        Ok(())
    }
}

/// The classification loss of the detector head, and with it the class term of the matching
/// cost and the width of the class logits.
///
/// TOML: `class_loss = "softmax_cross_entropy"` (the default when the field is absent) or
/// `class_loss = { sigmoid_focal = { alpha = 0.25, gamma = 2.0 } }`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", deny_unknown_fields)]
pub enum ClassLoss {
    /// DETR: softmax cross-entropy over `num_classes + 1` logits, the last being no-object
    /// (weighted by `eos_coef`); matching cost `−softmax(logits)[label]`.
    #[default]
    SoftmaxCrossEntropy,
    /// Deformable DETR: a sigmoid focal loss over `num_classes` logits (no no-object
    /// column; an unmatched query's targets are all 0), summed over images, queries and
    /// classes and divided by the number of target boxes. Matching cost, on
    /// `p = σ(logit of the target class)`:
    /// `α(1 − p)^γ·(−log(p + 1e-8)) − (1 − α)p^γ·(−log(1 − p + 1e-8))`.
    SigmoidFocal {
        /// Weight of the positive terms, `1 − α` of the negative ones (in `[0, 1]`).
        alpha: f32,
        /// Focusing exponent of `(1 − p_t)` (finite, `≥ 0`; 0 is plain BCE).
        gamma: f32,
    },
}

impl ClassLoss {
    /// Deformable DETR's focal loss and cost: `α = 0.25`, `γ = 2` (`focal_alpha` default;
    /// the reference matcher hard-codes the same two values).
    pub const DEFORMABLE_DETR: Self = Self::SigmoidFocal {
        alpha: 0.25,
        gamma: 2.0,
    };

    /// The number of class logits per query for `num_classes` real classes:
    /// `num_classes + 1` (no-object) for the softmax, `num_classes` for the sigmoid.
    pub fn logit_columns(&self, num_classes: usize) -> usize {
        match self {
            Self::SoftmaxCrossEntropy => num_classes + 1,
            Self::SigmoidFocal { .. } => num_classes,
        }
    }

    /// The number of real classes behind `columns` logits, the inverse of
    /// [`ClassLoss::logit_columns`] (0 for a softmax head of no columns).
    pub fn num_classes(&self, columns: usize) -> usize {
        match self {
            Self::SoftmaxCrossEntropy => columns.saturating_sub(1),
            Self::SigmoidFocal { .. } => columns,
        }
    }

    /// The configuration name of the variant (`softmax_cross_entropy`, `sigmoid_focal`).
    pub fn name(&self) -> &'static str {
        match self {
            Self::SoftmaxCrossEntropy => "softmax_cross_entropy",
            Self::SigmoidFocal { .. } => "sigmoid_focal",
        }
    }

    /// Checks the focal parameters: `alpha` in `[0, 1]`, `gamma` finite and `≥ 0`.
    pub fn validate(&self) -> Result<()> {
        if let Self::SigmoidFocal { alpha, gamma } = *self {
            if !(0.0..=1.0).contains(&alpha) {
                return Err(LossError::Config {
                    field: "class_loss.alpha",
                    value: alpha,
                    reason: "must be between 0 and 1",
                });
            }
            check_weight("class_loss.gamma", gamma)?;
        }
        Ok(())
    }
}

/// The matcher plus the weight of every loss term.
///
/// `total = Σ_layers (weight_ce·ce + weight_bbox·l1 + weight_giou·giou)
///        + weight_relation · Σ_layers graph`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LossConfig {
    /// Matching costs.
    pub matcher: MatcherConfig,
    /// Relative cross-entropy weight of the no-object class (DETR `eos_coef`). Unused with
    /// [`ClassLoss::SigmoidFocal`], which has no no-object class.
    pub eos_coef: f32,
    /// Weight of `loss_ce` (DETR `weight_dict["loss_ce"]`), the class term of either
    /// [`ClassLoss`].
    pub weight_ce: f32,
    /// Weight of `loss_bbox` (D3G `L1_WEIGHT`).
    pub weight_bbox: f32,
    /// Weight of `loss_giou` (D3G `GIOU_WEIGHT`).
    pub weight_giou: f32,
    /// Weight of the relation loss (D3G `GRAPH_WEIGHT`).
    pub weight_relation: f32,
    /// Weight of the edge (`G[j][k] = 1`) terms in the relation BCE (BCE-with-logits'
    /// `pos_weight`; 1 in the reference). Edges are about one pair in eight, so the
    /// reference loss under-predicts them at the protocol's fixed threshold of 0.5.
    #[serde(default = "unit_weight")]
    pub relation_pos_weight: f32,
    /// Which two-stage proposals the encoder terms supervise (ignored without them).
    #[serde(default)]
    pub encoder: EncoderLoss,
    /// The classification loss and matching cost (softmax cross-entropy when absent, so
    /// configurations written before the focal loss keep their meaning).
    #[serde(default)]
    pub class_loss: ClassLoss,
    /// The relation loss: D3G's (the default when absent) or EGTR's, which goes with
    /// EGTR's relation head.
    #[serde(default, skip_serializing_if = "RelationLoss::is_dense")]
    pub relation: RelationLoss,
}

impl LossConfig {
    /// The D3G training objective: DETR's costs and weights (1, 5, 2, `eos_coef` 0.1) and
    /// relation weight 1 (`MODEL.DETR.GRAPH_WEIGHT` default in paolotron/D3G).
    pub fn d3g() -> Self {
        Self {
            matcher: MatcherConfig::detr(),
            eos_coef: 0.1,
            weight_ce: 1.0,
            weight_bbox: 5.0,
            weight_giou: 2.0,
            weight_relation: 1.0,
            relation_pos_weight: 1.0,
            encoder: EncoderLoss::SELECTED,
            class_loss: ClassLoss::SoftmaxCrossEntropy,
            relation: RelationLoss::Dense,
        }
    }

    /// D3G on Deformable DETR: [`LossConfig::d3g`]'s costs and weights (class 1, L1 5,
    /// GIoU 2, relation 1; D3G's class cost and weight, where upstream Deformable DETR uses
    /// 2 and 2) with the sigmoid focal loss [`ClassLoss::DEFORMABLE_DETR`].
    pub fn d3g_deformable() -> Self {
        Self {
            class_loss: ClassLoss::DEFORMABLE_DETR,
            ..Self::d3g()
        }
    }

    /// The EGTR baseline's objective (naver-ai/egtr `train_egtr.py` defaults): matching cost
    /// 2·focal class + 5·L1 + 2·GIoU, detection terms with the same weights on the final
    /// layer only, the relation loss at 15 and the connectivity loss at 30
    /// ([`EgtrLossConfig::OFFICIAL`]).
    pub fn egtr() -> Self {
        Self {
            matcher: MatcherConfig {
                cost_class: 2.0,
                cost_bbox: 5.0,
                cost_giou: 2.0,
            },
            weight_ce: 2.0,
            weight_relation: 15.0,
            class_loss: ClassLoss::DEFORMABLE_DETR,
            relation: RelationLoss::Egtr(EgtrLossConfig::OFFICIAL),
            ..Self::d3g()
        }
    }

    /// Detector-only pre-training: [`LossConfig::d3g`] with the relation weight at 0.
    pub fn detr() -> Self {
        Self {
            weight_relation: 0.0,
            ..Self::d3g()
        }
    }

    /// Checks every weight (finite, non-negative), the matcher and the class loss.
    pub fn validate(&self) -> Result<()> {
        self.matcher.validate()?;
        self.class_loss.validate()?;
        check_weight("eos_coef", self.eos_coef)?;
        check_weight("weight_ce", self.weight_ce)?;
        check_weight("weight_bbox", self.weight_bbox)?;
        check_weight("weight_giou", self.weight_giou)?;
        check_weight("weight_relation", self.weight_relation)?;
        check_weight("relation_pos_weight", self.relation_pos_weight)?;
        if self.relation_pos_weight == 0.0 || self.relation_pos_weight > 100.0 {
            return Err(LossError::Config {
                field: "relation_pos_weight",
                value: self.relation_pos_weight,
                reason: "must be above 0 and at most 100",
            });
        }
        if let RelationLoss::Egtr(egtr) = &self.relation {
            egtr.validate()?;
        }
        self.encoder.validate()
    }
}

fn one_copy() -> usize {
    1
}

fn unit_weight() -> f32 {
    1.0
}

fn check_weight(field: &'static str, value: f32) -> Result<()> {
    if !value.is_finite() {
        return Err(LossError::Config {
            field,
            value,
            reason: "must be finite",
        });
    }
    if value < 0.0 {
        return Err(LossError::Config {
            field,
            value,
            reason: "must not be negative",
        });
    }
    Ok(())
}

/// EGTR's relation-loss settings beyond the relation weight (`LossConfig::weight_relation`,
/// the official `rel_loss_coefficient`, 15).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EgtrLossConfig {
    /// Weight of `loss_connectivity` (`connectivity_loss_coefficient`, 30).
    pub weight_connectivity: f32,
    /// The matching probability a perfect match maps to (`smoothing`, 1e-14), in `(0, 1)`.
    pub smoothing: f64,
    /// Negatives sampled per positive among matched pairs (`rel_sample_negatives`, 80).
    pub negatives_per_positive: usize,
    /// Entries with an unmatched query sampled per positive (`rel_sample_nonmatching`, 80).
    pub nonmatching_per_positive: usize,
}

impl EgtrLossConfig {
    /// The official defaults of `train_egtr.py`: connectivity 30, smoothing 1e-14, 80 and
    /// 80 samples per positive.
    pub const OFFICIAL: Self = Self {
        weight_connectivity: 30.0,
        smoothing: 1e-14,
        negatives_per_positive: 80,
        nonmatching_per_positive: 80,
    };

    /// Checks the weight (finite, non-negative), the smoothing (strictly between 0 and 1)
    /// and the sample counts (at most 10⁶ per positive).
    pub fn validate(&self) -> Result<()> {
        let w = self.weight_connectivity;
        if !w.is_finite() || w < 0.0 {
            return Err(LossError::Config {
                field: "relation.egtr.weight_connectivity",
                value: w,
                reason: "must be finite and non-negative",
            });
        }
        if !(self.smoothing > 0.0 && self.smoothing < 1.0) {
            return Err(LossError::Config {
                field: "relation.egtr.smoothing",
                value: self.smoothing as f32,
                reason: "must lie strictly between 0 and 1",
            });
        }
        for (field, n) in [
            (
                "relation.egtr.negatives_per_positive",
                self.negatives_per_positive,
            ),
            (
                "relation.egtr.nonmatching_per_positive",
                self.nonmatching_per_positive,
            ),
        ] {
            if n > 1_000_000 {
                return Err(LossError::Config {
                    field,
                    value: n as f32,
                    reason: "must be at most 1000000",
                });
            }
        }
        Ok(())
    }
}

/// The relation loss a model trains with.
///
/// TOML: `relation = "dense"` (the default when absent) or
/// `[loss.relation.egtr]` with [`EgtrLossConfig`]'s fields.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RelationLoss {
    /// D3G's: BCE of the matched objects' `P × P` graph on every decoder layer
    /// (`loss_graph`).
    #[default]
    Dense,
    /// EGTR's, on the final layer ([`crate::SetCriterion::egtr_loss`]).
    Egtr(EgtrLossConfig),
}

impl RelationLoss {
    /// Whether this is D3G's loss (the default, left out of a written configuration).
    pub fn is_dense(&self) -> bool {
        matches!(self, Self::Dense)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_validate_and_bad_values_are_named() {
        LossConfig::d3g().validate().unwrap();
        LossConfig::detr().validate().unwrap();
        let zero = MatcherConfig {
            cost_class: 0.0,
            cost_bbox: 0.0,
            cost_giou: 0.0,
        };
        let err = zero.validate().unwrap_err().to_string();
        assert!(err.contains("all matching costs are zero"), "{err}");
        let bad = LossConfig {
            eos_coef: f32::NAN,
            ..LossConfig::d3g()
        };
        let err = bad.validate().unwrap_err().to_string();
        assert!(err.contains("eos_coef") && err.contains("finite"), "{err}");
        let neg = LossConfig {
            weight_giou: -1.0,
            ..LossConfig::d3g()
        };
        assert!(neg
            .validate()
            .unwrap_err()
            .to_string()
            .contains("weight_giou"));
    }

    #[test]
    fn config_round_trips_through_serde() {
        let cfg = LossConfig {
            weight_relation: 0.5,
            ..LossConfig::d3g()
        };
        let text = serde_json::to_string(&cfg).unwrap();
        assert!(text.contains("\"cost_giou\":2.0"), "{text}");
        let back: LossConfig = serde_json::from_str(&text).unwrap();
        assert_eq!(back, cfg);
    }
}
