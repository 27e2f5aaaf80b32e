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

/// The matcher plus the weight of every loss term.
///
/// `total = Σ_layers (weight_ce·ce + weight_bbox·l1 + weight_giou·giou)
///        + weight_relation · Σ_layers graph`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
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
        check_weight("weight_relation", self.weight_relation)
    }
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
