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
use std::time::Instant;

use candle_core::Tensor;
use d3g_data::dataset::{Dataset, LoaderConfig, Sample};
use d3g_data::manifest::Manifest;
use d3g_data::split::Split;
use d3g_data::Progress;
use d3g_metrics::{Evaluator, ImageRecord, Prediction};
use d3g_rcnn::model::{load_rcnn, RcnnModel};

use crate::error::{InferError, Result};
use crate::records::{ground_truth, subset_of, to_record_frame, EvalOptions, Evaluation};

/// Runs `model` (eval mode) over `split` of `manifest`.
pub fn evaluate_rcnn(
    model: &RcnnModel,
    manifest: &Manifest,
    split: Split,
    opts: &EvalOptions,
    progress: &dyn Progress,
) -> Result<Evaluation> {
    let cfg = model.config();
    let size = cfg.image_size;
    let dataset = Dataset::new(
        manifest,
        split,
        LoaderConfig {
            image_size: size as u32,
            augment: false,
            cache: false,
            depth: cfg.input_channels() == 4,
            masks: false,
        },
    )?;
    let total = opts.limit.map_or(dataset.len(), |l| l.min(dataset.len()));
    if total == 0 {
        return Err(InferError::EmptySplit {
            root: manifest.root.clone(),
            split: split.as_str(),
        });
    }
    progress.start("eval", total as u64, 0);
    let mut evaluator = Evaluator::new(opts.metrics.clone());
    let mut records = Vec::with_capacity(total);
    let mut infer_secs = 0.0;
    let channels = cfg.input_channels();
    for start in (0..total).step_by(opts.batch_size.max(1)) {
        let end = (start + opts.batch_size.max(1)).min(total);
        let samples: Vec<Sample> = (start..end)
            .map(|i| dataset.get(i, 0))
            .collect::<Result<_, _>>()?;
        let mut pixels = Vec::with_capacity(samples.len() * channels * size * size);
        for s in &samples {
            s.extend_input(&mut pixels);
        }
        let t0 = Instant::now();
        let images = Tensor::from_vec(
            pixels,
            (samples.len(), channels, size, size),
            model.device(),
        )?;
        let predictions = model
            .predict(&images)
            .map_err(|e| InferError::input(manifest.root.display().to_string(), e.to_string()))?;
        infer_secs += t0.elapsed().as_secs_f64();
        for (k, (sample, pred)) in samples.iter().zip(predictions).enumerate() {
            let record = dataset.record(start + k).ok_or_else(|| {
                InferError::input(
                    manifest.root.display().to_string(),
                    format!("sample {} of the split has no record", start + k),
                )
            })?;
            let r = ImageRecord {
                image_id: sample.id.clone(),
                subset: Some(subset_of(record, split)),
                gt: ground_truth(sample, record, size),
                pred: Prediction {
                    boxes: pred
                        .boxes
                        .iter()
                        .map(|&b| to_record_frame(b, record, size))
                        .collect(),
                    labels: pred.labels,
                    scores: pred.scores.iter().map(|&s| f64::from(s)).collect(),
                    graph: pred.blocked_by,
                },
            };
            evaluator.add(&r).map_err(|source| InferError::Scoring {
                image_id: r.image_id.clone(),
                source,
            })?;
            records.push(r);
        }
        progress.update(end as u64);
    }
    progress.finish();
    let report = evaluator.finish()?;
    Ok(Evaluation {
        records,
        report,
        ms_per_image: infer_secs * 1000.0 / total as f64,
    })
}

/// An R-CNN model file (with its card) on `device`, for `d3g eval`.
///
/// # Errors
/// The card or the weights cannot be read, or do not match.
pub fn load_model(path: &Path, device: &candle_core::Device) -> Result<RcnnModel> {
    load_rcnn(path, device)
        .map(|(model, _)| model)
        .map_err(|e| InferError::input(path.display().to_string(), e.to_string()))
}
