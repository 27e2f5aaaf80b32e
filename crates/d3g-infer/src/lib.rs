//! Running a trained D3G model: prediction on images, and evaluation over a D3GD split.
//!
//! - [`predict`]: a model on an image (optionally with its depth map) → a
//!   [`d3g_plan::PredictionFile`]: boxes in the image's pixels, labels, scores and
//!   `edge_probs[i][j]` = P(object i is blocked by object j); [`render`] draws it as an
//!   overlay PNG and a Graphviz DOT graph.
//! - [`evaluate`]: a model over a manifest split → interchange JSONL records and the
//!   d3g-metrics report.
//! - [`rcnn`]: the same for the R-CNN relation baselines ([`rcnn::evaluate_rcnn`]);
//!   [`records`]: what both evaluations share (options, result, a sample's record parts).
//! - [`fsio`] (atomic writes), [`outputs`] (no output may replace an input), [`error`];
//!   long jobs report through [`d3g_data::Progress`]. The model files it loads (weights
//!   with their JSON card, the checkpoints of a run folder) are [`d3g_model::model_files`],
//!   which training writes too.
//!
//! Invariants: boxes leave this crate in absolute pixels `[x1, y1, x2, y2]` of the image
//! they belong to; graphs leave it in the blocked-by convention of the workspace; every
//! file is written atomically and no output is allowed to replace an input.
//!
//! ```
//! use candle_nn::VarMap;
//! use d3g_infer::predict::predict_image;
//! use d3g_model::config::D3gConfig;
//! use d3g_model::model_files::{load_model, resolve_model, save_model, ModelCard, Precision};
//!
//! // A small untrained model, saved and loaded back as `d3g predict --checkpoint` does.
//! let dir = tempfile::tempdir()?;
//! let config = D3gConfig::tiny();
//! let varmap = VarMap::new();
//! let vb = candle_nn::VarBuilder::from_varmap(&varmap, candle_core::DType::F32,
//!                                             &candle_core::Device::Cpu);
//! d3g_model::d3g::D3g::new(&config, vb)?;
//! let card = ModelCard { model: config, step: 0, note: "untrained".into() };
//! save_model(&varmap, &dir.path().join("m.safetensors"), &card, Precision::F32)?;
//!
//! let files = resolve_model(&dir.path().join("m.json"))?;
//! let (model, _) = load_model(&files)?;
//! let image = image::RgbImage::new(96, 64);
//! let prediction = predict_image(&model, &image, None, "blank.png", 0.0, 0.5)?;
//! assert_eq!((prediction.width, prediction.height), (96, 64));
//! let n = prediction.objects.len();
//! assert!(prediction.edge_probs.iter().all(|row| row.len() == n));
//! assert!(prediction.objects.iter().all(|o| o.bbox[2] <= 96.0 && o.bbox[3] <= 64.0));
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

#![deny(missing_docs)]

pub mod error;
pub mod evaluate;
pub mod fsio;
pub mod outputs;
pub mod predict;
pub mod rcnn;
pub mod records;
pub mod render;

pub use error::{InferError, Result};
