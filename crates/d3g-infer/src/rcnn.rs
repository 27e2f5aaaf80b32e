//! Running an R-CNN baseline (`d3g_rcnn::RcnnModel`: VMRN, GVMRN or GGNN) over a manifest
//! split: its detections (at most the detector's detections per image, as the reference
//! evaluates them) and their relation scores as interchange records, the d3g-metrics report
//! and milliseconds per image, as [`crate::evaluate::evaluate_model`] does for D3G.
//!
//! The relation score of `graph[i][j]` (object i blocked by object j, i.e. j lies on i) is
//! the relation head's softmax probability of that relation (spec §7); the reference's
//! dense graph is the argmax rule, which a 0.5 threshold on these scores matches whenever
//! the winning class has a probability above 0.5.

use std::path::Path;

use d3g_data::manifest::Manifest;
use d3g_data::split::Split;
use d3g_data::Progress;
use d3g_metrics::Prediction;
use d3g_rcnn::model::{load_rcnn_files, RcnnCard, RcnnModel};

use crate::error::{InferError, Result};
use crate::records::{evaluate_split, to_record_frame, EvalOptions, Evaluation, ModelInput};

/// Runs `model` (eval mode) over `split` of `manifest`.
pub fn evaluate_rcnn(
    model: &RcnnModel,
    manifest: &Manifest,
    split: Split,
    opts: &EvalOptions,
    progress: &dyn Progress,
) -> Result<Evaluation> {
    let cfg = model.config();
    let input = ModelInput {
        size: cfg.image_size,
        channels: cfg.input_channels(),
        device: model.device().clone(),
    };
    evaluate_split(
        manifest,
        split,
        opts,
        &input,
        progress,
        |images, records| {
            let predictions = model.predict(images).map_err(|e| {
                InferError::input(manifest.root.display().to_string(), e.to_string())
            })?;
            Ok(predictions
                .into_iter()
                .zip(records)
                .map(|(pred, record)| Prediction {
                    boxes: pred
                        .boxes
                        .iter()
                        .map(|&b| to_record_frame(b, record, input.size))
                        .collect(),
                    labels: pred.labels,
                    scores: pred.scores.iter().map(|&s| f64::from(s)).collect(),
                    graph: pred.blocked_by,
                })
                .collect())
        },
    )
}

/// The R-CNN model of `card` with the weights `weights` (as [`d3g_rcnn::model::find_rcnn`]
/// found them) on `device`, for `d3g eval`.
///
/// # Errors
/// The weights cannot be read, or do not match the card.
pub fn load_model(
    weights: &Path,
    card: &RcnnCard,
    device: &candle_core::Device,
) -> Result<RcnnModel> {
    load_rcnn_files(weights, card, device)
        .map(|(model, _)| model)
        .map_err(|e| InferError::input(weights.display().to_string(), e.to_string()))
}
