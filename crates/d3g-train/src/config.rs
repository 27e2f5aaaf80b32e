//! The training configuration: a preset, TOML overrides and command-line flags, merged
//! into one validated [`TrainConfig`] that is saved as the run's `config.json`.
//!
//! Merge order (later wins): the preset's defaults, the `--config` TOML (any subset of the
//! fields, nested tables included: `[model.detr] num_queries = 30`), the flags.
//!
//! Every configuration struct refuses fields it does not have (`deny_unknown_fields`), so
//! a misspelt key is an error naming the key, its table and the nearest known key
//! (`num_querys` in `[model.detr]`: did you mean `num_queries`?), never a silent default.

use std::path::{Path, PathBuf};

use d3g_loss::LossConfig;
use d3g_model::config::D3gConfig;
use d3g_model::graph_head::PairFeatures;
use serde::{Deserialize, Serialize};

use crate::error::{Result, TrainError};
use crate::limits;
use crate::precision::ComputeDtype;

/// Returns a [`TrainError::Config`] with a formatted message.
macro_rules! invalid {
    ($($arg:tt)*) => {
        return Err(TrainError::Config(format!($($arg)*)))
    };
}

/// The preset of `d3g train` without `--preset`: the CPU model on RGB-D input, depth in the
/// graph head's pair features too (it measured better than RGB alone on detection and on
/// relations; docs/experiments/2026-12-17-default-runs-and-pair-geometry.md).
pub const DEFAULT_PRESET: &str = "cpu_small_rgbd";

/// Parameters of the synthetic data generated when no manifest is given.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SynthParams {
    /// Number of scenes.
    pub scenes: u32,
    /// Views per scene.
    pub views: u32,
    /// Image side in pixels.
    pub size: u32,
    /// Generator seed.
    pub seed: u64,
}

/// Everything that defines a training run.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    /// Name of the model preset the defaults came from (`cpu_small`, `tiny`, `detr_r50`).
    pub preset: String,
    /// The network.
    pub model: D3gConfig,
    /// Loss weights and matching costs (phase 2; phase 1 uses the same with relation 0).
    pub loss: LossConfig,
    /// Manifest to train on; `None` = the synthetic cache (generated when absent).
    pub data: Option<PathBuf>,
    /// Synthetic data parameters (used when `data` is `None`).
    pub synth: SynthParams,
    /// Total optimizer steps (both phases).
    pub steps: u64,
    /// Steps of phase 1 (detector alone); the rest is phase 2 (graph head + fine-tuning).
    pub phase1_steps: u64,
    /// Images per step.
    pub batch_size: usize,
    /// Base learning rate.
    pub lr: f64,
    /// Backbone LR multiplier in phase 1 (1 for a randomly initialised backbone, 0.1 for a
    /// pretrained one as in DETR).
    pub backbone_lr_mult: f64,
    /// Detector LR multiplier in phase 2 (fine-tuning; the graph head gets the full LR).
    pub phase2_detector_lr_mult: f64,
    /// Backbone LR multiplier in phase 2, relative to the base LR (`None`:
    /// `phase2_detector_lr_mult × backbone_lr_mult`). The reference D3G code trains phase 2
    /// with the detector at the base LR and the backbone at 0.1: `phase2_detector_lr_mult =
    /// 1`, `phase2_backbone_lr_mult = 0.1`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub phase2_backbone_lr_mult: Option<f64>,
    /// Linear warmup steps at the start of each phase.
    pub warmup_steps: u64,
    /// LR multiplier at the end of each phase's cosine.
    pub final_lr_ratio: f64,
    /// AdamW decoupled weight decay.
    pub weight_decay: f64,
    /// Gradient clipping by global norm (0 = off).
    pub clip_max_norm: f64,
    /// The d3g-data training augmentations.
    pub augment: bool,
    /// Validate every this many steps (0 = only at the end).
    pub eval_every: u64,
    /// Images of the validation split used per periodic validation (`None` = all).
    pub val_limit: Option<usize>,
    /// Batch size of evaluation.
    pub eval_batch_size: usize,
    /// Save a resumable checkpoint every this many steps (and always at the end).
    pub checkpoint_every: u64,
    /// Resumable checkpoints kept.
    pub keep_checkpoints: usize,
    /// Seed of the weights, the data order and the augmentations.
    pub seed: u64,
    /// Worker threads of the matrix kernels (`None` = leave the environment's setting).
    pub threads: Option<usize>,
    /// Data-parallel replicas per step: the batch is split into this many shares computed
    /// side by side, each on its own share of the kernel threads (`train::replicas`).
    /// Results depend on it (batch-norm statistics and loss normalisation are per share).
    #[serde(default = "one_worker")]
    pub workers: usize,
    /// Weights to start from (`None`: the seeded fresh initialisation): our checkpoints or a
    /// converted COCO DETR, loaded with `LoadOptions::detector_from_coco` (strict on the
    /// detector; `graph_embed.*` may be absent; `class_embed.*` re-initialised when the
    /// class count differs).
    #[serde(default)]
    pub init_weights: Option<PathBuf>,
    /// The dtype of the forward and backward passes (`precision`): f32 (default), bf16
    /// (GPUs) or f16 with dynamic loss scaling; weights and optimizer state stay f32.
    #[serde(default)]
    pub dtype: ComputeDtype,
}

