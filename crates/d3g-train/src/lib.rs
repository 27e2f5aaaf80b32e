//! Training D3G as a library: what `d3g train` runs, for programs that train without the
//! binary.
//!
//! - [`config`]: a preset, TOML overrides and flags merged into one validated
//!   [`TrainConfig`], saved as the run's `config.json`.
//! - [`trainer`]: the two-phase loop ([`train`]): detector alone, then graph head and
//!   detector fine-tuning; validation keeping `best.safetensors`; the final test report;
//!   [`options`]: how a run is started ([`Run`], [`TrainOptions`]); [`outputs`]: what a run writes,
//!   checked against what it reads before it starts.
//! - [`phases`] and [`schedule`]: which phase a step is in, and each parameter group's
//!   learning rate (warmup + cosine per phase).
//! - [`optim`]: AdamW as `torch.optim.AdamW`, with a state that a checkpoint holds.
//! - [`share`]: one share of a step's batch (its forward pass, loss and backward pass), as
//!   both step engines compute it; [`replicas`]: data-parallel gradients of one step on
//!   several threads over one set of weights (the CPU).
//! - [`data_parallel`]: one worker per device (`cuda:0,cuda:1,…`), each with its own
//!   weights, kept equal by an all-reduce of the gradients ([`collective`]: in-process or
//!   NCCL); [`engine`] picks one of the two for a run.
//! - [`rcnn`]: the R-CNN relation baselines (VMRN, GVMRN, GGNN of `d3g_rcnn`): presets,
//!   their two-stage schedule and training loop ([`rcnn::train_rcnn`]), in the same run layout.
//! - [`data`] (the seeded data stream and collation), [`prefetch`] (the next batch loaded
//!   while a step computes), [`init`] (seeded weights),
//!   [`synth_cache`] (the default synthetic data), [`run_dir`] (the run folder and its
//!   metrics log), [`json`] (the run's JSON files), [`checkpoint`] (resumable checkpoints),
//!   [`error`]; [`limits`] (the largest batch and thread counts accepted).
//!
//! Invariants: the same configuration and seed give bit-identical weights, metrics and
//! reports, whether the run went through or was killed and resumed any number of times
//! (every file is written atomically; a checkpoint holds the weights, the optimizer moments
//! and the data stream's position). Progress goes to a [`d3g_data::Progress`] and never
//! to the terminal directly.
//!
//! ```
//! use d3g_train::{TrainConfig, optim::{AdamW, AdamWConfig}, phases};
//!
//! // The paper's schedule on the tiny preset: phase 1 trains the detector alone, with the
//! // graph head frozen; phase 2 trains the head at the base learning rate.
//! let cfg = TrainConfig::preset("tiny")?;
//! cfg.validate()?;
//! assert_eq!(phases::phase_of(&cfg, 0), 1);
//! assert_eq!(phases::phase_of(&cfg, cfg.phase1_steps), 2);
//! assert_eq!(phases::lr_of(&cfg, 0, "graph_embed.proj_e1.weight"), 0.0);
//! assert!(phases::lr_of(&cfg, cfg.phase1_steps, "graph_embed.proj_e1.weight") > 0.0);
//!
//! // An AdamW step on one parameter moves it against its gradient.
//! let varmap = candle_nn::VarMap::new();
//! let w = varmap.get(2, "w", candle_nn::Init::Const(1.0), candle_core::DType::F32,
//!                    &candle_core::Device::Cpu)?;
//! let mut adamw = AdamW::new(&varmap, AdamWConfig::detr());
//! let loss = (&w * 3.0)?.sum_all()?;
//! adamw.step(&loss.backward()?, |_| 0.1, None)?;
//! assert!(w.to_vec1::<f32>()?.iter().all(|&v| v < 1.0));
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

#![deny(missing_docs)]

pub mod checkpoint;
pub mod collective;
pub mod config;
pub mod data;
pub mod data_parallel;
pub mod engine;
pub mod error;
pub mod init;
pub mod json;
pub mod limits;
pub mod optim;
pub mod options;
pub mod outputs;
pub mod phases;
pub mod precision;
pub mod prefetch;
pub mod rcnn;
pub mod replicas;
pub mod run_dir;
pub mod schedule;
pub mod share;
pub mod synth_cache;
pub mod trainer;
mod update;

pub use config::TrainConfig;
pub use error::{Result, TrainError};
pub use options::{Run, TrainOptions};
pub use trainer::{train, TrainOutcome};
