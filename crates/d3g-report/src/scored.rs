//! One trained model's results, read from a run folder or from an evaluation report.
//!
//! A run folder of `d3g train` holds `report.json` (the final test evaluation, a
//! [`Report`]), `config.json` (the training configuration: preset and model) and
//! `metrics.jsonl` (one JSON object per line; the last `"kind": "test"` line has the step
//! and the training time). A report file is what `d3g eval --json` writes. Only the report
//! is required; what the other files add is left out when they are absent.

use std::path::{Path, PathBuf};

use d3g_metrics::Report;
use serde_json::Value;

use crate::error::{ReportError, Result};

/// A model and how it scored.
#[derive(Debug, Clone, PartialEq)]
pub struct ScoredModel {
    /// The row's label: the run's preset, else the folder or file name.
    pub name: String,
    /// The run folder or report file it was read from.
    pub source: PathBuf,
    /// Every file it was read from (for the output guard).
    pub files: Vec<PathBuf>,
    /// The detector, `"DETR"`, `"Deformable DETR"` or `"Mask R-CNN"` (from `config.json`).
    pub detector: Option<String>,
    /// The input, `"RGB"` or `"RGB-D"` (from `config.json`).
    pub input: Option<String>,
    /// Training steps at the evaluation (from `metrics.jsonl`).
    pub steps: Option<u64>,
    /// Training wall time in seconds, the validations included and the final test
    /// evaluation not (`train_s` of `metrics.jsonl`).
    pub train_s: Option<f64>,
    /// The evaluation.
    pub report: Report,
}

fn read(path: &Path) -> Result<String> {
    std::fs::read_to_string(path).map_err(|source| ReportError::Io {
        path: path.to_path_buf(),
        source,
    })
}

fn format_error(path: &Path, reason: impl Into<String>) -> ReportError {
    ReportError::Format {
        path: path.to_path_buf(),
        reason: reason.into(),
    }
}

fn read_report(path: &Path) -> Result<Report> {
    serde_json::from_str(&read(path)?).map_err(|e| {
        format_error(
            path,
            format!("not an evaluation report (`d3g eval --json`): {e}"),
        )
    })
}

impl ScoredModel {
    /// Reads a run folder or a report file.
    pub fn load(path: &Path) -> Result<Self> {
        if path.is_dir() {
            Self::from_run(path)
        } else {
            let report = read_report(path)?;
            let name = path
                .file_stem()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_else(|| path.display().to_string());
            Ok(Self {
                name,
                source: path.to_path_buf(),
                files: vec![path.to_path_buf()],
                detector: None,
                input: None,
                steps: None,
                train_s: None,
                report,
            })
        }
    }

    fn from_run(dir: &Path) -> Result<Self> {
        let report_path = dir.join("report.json");
        if !report_path.is_file() {
            return Err(ReportError::NoReport {
                path: dir.to_path_buf(),
            });
        }
        let mut model = Self {
            name: dir
                .file_name()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_else(|| dir.display().to_string()),
            source: dir.to_path_buf(),
            files: vec![report_path.clone()],
            detector: None,
            input: None,
            steps: None,
            train_s: None,
            report: read_report(&report_path)?,
        };
        let config_path = dir.join("config.json");
        if config_path.is_file() {
            let config: Value = serde_json::from_str(&read(&config_path)?)
                .map_err(|e| format_error(&config_path, format!("not JSON: {e}")))?;
            if let Some(preset) = config.get("preset").and_then(Value::as_str) {
                model.name = preset.to_string();
            }
            let detr = &config["model"]["detr"];
            if detr.is_object() {
                model.detector = Some(match detr.get("deformable") {
                    Some(d) if !d.is_null() => "Deformable DETR".into(),
                    _ => "DETR".into(),
                });
                let planes = detr["backbone"]["input_channels"].as_u64().unwrap_or(3);
                model.input = Some(if planes == 4 { "RGB-D" } else { "RGB" }.into());
            }
            // An R-CNN baseline's run (`d3g_train::rcnn`).
            let rcnn = &config["rcnn"];
            if rcnn.is_object() {
                model.detector = Some("Mask R-CNN".into());
                let planes = rcnn["backbone"]["input_channels"].as_u64().unwrap_or(3);
                model.input = Some(if planes == 4 { "RGB-D" } else { "RGB" }.into());
            }
            model.files.push(config_path);
        }
        let metrics_path = dir.join("metrics.jsonl");
        if metrics_path.is_file() {
            let text = read(&metrics_path)?;
            for (i, line) in text.lines().enumerate() {
                if line.trim().is_empty() {
                    continue;
                }
                let v: Value = serde_json::from_str(line)
                    .map_err(|e| format_error(&metrics_path, format!("line {}: {e}", i + 1)))?;
                if v.get("kind").and_then(Value::as_str) == Some("test") {
                    model.steps = v.get("step").and_then(Value::as_u64);
                    model.train_s = v.get("train_s").and_then(Value::as_f64);
                }
            }
            model.files.push(metrics_path);
        }
        Ok(model)
    }
}