impl TrainConfig {
    /// Defaults for a preset name.
    pub fn preset(name: &str) -> Result<Self> {
        let base = Self {
            preset: name.to_string(),
            model: D3gConfig::cpu_small(),
            loss: LossConfig::d3g(),
            data: None,
            synth: SynthParams {
                scenes: 5000,
                views: 1,
                size: 128,
                seed: 1,
            },
            // Sized to the 15-minute budget on 2 cores (docs/benchmarks.md, "Default run"):
            // with two replicas 0.047 s per phase-1 step and 0.079 s per phase-2 step on a
            // Zen 5 EPYC (AVX-512), 3 min 50 s in all; the previous default, which steps as
            // fast there, took 13 min 53 s on a Zen 3 EPYC (AVX2).
            steps: 4200,
            phase1_steps: 3600,
            batch_size: 8,
            lr: 5e-4,
            backbone_lr_mult: 1.0,
            // Phase 2 as the reference D3G code trains it: the detector at the base LR, the
            // backbone at 0.1. Against the detector at 0.1 throughout (same seed, default
            // run): relation edge AUC 0.718 vs 0.695, direction 0.621 vs 0.596, detection
            // within run-to-run spread
            // (docs/experiments/2026-12-17-default-runs-and-pair-geometry.md).
            phase2_detector_lr_mult: 1.0,
            phase2_backbone_lr_mult: Some(0.1),
            warmup_steps: 50,
            final_lr_ratio: 0.05,
            weight_decay: 1e-4,
            clip_max_norm: 0.1,
            augment: true,
            eval_every: 600,
            val_limit: Some(100),
            eval_batch_size: 16,
            checkpoint_every: 100,
            keep_checkpoints: 2,
            seed: 42,
            threads: None,
            workers: 2,
            init_weights: None,
            dtype: ComputeDtype::F32,
        };
        if let Some(rgb) = name.strip_suffix("_rgbd") {
            // The RGB preset with depth as a fourth input plane (the loader then reads it).
            if rgb.ends_with("_rgbd") {
                invalid!("unknown preset {name:?}");
            }
            let cfg = Self::preset(rgb)?;
            let model = match rgb {
                // The paper's model keeps the paper's head; the CPU presets read depth in
                // the graph head's pair features as well.
                "detr_r50" => D3gConfig::detr_r50_rgbd(),
                "deformable_r50" => D3gConfig::deformable_r50().with_input_channels(4),
                "cpu_small" => D3gConfig::cpu_small_rgbd(),
                "cpu_small_deformable" => D3gConfig::cpu_small_deformable_rgbd(),
                // EGTR's head has no pair features: depth reaches it through the detector.
                "egtr_r50" | "cpu_small_egtr" | "tiny_egtr" => cfg.model.with_input_channels(4),
                _ => {
                    let mut model = cfg.model.with_input_channels(4);
                    model.graph.pair_features = PairFeatures::BoxesDepth;
                    model
                }
            };
            return Ok(Self {
                preset: name.to_string(),
                model,
                ..cfg
            });
        }
        Ok(match name {
            // Every encoder token's proposal supervised against two copies of each target:
            // it trains the query selection itself (docs/experiments/2026-12-24-token-grid.md).
            // Relation positives weighted 2: at the protocol's 0.5 the edge recall on
            // matched pairs rises from 64 % to 80 % at an unchanged AP_rel (validation,
            // docs/experiments/2026-12-24-relation-operating-point.md); a missed "lies on"
            // makes a robot pick a blocked object, an extra one costs a pick.
            "cpu_small" => Self {
                loss: LossConfig {
                    encoder: d3g_loss::EncoderLoss::all(2),
                    relation_pos_weight: 2.0,
                    ..base.loss
                },
                ..base
            },
            // The default's schedule, data and relation weighting on the small Deformable
            // detector: learned queries, so no encoder terms.
            "cpu_small_deformable" => Self {
                model: D3gConfig::cpu_small_deformable(),
                loss: LossConfig {
                    relation_pos_weight: 2.0,
                    ..base.loss
                },
                ..base
            },
            // The EGTR baseline on the small CPU Deformable detector: the default schedule
            // and data, EGTR's objective with the class loss of the detector's softmax head
            // (cross-entropy with no-object where EGTR has the focal loss). Phase 1 trains
            // the detector with auxiliary losses, as EGTR's detector pre-training; phase 2
            // EGTR's objective, final layer only. The relation head keeps the default's
            // phase-2 rates (full LR, detector at 1×, backbone 0.1×) so that the run
            // compares with cpu_small_deformable's.
            "cpu_small_egtr" => Self {
                model: D3gConfig::cpu_small_egtr(),
                loss: LossConfig {
                    class_loss: d3g_loss::ClassLoss::SoftmaxCrossEntropy,
                    ..LossConfig::egtr()
                },
                ..base
            },
            "tiny_egtr" => Self {
                preset: name.to_string(),
                model: D3gConfig::tiny_egtr(),
                loss: LossConfig {
                    class_loss: d3g_loss::ClassLoss::SoftmaxCrossEntropy,
                    ..LossConfig::egtr()
                },
                ..Self::preset("tiny")?
            },
            // EGTR (naver-ai/egtr `train_egtr.py`) on D3GD, with D3G-Deformable's detector
            // and data pipeline. *Unverified* (the D3G paper does not give EGTR's
            // schedule): phase 1 is the detector pre-training (D3G-Deformable's 20,000
            // steps, LR 2e-4, backbone 0.1×, auxiliary losses on); phase 2 is EGTR's
            // training, 10,000 steps with the relation head at 2e-4, the detector at 2e-6
            // and the backbone at 2e-7 (EGTR's three rates; its 2e-7 for
            // `reference_points` and `sampling_offsets` is not reproduced, they train at the
            // detector's rate), gradient clipping 0.1 and weight decay 1e-4 as EGTR, one
            // cosine to 0.1× where EGTR runs ≤ 50 epochs with early stopping and 25 more at
            // 0.1×. Batch 8 per step on one device (EGTR: 64). To start from a trained
            // detector, as EGTR does, set `init_weights` to its checkpoint and
            // `phase1_steps = 0` (EGTR's parameters may be missing from it).
            "egtr_r50" => Self {
                model: D3gConfig::egtr_r50(),
                loss: LossConfig::egtr(),
                steps: 30_000,
                phase1_steps: 20_000,
                batch_size: 8,
                lr: 2e-4,
                backbone_lr_mult: 0.1,
                phase2_detector_lr_mult: 0.01,
                phase2_backbone_lr_mult: Some(0.001),
                warmup_steps: 0,
                final_lr_ratio: 0.1,
                eval_every: 2000,
                val_limit: None,
                eval_batch_size: 4,
                checkpoint_every: 1000,
                ..base
            },
            "tiny_deformable" => Self {
                preset: name.to_string(),
                model: D3gConfig::tiny_deformable(),
                ..Self::preset("tiny")?
            },
            "tiny" => Self {
                model: D3gConfig::tiny(),
                synth: SynthParams {
                    scenes: 24,
                    views: 2,
                    size: 64,
                    seed: 1,
                },
                steps: 40,
                phase1_steps: 20,
                batch_size: 4,
                warmup_steps: 5,
                eval_every: 20,
                val_limit: Some(16),
                eval_batch_size: 8,
                checkpoint_every: 20,
                ..base
            },
            // D3G-Deformable as `configs/def_detr_graphdense.yaml` trains it: AdamW 5e-4 with
            // the backbone at 0.1, sigmoid focal classes, 30,000 steps. The reference's
            // batch of 32 is spread over several GPUs and clips gradients at norm 0.01;
            // here one device takes 8 images a step, with DETR's clipping at 0.1.
            "deformable_r50" => Self {
                model: D3gConfig::deformable_r50(),
                loss: LossConfig::d3g_deformable(),
                steps: 30_000,
                phase1_steps: 20_000,
                batch_size: 8,
                lr: 5e-4,
                backbone_lr_mult: 0.1,
                warmup_steps: 0,
                final_lr_ratio: 0.01,
                eval_every: 2000,
                val_limit: None,
                eval_batch_size: 4,
                checkpoint_every: 1000,
                ..base
            },
            "detr_r50" => Self {
                model: D3gConfig::detr_r50(),
                steps: 150_000,
                phase1_steps: 100_000,
                batch_size: 4,
                lr: 1e-4,
                backbone_lr_mult: 0.1,
                warmup_steps: 0,
                final_lr_ratio: 0.1,
                eval_every: 5000,
                val_limit: None,
                eval_batch_size: 4,
                checkpoint_every: 1000,
                ..base
            },
            other => invalid!(
                "unknown preset {other:?} (expected cpu_small, cpu_small_deformable, \
                 cpu_small_egtr, tiny, tiny_deformable, tiny_egtr, detr_r50, deformable_r50 or \
                 egtr_r50, each also with the suffix _rgbd for RGB-D input)"
            ),
        })
    }

