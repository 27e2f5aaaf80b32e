//! The paper's two-phase schedule: phase 1 trains the detector alone (graph head frozen,
//! relation loss off); phase 2 trains the graph head at the base LR while the detector is
//! fine-tuned at `phase2_detector_lr_mult` × LR (the backbone additionally × its own
//! multiplier, as DETR's `lr_backbone`, unless `phase2_backbone_lr_mult` sets it). Each phase
//! runs its own warmup + cosine. "Graph head" is the model's relation head, whichever it is
//! (`D3gConfig::relation_head_prefixes`): D3G's `graph_embed.*` or EGTR's parameters.

use d3g_loss::{LossConfig, SetCriterion};

use crate::config::TrainConfig;
use crate::error::Result;
use crate::optim::ParamGroups;
use crate::schedule::WarmupCosine;

/// Phase of the step with 0-based index `step`.
pub fn phase_of(cfg: &TrainConfig, step: u64) -> u8 {
    if step < cfg.phase1_steps {
        1
    } else {
        2
    }
}

/// Learning rate of parameter `name` at 0-based step `step`.
pub fn lr_of(cfg: &TrainConfig, step: u64, name: &str) -> f64 {
    let (groups, schedule, local) = if phase_of(cfg, step) == 1 {
        let mut groups = relation_groups(cfg, 0.0);
        groups.push(("backbone.".into(), cfg.backbone_lr_mult));
        let groups = ParamGroups {
            groups,
            default_mult: 1.0,
        };
        (
            groups,
            WarmupCosine {
                warmup_steps: cfg.warmup_steps,
                total_steps: cfg.phase1_steps,
                final_ratio: cfg.final_lr_ratio,
            },
            step,
        )
    } else {
        let det = cfg.phase2_detector_lr_mult;
        let mut groups = relation_groups(cfg, 1.0);
        groups.push((
            "backbone.".into(),
            cfg.phase2_backbone_lr_mult
                .unwrap_or(det * cfg.backbone_lr_mult),
        ));
        let groups = ParamGroups {
            groups,
            default_mult: det,
        };
        let len = cfg.steps - cfg.phase1_steps;
        (
            groups,
            WarmupCosine {
                warmup_steps: cfg.warmup_steps,
                total_steps: len,
                final_ratio: cfg.final_lr_ratio,
            },
            step - cfg.phase1_steps,
        )
    };
    cfg.lr * schedule.factor(local) * groups.mult(name)
}

/// The relation head's parameter prefixes, each at LR multiplier `mult`.
fn relation_groups(cfg: &TrainConfig, mult: f64) -> Vec<(String, f64)> {
    cfg.model
        .relation_head_prefixes()
        .into_iter()
        .map(|p| (p.to_string(), mult))
        .collect()
}

/// The criterion of a phase: phase 1 has the relation loss switched off.
pub fn criterion(cfg: &TrainConfig, phase: u8) -> Result<SetCriterion> {
    let loss = if phase == 1 {
        LossConfig {
            weight_relation: 0.0,
            ..cfg.loss
        }
    } else {
        cfg.loss
    };
    Ok(SetCriterion::new(cfg.model.detr.num_classes, loss)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn phases_and_learning_rates_follow_the_paper_schedule() {
        let mut cfg = TrainConfig::preset("tiny").unwrap();
        cfg.steps = 20;
        cfg.phase1_steps = 10;
        cfg.warmup_steps = 0;
        cfg.lr = 1e-3;
        cfg.backbone_lr_mult = 0.5;
        cfg.phase2_detector_lr_mult = 0.1;
        cfg.phase2_backbone_lr_mult = None;
        assert_eq!(phase_of(&cfg, 9), 1);
        assert_eq!(phase_of(&cfg, 10), 2);
        // Phase 1: graph head frozen, backbone at its multiplier.
        assert_eq!(lr_of(&cfg, 0, "graph_embed.proj_e1.weight"), 0.0);
        assert!((lr_of(&cfg, 0, "transformer.x") - 1e-3).abs() < 1e-12);
        assert!((lr_of(&cfg, 0, "backbone.0.body.conv1.weight") - 5e-4).abs() < 1e-12);
        // Phase 2 restarts the cosine: graph head at full LR, detector × 0.1.
        assert!((lr_of(&cfg, 10, "graph_embed.proj_e1.weight") - 1e-3).abs() < 1e-12);
        assert!((lr_of(&cfg, 10, "class_embed.weight") - 1e-4).abs() < 1e-12);
        assert!((lr_of(&cfg, 10, "backbone.0.body.conv1.weight") - 5e-5).abs() < 1e-12);
        assert!(lr_of(&cfg, 19, "graph_embed.x") < lr_of(&cfg, 15, "graph_embed.x"));
        // The reference's phase 2: detector at the base LR, backbone at 0.1.
        cfg.phase2_detector_lr_mult = 1.0;
        cfg.phase2_backbone_lr_mult = Some(0.1);
        assert!((lr_of(&cfg, 10, "class_embed.weight") - 1e-3).abs() < 1e-12);
        assert!((lr_of(&cfg, 10, "backbone.0.body.conv1.weight") - 1e-4).abs() < 1e-12);
        assert!((lr_of(&cfg, 0, "backbone.0.body.conv1.weight") - 5e-4).abs() < 1e-12);
    }

    #[test]
    fn egtr_parameters_are_the_relation_head_of_the_schedule() {
        let mut cfg = TrainConfig::preset("egtr_r50").unwrap();
        cfg.steps = 20;
        cfg.phase1_steps = 10;
        cfg.warmup_steps = 0;
        // Phase 1: EGTR's head frozen; phase 2: the head at the base LR, the detector at
        // EGTR's 1/100 of it and the backbone at 1/1000.
        for name in [
            "rel_predictor_gate.weight",
            "proj_q.3.bias",
            "connectivity_layer.layers.0.weight",
        ] {
            assert_eq!(lr_of(&cfg, 0, name), 0.0, "{name}");
            assert!((lr_of(&cfg, 10, name) - 2e-4).abs() < 1e-12, "{name}");
        }
        assert!(
            (lr_of(
                &cfg,
                10,
                "transformer.decoder.layers.0.self_attn.in_proj_weight"
            ) - 2e-6)
                .abs()
                < 1e-15
        );
        assert!((lr_of(&cfg, 10, "backbone.0.body.conv1.weight") - 2e-7).abs() < 1e-16);
        assert!((lr_of(&cfg, 0, "transformer.x") - 2e-4).abs() < 1e-12);
    }
}
