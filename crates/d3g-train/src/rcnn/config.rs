//! The configuration of an R-CNN baseline run (VMRN, GVMRN, GGNN): the network
//! ([`RcnnConfig`]), the data, and the two-stage schedule of the reference (spec §5):
//! stage 1 trains the detector alone, stage 2 the detector and the relation head together,
//! each stage with its own learning rate, linear warmup and cosine decay.

use std::path::PathBuf;

use d3g_rcnn::model::{RcnnConfig, RelationKind};
use serde::{Deserialize, Serialize};

use crate::config::SynthParams;
use crate::error::{Result, TrainError};

/// The R-CNN presets, paper size then the small CPU ones, then the test ones.
pub const PRESETS: [&str; 9] = [
    "vmrn",
    "gvmrn",
    "ggnn",
    "cpu_small_vmrn",
    "cpu_small_gvmrn",
    "cpu_small_ggnn",
    "tiny_vmrn",
    "tiny_gvmrn",
    "tiny_ggnn",
];

/// Whether `name` is an R-CNN preset: one of [`PRESETS`], or one of them with `_rgbd` (the
/// view's depth as a fourth input plane).
pub fn is_preset(name: &str) -> bool {
    PRESETS.contains(&name.strip_suffix("_rgbd").unwrap_or(name))
}

/// Everything that defines an R-CNN run.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RcnnTrainConfig {
    /// The preset the defaults came from.
    pub preset: String,
    /// The network.
    pub rcnn: RcnnConfig,
    /// Manifest to train on; `None` = the synthetic cache.
    pub data: Option<PathBuf>,
    /// Synthetic data parameters (used when `data` is `None`).
    pub synth: SynthParams,
    /// Total optimizer steps (both stages).
    pub steps: u64,
    /// Steps of stage 1 (detection alone); the rest is stage 2 (detection + relations).
    pub phase1_steps: u64,
    /// Images per step.
    pub batch_size: usize,
    /// Learning rate of stage 1 (the reference's `rcnn_pretrain`: 1e-3).
    pub lr: f64,
    /// Learning rate of stage 2 (the reference: 5e-4).
    pub phase2_lr: f64,
    /// Linear warmup steps at the start of each stage.
    pub warmup_steps: u64,
    /// LR multiplier at the end of each stage's cosine (the reference decays to 1e-7).
    pub final_lr_ratio: f64,
    /// AdamW weight decay (the reference uses Adam with coupled decay 1e-4; here it is
    /// decoupled).
    pub weight_decay: f64,
    /// Gradient clipping by global norm (0 = off; the reference does not clip).
    pub clip_max_norm: f64,
    /// The d3g-data training augmentations (flip, colour jitter).
    pub augment: bool,
    /// Validate every this many steps (0 = only at the end).
    pub eval_every: u64,
    /// Images of the validation split per periodic validation (`None` = all).
    pub val_limit: Option<usize>,
    /// Save a resumable checkpoint every this many steps (and always at the end).
    pub checkpoint_every: u64,
    /// Resumable checkpoints kept.
    pub keep_checkpoints: usize,
    /// Seed of the weights, the data order, the augmentations and the ROI sampling.
    pub seed: u64,
    /// Worker threads of the matrix kernels (`None` = the environment's setting).
    pub threads: Option<usize>,
    /// Weights to start from: a converted detectron2 checkpoint or one of ours, loaded by
    /// name ([`d3g_rcnn::weights`]); `None` = the seeded fresh initialisation.
    #[serde(default)]
    pub init_weights: Option<PathBuf>,
}