    /// The preset's defaults overlaid with a TOML document (any subset of the fields).
    pub fn from_toml(preset: Option<&str>, toml_text: &str, source: &Path) -> Result<Self> {
        let user: toml::Table = toml::from_str(toml_text).map_err(|e| TrainError::Toml {
            path: source.to_path_buf(),
            source: e,
        })?;
        let name = match (preset, user.get("preset")) {
            (Some(p), _) => p.to_string(),
            (None, Some(toml::Value::String(p))) => p.clone(),
            (None, Some(other)) => {
                invalid!("{}: preset must be a string, got {other}", source.display())
            }
            (None, None) => DEFAULT_PRESET.to_string(),
        };
        let defaults = Self::preset(&name).map_err(|e| e.in_file(source, "bad preset"))?;
        let mut merged = toml::Table::try_from(&defaults)
            .map_err(|e| TrainError::Config(format!("serialising the preset {name}: {e}")))?;
        merge(&mut merged, user);
        merged.insert("preset".into(), toml::Value::String(name));
        let cfg: Self = toml::Value::Table(merged)
            .try_into()
            .map_err(|e: toml::de::Error| {
                unknown_name(&e, source).unwrap_or_else(|| {
                    TrainError::Toml {
                        path: source.to_path_buf(),
                        source: e,
                    }
                    .in_file(source, "does not describe a training configuration")
                })
            })?;
        Ok(cfg)
    }

