//! The run folder and its metrics log.
//!
//! ```text
//! <run>/config.json         the merged TrainConfig
//! <run>/metrics.jsonl       one JSON object per step ("kind": "step") and per evaluation
//!                           ("kind": "eval" on validation, "test" at the end)
//! <run>/checkpoints/…       resumable checkpoints (see [`crate::checkpoint`])
//! <run>/best.safetensors    best validation weights (+ best.json card)
//! <run>/model.safetensors   final weights (+ model.json card)
//! <run>/report.json         d3g-metrics report of the final test evaluation
//! <run>/predictions.jsonl   the test predictions (interchange JSONL)
//! <run>/curves.png          loss and validation curves (written by the `d3g` binary)
//! ```

use std::fs::{File, OpenOptions};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

use d3g_metrics::Report;

use crate::error::{Result, TrainError};

/// A run folder.
#[derive(Debug, Clone)]
pub struct RunDir {
    path: PathBuf,
}

impl RunDir {
    /// Creates `out`, or `runs/<UTC timestamp>` when `None`. An existing folder must not hold
    /// a run already (use `--resume` for that).
    pub fn create(out: Option<PathBuf>) -> Result<Self> {
        let path = out.unwrap_or_else(|| PathBuf::from("runs").join(timestamp(SystemTime::now())));
        if path.join("config.json").exists() {
            let problem = format!(
                "already holds a run (use --resume {} to continue it, or another --out)",
                path.display()
            );
            return Err(TrainError::run(path, problem));
        }
        std::fs::create_dir_all(&path)
            .map_err(|e| TrainError::io("creating run folder", &path, e))?;
        Ok(Self { path })
    }

    /// Opens an existing run folder.
    pub fn open(path: &Path) -> Result<Self> {
        if !path.join("config.json").is_file() {
            return Err(TrainError::run(path, "not a run folder (no config.json)"));
        }
        Ok(Self {
            path: path.to_path_buf(),
        })
    }

    /// The folder.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// `config.json`.
    pub fn config_path(&self) -> PathBuf {
        self.path.join("config.json")
    }

    /// `metrics.jsonl`.
    pub fn metrics_path(&self) -> PathBuf {
        self.path.join("metrics.jsonl")
    }

    /// `checkpoints/`.
    pub fn checkpoints(&self) -> PathBuf {
        self.path.join("checkpoints")
    }

    /// `best.safetensors`.
    pub fn best_path(&self) -> PathBuf {
        self.path.join("best.safetensors")
    }

    /// `model.safetensors` (final weights).
    pub fn model_path(&self) -> PathBuf {
        self.path.join("model.safetensors")
    }

    /// `report.json`.
    pub fn report_path(&self) -> PathBuf {
        self.path.join("report.json")
    }

    /// `predictions.jsonl`.
    pub fn predictions_path(&self) -> PathBuf {
        self.path.join("predictions.jsonl")
    }
}

/// Append-only JSONL log; every line is flushed, so a killed run keeps what it logged.
pub struct MetricsLog {
    file: File,
    path: PathBuf,
}

impl MetricsLog {
    /// Opens (appending) the log at `path`.
    pub fn open(path: &Path) -> Result<Self> {
        let file = OpenOptions::new()
            .create(true)
            .append(true)
            .open(path)
            .map_err(|e| TrainError::io("opening", path, e))?;
        Ok(Self {
            file,
            path: path.to_path_buf(),
        })
    }

    /// Appends one JSON value as a line.
    pub fn write(&mut self, value: &serde_json::Value) -> Result<()> {
        // A `serde_json::Value` always serialises.
        let mut line = value.to_string();
        line.push('\n');
        self.file
            .write_all(line.as_bytes())
            .and_then(|()| self.file.flush())
            .map_err(|e| TrainError::io("writing", &self.path, e))
    }
}

/// The two headline numbers of a report: overall COCO mAP@50 and AP_rel (0 when undefined).
pub fn headline(report: &Report) -> (f64, f64) {
    (
        report.overall.map_50.unwrap_or(0.0),
        report.overall.ap_rel.unwrap_or(0.0),
    )
}

/// `YYYYMMDD-HHMMSS` (UTC) of a time.
pub fn timestamp(t: SystemTime) -> String {
    let secs = t
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0);
    let (days, rem) = (secs / 86_400, secs % 86_400);
    // Civil date from days since 1970-01-01 (Howard Hinnant's algorithm).
    let z = days as i64 + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + i64::from(month <= 2);
    format!(
        "{year:04}{month:02}{day:02}-{:02}{:02}{:02}",
        rem / 3600,
        rem % 3600 / 60,
        rem % 60
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    #[test]
    fn timestamps_are_civil_utc() {
        assert_eq!(timestamp(UNIX_EPOCH), "19700101-000000");
        // 2024-02-29 12:34:56 UTC = 1709210096.
        assert_eq!(
            timestamp(UNIX_EPOCH + Duration::from_secs(1_709_210_096)),
            "20240229-123456"
        );
    }

    #[test]
    fn existing_run_is_refused_and_opened() {
        let dir = tempfile::tempdir().unwrap();
        let run = RunDir::create(Some(dir.path().join("r"))).unwrap();
        std::fs::write(run.config_path(), "{}").unwrap();
        let err = RunDir::create(Some(dir.path().join("r")))
            .unwrap_err()
            .to_string();
        assert!(err.contains("--resume"), "{err}");
        assert!(RunDir::open(run.path()).is_ok());
        assert!(RunDir::open(dir.path())
            .unwrap_err()
            .to_string()
            .contains("not a run folder"));
    }
}
