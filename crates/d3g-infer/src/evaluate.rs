//! Running a model over a manifest split: batched inference, interchange JSONL
//! (`d3g_metrics::ImageRecord`, `subset` = the sample's level or "real"), the d3g-metrics
//! report (the paper's Table III layout) and milliseconds per image.
//!
//! Boxes are reported in the sample's own pixel frame (the crop the loader applies, or the
//! full image), both ground truth and prediction, so the JSONL scores with any tool.

use std::path::{Path, PathBuf};

use candle_core::Device;
use d3g_data::manifest::Manifest;
use d3g_data::split::Split;
use d3g_data::Progress;
use d3g_metrics::{ImageRecord, Prediction, Report};
use d3g_model::d3g::{postprocess, D3g, ForwardOptions};
use d3g_model::model_files::{card_path, load_model_on, resolve_model};

use crate::error::{InferError, Result};
use crate::fsio::write_bytes_atomic;
use crate::outputs::{check_outputs as refuse_clashes, sample_inputs, NamedPath};
use crate::records::shift_box;
use crate::records::{evaluate_split, ModelInput};
pub use crate::records::{ground_truth, subset_of, to_record_frame, EvalOptions, Evaluation};

/// Runs `model` (eval mode, with its graph head) over `split` of `manifest`, reporting the
/// images done to `progress`.
pub fn evaluate_model(
    model: &D3g,
    manifest: &Manifest,
    split: Split,
    opts: &EvalOptions,
    progress: &dyn Progress,
) -> Result<Evaluation> {
    let input = ModelInput {
        size: model.config().detr.image_size,
        channels: model.config().input_channels(),
        device: model.device().clone(),
    };
    evaluate_split(
        manifest,
        split,
        opts,
        &input,
        progress,
        |images, records| {
            let out = model.forward(images, ForwardOptions::inference())?;
            records
                .iter()
                .enumerate()
                .map(|(k, record)| {
                    let [x0, y0, w, h] = record.crop.unwrap_or([0, 0, record.width, record.height]);
                    let det = postprocess(&out, k, w as f64, h as f64)?;
                    let q = det.scores.len();
                    let graph = if det.blocked_by.is_empty() {
                        vec![vec![0.0; q]; q]
                    } else {
                        det.blocked_by
                    };
                    Ok(Prediction {
                        boxes: det
                            .boxes
                            .into_iter()
                            .map(|b| shift_box(b, (x0, y0)))
                            .collect(),
                        labels: det.labels,
                        scores: det.scores,
                        graph,
                    })
                })
                .collect()
        },
    )
}

/// Writes records as interchange JSONL, atomically.
pub fn write_jsonl(path: &Path, records: &[ImageRecord]) -> Result<()> {
    let mut text = String::new();
    for r in records {
        let line = serde_json::to_string(r).map_err(|source| InferError::Json {
            path: path.to_path_buf(),
            source,
        })?;
        text.push_str(&line);
        text.push('\n');
    }
    write_bytes_atomic(path, text.as_bytes())
}

/// `d3g eval --checkpoint … --data … --split …`.
#[derive(Debug, Clone)]
pub struct EvalRunConfig {
    /// A model file, checkpoint folder or run folder (see [`resolve_model`]).
    pub checkpoint: PathBuf,
    /// The manifest.
    pub data: PathBuf,
    /// Which split.
    pub split: Split,
    /// Where to write the predictions JSONL (`None`: not written).
    pub predictions: Option<PathBuf>,
    /// Where the caller writes the report JSON (not written here; `None`: nowhere). Checked
    /// with `predictions` before the model runs: neither may replace an input or the other.
    pub report: Option<PathBuf>,
    /// Further files the caller writes afterwards (the `--plots` pictures): checked with
    /// `predictions` and `report`.
    pub other_outputs: Vec<NamedPath>,
    /// Batch size, sample limit, metric settings.
    pub options: EvalOptions,
    /// Where the model runs.
    pub device: Device,
}

/// What [`run`] produced.
pub struct EvalRunOutput {
    /// The report (print `report.to_table()`).
    pub report: Report,
    /// Number of images evaluated.
    pub images: usize,
    /// Inference time per image in ms.
    pub ms_per_image: f64,
    /// The JSONL written, if asked.
    pub predictions: Option<PathBuf>,
}

/// Refuses outputs (`cfg.predictions`, `cfg.report`, `cfg.other_outputs`) that would
/// replace each other or an input: the model file, its card, the manifest, or a file of the manifest's samples.
pub fn check_outputs(cfg: &EvalRunConfig, weights: &Path, manifest: &Manifest) -> Result<()> {
    let mut outputs = Vec::new();
    if let Some(p) = &cfg.predictions {
        outputs.push(NamedPath::new("predictions output", p));
    }
    if let Some(p) = &cfg.report {
        outputs.push(NamedPath::new("--json report", p));
    }
    outputs.extend(cfg.other_outputs.iter().cloned());
    let mut inputs = vec![
        NamedPath::new("--checkpoint weights", weights),
        NamedPath::new("model card", card_path(weights)),
        NamedPath::new("--data manifest", &cfg.data),
    ];
    inputs.extend(sample_inputs(manifest, &outputs));
    Ok(refuse_clashes(&outputs, &inputs)?)
}

/// Loads a checkpoint and a manifest and evaluates the split. Outputs that would replace an
/// input are refused before the model runs ([`check_outputs`]).
///
/// An R-CNN baseline's model file (its card says `rcnn`, [`d3g_rcnn::model::find_rcnn`]) runs
/// through [`crate::rcnn::evaluate_rcnn`]; any other is a D3G model.
pub fn run(cfg: &EvalRunConfig, progress: &dyn Progress) -> Result<EvalRunOutput> {
    let rcnn = d3g_rcnn::model::find_rcnn(&cfg.checkpoint)
        .map_err(|e| InferError::input(cfg.checkpoint.display().to_string(), e.to_string()))?;
    let eval = match rcnn {
        Some((weights, card)) => {
            let manifest = Manifest::load(&cfg.data)?;
            check_outputs(cfg, &weights, &manifest)?;
            let model = crate::rcnn::load_model(&weights, &card, &cfg.device)?;
            crate::rcnn::evaluate_rcnn(&model, &manifest, cfg.split, &cfg.options, progress)?
        }
        None => {
            let files = resolve_model(&cfg.checkpoint)?;
            let manifest = Manifest::load(&cfg.data)?;
            check_outputs(cfg, &files.weights, &manifest)?;
            let (model, _) = load_model_on(&files, &cfg.device)?;
            evaluate_model(&model, &manifest, cfg.split, &cfg.options, progress)?
        }
    };
    if let Some(path) = &cfg.predictions {
        write_jsonl(path, &eval.records)?;
    }
    Ok(EvalRunOutput {
        images: eval.records.len(),
        report: eval.report,
        ms_per_image: eval.ms_per_image,
        predictions: cfg.predictions.clone(),
    })
}