    /// Checks the combination of settings.
    pub fn validate(&self) -> Result<()> {
        if let Err(e) = self.model.validate() {
            invalid!("model: {e}");
        }
        if let Err(e) = self.loss.validate() {
            invalid!("loss: {e}");
        }
        let sigmoid = self
            .model
            .detr
            .deformable
            .is_some_and(|d| d.sigmoid_classes);
        let focal = matches!(
            self.loss.class_loss,
            d3g_loss::ClassLoss::SigmoidFocal { .. }
        );
        if sigmoid != focal {
            invalid!(
                "loss.class_loss is {} but the model's class head has {} (model.detr.deformable.sigmoid_classes = {sigmoid}): \
                 a sigmoid head trains with sigmoid_focal, a softmax head with softmax_cross_entropy",
                self.loss.class_loss.name(),
                if sigmoid { "sigmoid logits, no \"no object\" column" } else { "softmax logits with a \"no object\" column" }
            );
        }
        let egtr_head = !self.model.relation_head.is_dense();
        let egtr_loss = !self.loss.relation.is_dense();
        if egtr_head != egtr_loss {
            invalid!(
                "model.relation_head is {} but loss.relation is {}: EGTR's head trains with EGTR's \
                 loss (loss.relation.egtr), D3G's dense head with D3G's (relation = \"dense\")",
                if egtr_head { "egtr" } else { "dense" },
                if egtr_loss { "egtr" } else { "dense" }
            );
        }
        if self.steps == 0 {
            invalid!("steps must be at least 1");
        }
        if self.phase1_steps > self.steps {
            invalid!(
                "phase1_steps ({}) exceeds steps ({})",
                self.phase1_steps,
                self.steps
            );
        }
        if self.batch_size == 0 || self.eval_batch_size == 0 {
            invalid!("batch_size and eval_batch_size must be at least 1");
        }
        for (name, n) in [
            ("batch_size", self.batch_size),
            ("eval_batch_size", self.eval_batch_size),
        ] {
            if let Err(problem) = limits::check_batch_size(n) {
                invalid!("{name}: {problem}");
            }
        }
        let side = self.model.detr.image_size as u64;
        let per_image = (self.model.input_channels() as u64).saturating_mul(side * side);
        let values = per_image.saturating_mul(self.batch_size.max(self.eval_batch_size) as u64);
        if values > limits::MAX_BATCH_VALUES {
            invalid!(
                "a batch of {} images of {} × {side}² input values is {values} values, more \
                 than the limit of {} (MAX_BATCH_VALUES)",
                self.batch_size.max(self.eval_batch_size),
                self.model.input_channels(),
                limits::MAX_BATCH_VALUES
            );
        }
        for (name, v) in [
            ("lr", self.lr),
            ("backbone_lr_mult", self.backbone_lr_mult),
            ("phase2_detector_lr_mult", self.phase2_detector_lr_mult),
            (
                "phase2_backbone_lr_mult",
                self.phase2_backbone_lr_mult.unwrap_or(0.0),
            ),
            ("final_lr_ratio", self.final_lr_ratio),
            ("weight_decay", self.weight_decay),
            ("clip_max_norm", self.clip_max_norm),
        ] {
            if !v.is_finite() || v < 0.0 {
                invalid!("{name} must be finite and non-negative, got {v}");
            }
        }
        if self.lr == 0.0 {
            invalid!("lr must be positive");
        }
        if self.workers == 0 {
            invalid!("workers must be at least 1");
        }
        if self.workers > limits::MAX_WORKERS {
            invalid!(
                "workers {} exceeds the limit of {} replicas (MAX_WORKERS)",
                self.workers,
                limits::MAX_WORKERS
            );
        }
        if let Some(threads) = self.threads {
            if let Err(problem) = limits::check_threads(threads) {
                invalid!("{problem}");
            }
        }
        Ok(())
    }
}

