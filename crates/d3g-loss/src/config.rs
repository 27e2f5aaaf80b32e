//! Matcher costs and loss weights, with the paper's presets and validation.
//!
//! Mirrors the loss flags of facebookresearch/detr `main.py` (`set_cost_class`,
//! `set_cost_bbox`, `set_cost_giou`, `eos_coef`, `*_loss_coef`) and of paolotron/D3G
//! `utils/configs.py` (`GIOU_WEIGHT`, `L1_WEIGHT`, `NO_OBJECT_WEIGHT`, `GRAPH_WEIGHT`).
//! There is no `Default`: pick a preset or write every field.

use serde::{Deserialize, Serialize};

use crate::error::{LossError, Result};

/// Weights of the three terms of the Hungarian matching cost
/// (`models/matcher.py::HungarianMatcher.__init__`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MatcherConfig {
    /// Weight of `−p(target class)`.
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

/// The matcher plus the weight of every loss term.
///
/// `total = Σ_layers (weight_ce·ce + weight_bbox·l1 + weight_giou·giou)
///        + weight_relation · Σ_layers graph`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LossConfig {
    /// Matching costs.
    pub matcher: MatcherConfig,
    /// Relative cross-entropy weight of the no-object class (DETR `eos_coef`).
    pub eos_coef: f32,
    /// Weight of `loss_ce` (DETR `weight_dict["loss_ce"]`).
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
        }
    }

    /// Detector-only pre-training: [`LossConfig::d3g`] with the relation weight at 0.
    pub fn detr() -> Self {
        Self {
            weight_relation: 0.0,
            ..Self::d3g()
        }
    }

    /// Checks every weight (finite, non-negative) and the matcher.
    pub fn validate(&self) -> Result<()> {
        self.matcher.validate()?;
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
