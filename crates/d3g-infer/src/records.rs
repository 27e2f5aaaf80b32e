//! What an evaluation over a manifest split produces, for every model family: the options
//! ([`EvalOptions`]), the result ([`Evaluation`]), and the interchange record's parts taken
//! from a loaded sample (its `subset`, its ground truth, boxes moved from the model's
//! `S × S` frame into the record's own).

use d3g_data::dataset::Sample;
use d3g_data::manifest::ManifestRecord;
use d3g_data::split::Split;
use d3g_metrics::{EvalConfig, GroundTruth, ImageRecord, Report};

/// What [`evaluate_model`] needs besides the model.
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