/// The [`TrainError::UnknownName`] of a deserialization error that is serde's "unknown
/// field" or "unknown variant", with the table it stands in (the key path toml's error
/// carries) and the nearest of the names serde expected there; `None` for other errors.
fn unknown_name(e: &toml::de::Error, source: &Path) -> Option<TrainError> {
    let message = e.message();
    let (what, rest) = if let Some(rest) = message.strip_prefix("unknown field `") {
        ("key", rest)
    } else if let Some(rest) = message.strip_prefix("unknown variant `") {
        ("value", rest)
    } else {
        return None;
    };
    let (name, expected) = rest.split_once("`, ")?;
    // serde lists the names in backquotes: "expected `a`", "`a` or `b`", "one of `a`, `b`".
    let known: Vec<&str> = expected.split('`').skip(1).step_by(2).collect();
    // toml appends the key path of the value being read: "in `model.detr`".
    let text = e.to_string();
    let keys = text
        .lines()
        .filter_map(|l| l.strip_prefix("in `")?.strip_suffix('`'))
        .next_back()
        .unwrap_or("");
    let place = match (what, keys) {
        ("key", "") => "at the top level".to_string(),
        ("key", table) => format!("in table [{table}]"),
        (_, key) => format!("for key {key}"),
    };
    let nearest = known
        .iter()
        .min_by_key(|k| strsim::levenshtein(name, k))
        .map_or_else(String::new, |k| k.to_string());
    let expected = match known.is_empty() {
        true => "nothing".to_string(),
        false => known
            .iter()
            .map(|k| format!("`{k}`"))
            .collect::<Vec<_>>()
            .join(", "),
    };
    Some(TrainError::UnknownName {
        path: source.to_path_buf(),
        what,
        name: name.to_string(),
        place,
        hint: format!("did you mean `{nearest}`? (expected one of {expected})"),
    })
}