impl RcnnTrainConfig {
    /// The defaults of preset `name` ([`PRESETS`]).
    ///
    /// # Errors
    /// [`TrainError::Config`] for an unknown name.
    pub fn preset(name: &str) -> Result<Self> {
        if let Some(rgb) = name.strip_suffix("_rgbd") {
            if !PRESETS.contains(&rgb) {
                return Err(TrainError::Config(format!("unknown R-CNN preset {name:?}")));
            }
            let mut cfg = Self::preset(rgb)?;
            cfg.preset = name.to_string();
            cfg.rcnn = cfg.rcnn.with_input_channels(4);
            return Ok(cfg);
        }
        let (size_class, kind) = name
            .rsplit_once('_')
            .map_or(("paper", name), |(size, kind)| (size, kind));
        let kind = match kind {
            "vmrn" => RelationKind::Vmrn,
            "gvmrn" => RelationKind::Gvmrn,
            "ggnn" => RelationKind::Ggnn,
            _ => return Err(TrainError::Config(format!("unknown R-CNN preset {name:?}"))),
        };
        // The default D3G run's synthetic data, so that `d3g compare` sets them side by side.
        let synth = SynthParams {
            scenes: 5000,
            views: 1,
            size: 128,
            seed: 1,
        };
        let base = Self {
            preset: name.to_string(),
            rcnn: RcnnConfig::small(kind),
            data: None,
            synth: synth.clone(),
            steps: 2000,
            phase1_steps: 1500,
            batch_size: 8,
            lr: 1e-3,
            phase2_lr: 5e-4,
            warmup_steps: 100,
            final_lr_ratio: 1e-4,
            weight_decay: 1e-4,
            clip_max_norm: 0.0,
            augment: true,
            // Validation runs the relation head on every pair of detections (~0.3 s per
            // image here): at the end of stage 1 and of the run only.
            eval_every: 0,
            val_limit: Some(64),
            checkpoint_every: 250,
            keep_checkpoints: 2,
            seed: 0,
            threads: None,
            init_weights: None,
        };
        Ok(match size_class {
            // The reference's schedule (spec §5): 60k detection steps at batch 16, then
            // 30k joint steps (batch 32 in the reference; one batch size here), 512².
            "paper" => Self {
                rcnn: RcnnConfig::paper(kind),
                steps: 90_000,
                phase1_steps: 60_000,
                batch_size: 16,
                warmup_steps: 1000,
                final_lr_ratio: 1e-4,
                eval_every: 1000,
                checkpoint_every: 1000,
                synth: SynthParams { size: 512, ..synth },
                ..base
            },
            "cpu_small" => base,
            "tiny" => Self {
                rcnn: RcnnConfig::tiny(kind),
                synth: SynthParams {
                    scenes: 8,
                    views: 1,
                    size: 64,
                    seed: 0,
                },
                steps: 40,
                phase1_steps: 20,
                batch_size: 2,
                warmup_steps: 5,
                eval_every: 0,
                val_limit: None,
                checkpoint_every: 20,
                ..base
            },
            _ => return Err(TrainError::Config(format!("unknown R-CNN preset {name:?}"))),
        })
    }

    /// Checks the settings.
    ///
    /// # Errors
    /// [`TrainError::Config`] naming the setting.
    pub fn validate(&self) -> Result<()> {
        self.rcnn
            .validate()
            .map_err(|e| TrainError::Config(format!("rcnn: {e}")))?;
        let bad = |what: &str| Err(TrainError::Config(what.to_string()));
        if self.steps == 0 {
            return bad("steps must be at least 1");
        }
        if self.phase1_steps > self.steps {
            return bad("phase1_steps must not exceed steps");
        }
        if self.batch_size == 0 || self.batch_size > crate::limits::MAX_BATCH_SIZE {
            return bad("batch_size must be at least 1 and within the batch limit");
        }
        for (name, v) in [
            ("lr", self.lr),
            ("phase2_lr", self.phase2_lr),
            ("weight_decay", self.weight_decay),
            ("clip_max_norm", self.clip_max_norm),
            ("final_lr_ratio", self.final_lr_ratio),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(TrainError::Config(format!(
                    "{name} must be a finite number ≥ 0, not {v}"
                )));
            }
        }
        if self.checkpoint_every == 0 {
            return bad("checkpoint_every must be at least 1");
        }
        if self.synth.size as usize != self.rcnn.image_size && self.data.is_none() {
            return Err(TrainError::Config(format!(
                "synth.size {} differs from rcnn.image_size {}",
                self.synth.size, self.rcnn.image_size
            )));
        }
        Ok(())
    }

    /// The stage (1 or 2) of 0-based `step`.
    pub fn phase_of(&self, step: u64) -> u8 {
        if step < self.phase1_steps {
            1
        } else {
            2
        }
    }

    /// The learning rate of parameter `name` at 0-based `step`: stage 1 trains the detector
    /// alone (the relation head's parameters at 0), stage 2 everything at `phase2_lr`; each
    /// stage warms up and decays on its own.
    pub fn lr_of(&self, step: u64, name: &str) -> f64 {
        let schedule = |total| crate::schedule::WarmupCosine {
            warmup_steps: self.warmup_steps,
            total_steps: total,
            final_ratio: self.final_lr_ratio,
        };
        if self.phase_of(step) == 1 {
            if self.rcnn.is_relation_parameter(name) {
                return 0.0;
            }
            self.lr * schedule(self.phase1_steps).factor(step)
        } else {
            self.phase2_lr
                * schedule(self.steps - self.phase1_steps).factor(step - self.phase1_steps)
        }
    }
}
