//! An evaluation over a manifest split, for every model family: the options
//! ([`EvalOptions`]), the batched loop ([`evaluate_split`]: samples in, the model's
//! predictions, interchange records, the d3g-metrics report, milliseconds per image) and its
//! result ([`Evaluation`]), and the record's parts taken from a loaded sample (its `subset`,
//! its ground truth, boxes moved from the model's `S × S` frame into the record's own).

use std::time::Instant;

use candle_core::{Device, Tensor};
use d3g_data::dataset::{Dataset, LoaderConfig, Sample};
use d3g_data::manifest::{Manifest, ManifestRecord};
use d3g_data::split::Split;
use d3g_data::Progress;
use d3g_metrics::{EvalConfig, Evaluator, GroundTruth, ImageRecord, Prediction, Report};

use crate::error::{InferError, Result};

/// The input a model takes: square images of `size`, `channels` planes (3 RGB, 4 RGB-D),
/// on `device`.
#[derive(Debug, Clone)]
pub struct ModelInput {
    /// Side of the square input.
    pub size: usize,
    /// Planes per image.
    pub channels: usize,
    /// Where the model's weights are.
    pub device: Device,
}

/// Runs a model over `split` of `manifest` in batches of `opts.batch_size`: `predict` gets
/// the batch's images `(B, C, S, S)` and their manifest records and returns one prediction
/// per image, boxes in the record's frame ([`to_record_frame`]). Each image's record pairs
/// it with the sample's ground truth; the records are scored as they come. The time per
/// image counts the input tensor, `predict` and nothing else.
pub fn evaluate_split(
    manifest: &Manifest,
    split: Split,
    opts: &EvalOptions,
    input: &ModelInput,
    progress: &dyn Progress,
    mut predict: impl FnMut(&Tensor, &[&ManifestRecord]) -> Result<Vec<Prediction>>,
) -> Result<Evaluation> {
    let size = input.size;
    let dataset = Dataset::new(
        manifest,
        split,
        LoaderConfig {
            image_size: size as u32,
            augment: false,
            cache: false,
            depth: input.channels == 4,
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
    for start in (0..total).step_by(opts.batch_size.max(1)) {
        let end = (start + opts.batch_size.max(1)).min(total);
        let samples: Vec<Sample> = (start..end)
            .map(|i| dataset.get(i, 0))
            .collect::<Result<_, _>>()?;
        let manifest_records = (start..end)
            .map(|i| {
                dataset.record(i).ok_or_else(|| {
                    InferError::input(
                        manifest.root.display().to_string(),
                        format!("sample {i} of the split has no record"),
                    )
                })
            })
            .collect::<Result<Vec<_>>>()?;
        let mut pixels = Vec::with_capacity(samples.len() * input.channels * size * size);
        for s in &samples {
            s.extend_input(&mut pixels);
        }
        let t0 = Instant::now();
        let images = Tensor::from_vec(
            pixels,
            (samples.len(), input.channels, size, size),
            &input.device,
        )?;
        let predictions = predict(&images, &manifest_records)?;
        infer_secs += t0.elapsed().as_secs_f64();
        if predictions.len() != samples.len() {
            return Err(InferError::input(
                manifest.root.display().to_string(),
                format!(
                    "the model gave {} predictions for a batch of {} images",
                    predictions.len(),
                    samples.len()
                ),
            ));
        }
        for ((sample, record), pred) in samples.iter().zip(&manifest_records).zip(predictions) {
            let r = ImageRecord {
                image_id: sample.id.clone(),
                subset: Some(subset_of(record, split)),
                gt: ground_truth(sample, record, size),
                pred,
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

/// What [`evaluate_split`] needs besides the model.
#[derive(Debug, Clone)]
pub struct EvalOptions {
    /// Images per forward pass.
    pub batch_size: usize,
    /// Evaluate only the first `limit` samples of the split.
    pub limit: Option<usize>,
    /// Metric settings.
    pub metrics: EvalConfig,
}

/// The result of an evaluation.
pub struct Evaluation {
    /// One interchange record per image.
    pub records: Vec<ImageRecord>,
    /// The d3g-metrics report.
    pub report: Report,
    /// Wall-clock inference time per image (forward + post-processing), in ms.
    pub ms_per_image: f64,
}

/// The `subset` of a record: its level, or "real" for the cross-domain split.
pub fn subset_of(record: &ManifestRecord, split: Split) -> String {
    if split == Split::Real {
        "real".to_string()
    } else {
        record.level.as_str().to_string()
    }
}

/// `b` moved by the sample's crop offset `(x0, y0)` into the full image's frame.
pub(crate) fn shift_box(b: [f64; 4], (x0, y0): (u32, u32)) -> [f64; 4] {
    let (x0, y0) = (f64::from(x0), f64::from(y0));
    [b[0] + x0, b[1] + y0, b[2] + x0, b[3] + y0]
}

/// A box of the `size × size` model frame in the record's own frame (its crop, or the full
/// image), as the interchange JSONL reports boxes.
pub fn to_record_frame(b: [f32; 4], record: &ManifestRecord, size: usize) -> [f64; 4] {
    let [x0, y0, w, h] = record.crop.unwrap_or([0, 0, record.width, record.height]);
    let (sx, sy) = (f64::from(w) / size as f64, f64::from(h) / size as f64);
    shift_box(
        [
            f64::from(b[0]) * sx,
            f64::from(b[1]) * sy,
            f64::from(b[2]) * sx,
            f64::from(b[3]) * sy,
        ],
        (x0, y0),
    )
}

/// The ground truth of `sample` (loaded at `size`) in the record's frame.
pub fn ground_truth(sample: &Sample, record: &ManifestRecord, size: usize) -> GroundTruth {
    GroundTruth {
        boxes: sample
            .boxes
            .iter()
            .map(|&b| to_record_frame(b, record, size))
            .collect(),
        labels: sample.labels.clone(),
        graph: sample.graph.clone(),
    }
}