/// A `config.json` without `workers` computes each step in one share.
fn one_worker() -> usize {
    1
}

/// Recursive table merge: `over`'s values replace `base`'s, tables merge key by key.
fn merge(base: &mut toml::Table, over: toml::Table) {
    for (key, value) in over {
        match (base.get_mut(&key), value) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) => merge(b, o),
            (_, v) => {
                base.insert(key, v);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_validate() {
        for name in [
            "cpu_small",
            "tiny",
            "detr_r50",
            "cpu_small_deformable",
            "cpu_small_deformable_rgbd",
            "tiny_deformable",
            "tiny_deformable_rgbd",
            "deformable_r50",
            "deformable_r50_rgbd",
            "egtr_r50",
            "egtr_r50_rgbd",
            "cpu_small_egtr",
            "cpu_small_egtr_rgbd",
            "tiny_egtr",
        ] {
            let cfg = TrainConfig::preset(name).unwrap();
            cfg.validate().unwrap();
            assert_eq!(cfg.preset, name);
        }
        let deformable = TrainConfig::preset("cpu_small_deformable_rgbd").unwrap();
        assert_eq!(
            deformable.model.graph.pair_features,
            PairFeatures::BoxesDepth
        );
        assert!(deformable.model.detr.deformable.is_some());
        // The paper's D3G-Deformable keeps the paper's head, and trains its sigmoid
        // classes with the focal loss; a mismatch of head and loss is refused.
        let paper = TrainConfig::preset("deformable_r50_rgbd").unwrap();
        assert_eq!(paper.model.graph, D3gConfig::deformable_r50().graph);
        assert_eq!(paper.loss.class_loss, d3g_loss::ClassLoss::DEFORMABLE_DETR);
        let mut wrong = paper.clone();
        wrong.loss.class_loss = d3g_loss::ClassLoss::SoftmaxCrossEntropy;
        let err = wrong.validate().unwrap_err().to_string();
        assert!(
            err.contains("sigmoid_focal") && err.contains("sigmoid_classes"),
            "{err}"
        );
        // EGTR: its head with its loss, on the paper's and the CPU Deformable detectors;
        // a head without its loss is refused.
        let egtr = TrainConfig::preset("egtr_r50_rgbd").unwrap();
        assert_eq!(egtr.model.input_channels(), 4);
        assert_eq!(egtr.model.detr.num_queries, 100);
        assert_eq!(egtr.loss, d3g_loss::LossConfig::egtr());
        let cpu = TrainConfig::preset("cpu_small_egtr").unwrap();
        let json = |d: &d3g_model::config::DetrConfig| serde_json::to_string(d).unwrap();
        assert_eq!(
            json(&cpu.model.detr),
            json(&D3gConfig::cpu_small_deformable().detr)
        );
        let mut wrong = cpu.clone();
        wrong.loss.relation = d3g_loss::RelationLoss::Dense;
        let err = wrong.validate().unwrap_err().to_string();
        assert!(
            err.contains("loss.relation") && err.contains("egtr"),
            "{err}"
        );
        let err = TrainConfig::preset("huge").unwrap_err().to_string();
        assert!(err.contains("huge"), "{err}");
    }

    #[test]
    fn rgbd_presets_read_depth_in_the_pair_features_except_the_papers() {
        let pairs = |name: &str| TrainConfig::preset(name).unwrap().model.graph.pair_features;
        assert_eq!(pairs("cpu_small"), PairFeatures::Boxes);
        assert_eq!(pairs("cpu_small_rgbd"), PairFeatures::BoxesDepth);
        assert_eq!(pairs("tiny"), PairFeatures::None);
        assert_eq!(pairs("tiny_rgbd"), PairFeatures::BoxesDepth);
        assert_eq!(pairs("detr_r50"), PairFeatures::None);
        assert_eq!(pairs("detr_r50_rgbd"), PairFeatures::None);
        for name in ["cpu_small_rgbd", "tiny_rgbd", "detr_r50_rgbd"] {
            let cfg = TrainConfig::preset(name).unwrap();
            assert_eq!(cfg.model.input_channels(), 4, "{name}");
            cfg.validate().unwrap();
        }
        assert_eq!(
            TrainConfig::preset("detr_r50_rgbd").unwrap().model.graph,
            D3gConfig::detr_r50().graph
        );
    }

    #[test]
    fn cpu_presets_train_every_token_and_weight_relations_the_papers_do_not() {
        use d3g_loss::EncoderLoss;
        for name in ["cpu_small", "cpu_small_rgbd"] {
            let cfg = TrainConfig::preset(name).unwrap();
            assert_eq!(cfg.loss.encoder, EncoderLoss::all(2), "{name}");
            assert_eq!(cfg.loss.relation_pos_weight, 2.0, "{name}");
            assert_eq!(cfg.model.detr.query_nms_iou, Some(0.5), "{name}");
        }
        for name in ["detr_r50", "detr_r50_rgbd", "tiny"] {
            let cfg = TrainConfig::preset(name).unwrap();
            assert_eq!(cfg.loss.encoder, EncoderLoss::SELECTED, "{name}");
            assert_eq!(cfg.loss.relation_pos_weight, 1.0, "{name}");
            assert_eq!(cfg.model.detr.query_nms_iou, None, "{name}");
        }
    }

    #[test]
    fn toml_overrides_nested_fields_only() {
        let text = "preset = \"tiny\"\nsteps = 7\n[model.detr]\nnum_queries = 6\n[loss]\nweight_relation = 2.5\n";
        let cfg = TrainConfig::from_toml(None, text, Path::new("t.toml")).unwrap();
        assert_eq!(cfg.preset, "tiny");
        assert_eq!(cfg.steps, 7);
        assert_eq!(cfg.model.detr.num_queries, 6);
        assert_eq!(cfg.model.detr.hidden_dim, D3gConfig::tiny().detr.hidden_dim);
        assert_eq!(cfg.loss.weight_relation, 2.5);
        assert_eq!(cfg.loss.weight_bbox, 5.0);
    }

    #[test]
    fn toml_sets_the_encoder_loss_and_refuses_unknown_keys() {
        use d3g_loss::{EncoderLoss, EncoderTokens};
        let text = "preset = \"tiny\"\n[loss.encoder]\ntokens = \"all\"\nrepeats = 4\n";
        let cfg = TrainConfig::from_toml(None, text, Path::new("e.toml")).unwrap();
        assert_eq!(cfg.loss.encoder, EncoderLoss::all(4));
        cfg.validate().unwrap();
        // Overriding one key keeps the other.
        let text = "preset = \"tiny\"\n[loss.encoder]\ntokens = \"all\"\n";
        let cfg = TrainConfig::from_toml(None, text, Path::new("e.toml")).unwrap();
        assert_eq!(cfg.loss.encoder.tokens, EncoderTokens::All);
        assert_eq!(cfg.loss.encoder.repeats, 1);
        let text = "[loss.encoder]\ntokens = \"all\"\nrepeat = 4\n";
        let err = TrainConfig::from_toml(None, text, Path::new("typo.toml")).unwrap_err();
        let msg = d3g_data::error::chain(&err);
        assert!(
            msg.contains("typo.toml") && msg.contains("`repeat`"),
            "{msg}"
        );
        let text = "[loss.encoder]\ntokens = \"selected\"\nrepeats = 4\n";
        let cfg = TrainConfig::from_toml(None, text, Path::new("e.toml")).unwrap();
        let err = cfg.validate().unwrap_err().to_string();
        assert!(err.contains("encoder.repeats"), "{err}");
    }

    /// The message of `from_toml(None, text)` failing, with its causes.
    fn toml_error(text: &str) -> String {
        let err = TrainConfig::from_toml(None, text, Path::new("cfg.toml")).unwrap_err();
        d3g_data::error::chain(&err)
    }

    #[test]
    fn a_misspelt_key_names_its_table_and_the_nearest_key() {
        for (text, name, place, nearest) in [
            (
                "[model.detr]\nnum_querys = 5\n",
                "num_querys",
                "in table [model.detr]",
                "num_queries",
            ),
            ("stpes = 3\n", "stpes", "at the top level", "steps"),
            (
                "[modle.detr]\nnum_queries = 5\n",
                "modle",
                "at the top level",
                "model",
            ),
            (
                "[loss.matcher]\ncost_clas = 1.0\n",
                "cost_clas",
                "in table [loss.matcher]",
                "cost_class",
            ),
            (
                "[loss]\nweight_relaton = 1.0\n",
                "weight_relaton",
                "in table [loss]",
                "weight_relation",
            ),
            (
                "[synth]\nscene = 3\n",
                "scene",
                "in table [synth]",
                "scenes",
            ),
            (
                "[model.graph]\nnum_layer = 3\n",
                "num_layer",
                "in table [model.graph]",
                "num_layers",
            ),
            (
                "[model.detr.backbone]\nstride_16 = true\n",
                "stride_16",
                "in table [model.detr.backbone]",
                "stride16",
            ),
            (
                "[model.detr.denoising]\ngroups = 2\nlabel_nois = 0.2\nbox_noise = 0.4\n",
                "label_nois",
                "in table [model.detr.denoising]",
                "label_noise",
            ),
            ("dtype = \"f33\"\n", "f33", "for key dtype", "f32"),
            (
                "[model.detr]\nquery_selection = \"two_stag\"\n",
                "two_stag",
                "for key model.detr.query_selection",
                "two_stage",
            ),
        ] {
            let msg = toml_error(text);
            assert!(msg.contains("cfg.toml"), "{msg}");
            assert!(msg.contains(&format!("`{name}`")), "{text}: {msg}");
            assert!(msg.contains(place), "{text}: {msg}");
            assert!(
                msg.contains(&format!("did you mean `{nearest}`?")),
                "{text}: {msg}"
            );
        }
        // A struct variant of an enumeration refuses unknown fields too.
        let msg = toml_error("[model.detr.backbone.kind.Small]\nchannels = [8, 8]\nchanels = 3\n");
        assert!(
            msg.contains("`chanels`") && msg.contains("did you mean `channels`?"),
            "{msg}"
        );
    }

    #[test]
    fn batch_thread_and_worker_counts_are_bounded() {
        let with = |edit: fn(&mut TrainConfig)| {
            let mut cfg = TrainConfig::preset("tiny").unwrap();
            edit(&mut cfg);
            cfg.validate().map(|_| ()).map_err(|e| e.to_string())
        };
        let err = with(|c| c.batch_size = 1_000_000_000).unwrap_err();
        assert!(
            err.contains("batch_size") && err.contains("MAX_BATCH_SIZE") && err.contains("1024"),
            "{err}"
        );
        let err = with(|c| c.eval_batch_size = 5000).unwrap_err();
        assert!(err.contains("eval_batch_size"), "{err}");
        let err = with(|c| c.threads = Some(3000)).unwrap_err();
        assert!(err.contains("MAX_THREADS") && err.contains("512"), "{err}");
        let err = with(|c| c.workers = 100_000).unwrap_err();
        assert!(err.contains("MAX_WORKERS"), "{err}");
        // Within the count, too many input values: 1024 images of 3 × 2048² values.
        let err = with(|c| {
            c.model.detr.backbone.stride16 = true;
            c.model.detr.image_size = 2048;
            c.batch_size = 1024;
        })
        .unwrap_err();
        assert!(err.contains("MAX_BATCH_VALUES"), "{err}");
        with(|c| {
            c.batch_size = limits::MAX_BATCH_SIZE;
            c.threads = Some(limits::MAX_THREADS);
        })
        .unwrap();
    }

    #[test]
    fn bad_toml_names_the_file_and_field() {
        let err =
            TrainConfig::from_toml(None, "steps = \"many\"", Path::new("bad.toml")).unwrap_err();
        assert!(format!("{err:#}").contains("bad.toml"), "{err:#}");
        let err = TrainConfig::from_toml(None, "steps = [", Path::new("broken.toml")).unwrap_err();
        assert!(format!("{err:#}").contains("broken.toml"), "{err:#}");
        let cfg = TrainConfig::from_toml(None, "phase1_steps = 5000", Path::new("x.toml")).unwrap();
        assert!(cfg
            .validate()
            .unwrap_err()
            .to_string()
            .contains("phase1_steps"));
    }
}
