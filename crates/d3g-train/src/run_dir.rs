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

use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

use d3g_metrics::Report;

use crate::error::{Result, TrainError};

/// The files of the run folder that are written whole (atomically, through a temporary
/// file beside them).
pub const RUN_FILES: [&str; 8] = [
    "config.json",
    "best.safetensors",
    "best.json",
    "model.safetensors",
    "model.json",
    "report.json",
    "predictions.jsonl",
    "curves.png",
];

/// How many names `runs/<timestamp>[-N]` a new run without `--out` tries.
const MAX_DEFAULT_NAMES: u32 = 100;

/// A run folder.
#[derive(Debug, Clone)]
pub struct RunDir {
    path: PathBuf,
}

impl RunDir {
    /// Creates `out` for a new run. An existing folder must not hold a run already (use
    /// `--resume` for that).
    pub fn create(out: PathBuf) -> Result<Self> {
        let path = out;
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

    /// Creates the folder of a new run given no `--out`: `<parent>/<UTC timestamp of now>`,
    /// with `-2`, `-3`, … appended while that name is taken, as a new folder (`create_dir`:
    /// a folder, file or link already at the name is never reused, also when another run
    /// takes it at the same moment). `check` vets each name before its folder is created
    /// (the outputs of the run there against its inputs, as for `--out`); its error is
    /// returned with nothing created.
    pub fn create_default(
        parent: &Path,
        now: SystemTime,
        mut check: impl FnMut(&Path) -> Result<()>,
    ) -> Result<Self> {
        let stamp = timestamp(now);
        for n in 1..=MAX_DEFAULT_NAMES {
            let path = match n {
                1 => parent.join(&stamp),
                n => parent.join(format!("{stamp}-{n}")),
            };
            if std::fs::symlink_metadata(&path).is_ok() {
                continue;
            }
            check(&path)?;
            std::fs::create_dir_all(parent)
                .map_err(|e| TrainError::io("creating the runs folder", parent, e))?;
            match std::fs::create_dir(&path) {
                Ok(()) => return Ok(Self { path }),
                Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => continue,
                Err(e) => return Err(TrainError::io("creating run folder", &path, e)),
            }
        }
        Err(TrainError::run(
            parent.join(&stamp),
            format!(
                "this name and {} more with -N appended are taken: choose a run folder with --out",
                MAX_DEFAULT_NAMES - 1
            ),
        ))
    }

    /// Removes what writes of a killed run left in the folder: the temporary files of its
    /// own files ([`d3g_fsio::temp_target`] one of [`RUN_FILES`]), which a kill before
    /// their rename leaves and the resumed run writes anew. Other entries are left alone.
    pub fn tidy(&self) -> Result<()> {
        let dir = &self.path;
        for entry in std::fs::read_dir(dir).map_err(|e| TrainError::io("reading", dir, e))? {
            let entry = entry.map_err(|e| TrainError::io("reading", dir, e))?;
            let name = entry.file_name().to_string_lossy().into_owned();
            let ours = d3g_fsio::temp_target(&name).is_some_and(|t| RUN_FILES.contains(&t));
            let file = entry.file_type().is_ok_and(|t| !t.is_dir());
            if ours && file {
                let path = entry.path();
                std::fs::remove_file(&path).map_err(|e| TrainError::io("removing", &path, e))?;
            }
        }
        Ok(())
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

/// Append-only JSONL log; every line is flushed, so a killed run keeps what it logged. It
/// is the one file of a run that is opened where it exists (to go on with it on
/// `--resume`), so it is opened only as a plain file with no other name
/// ([`d3g_fsio::open_append`]): a symbolic link or a hard link placed at its name is
/// refused, never appended through into the file it is.
pub struct MetricsLog {
    file: File,
    path: PathBuf,
}

impl MetricsLog {
    /// Opens (appending) the log at `path`, creating it when missing; a link at `path` is
    /// refused ([`d3g_fsio::open_append`]).
    pub fn open(path: &Path) -> Result<Self> {
        let file = d3g_fsio::open_append(path)?;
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

/// The metrics-log line of an evaluation of a run's model at `step`: a periodic validation
/// (`kind` "eval", with its split) or the final test (`kind` "test", with the training
/// time `train_s`). The headline numbers, the matched-pair relation quality and the
/// inference time; `headline` gives the two numbers the line holds.
pub fn eval_line(
    step: u64,
    split: Option<d3g_data::split::Split>,
    eval: &d3g_infer::evaluate::Evaluation,
    train_s: Option<f64>,
) -> serde_json::Value {
    let (map50, ap_rel) = headline(&eval.report);
    let o = &eval.report.overall;
    let mut line = serde_json::json!({
        "kind": if split.is_some() { "eval" } else { "test" },
        "step": step, "images": eval.records.len(),
        "map50": map50, "ap_rel": ap_rel, "ms_per_image": eval.ms_per_image,
        "edge_ap": o.edge_ap, "edge_auc": o.edge_auc,
        "direction_accuracy": o.direction_accuracy, "oracle_ap_rel": o.oracle_ap_rel,
    });
    if let Some(split) = split {
        line["split"] = serde_json::json!(split.as_str());
    }
    if let Some(t) = train_s {
        line["train_s"] = serde_json::json!(t);
    }
    line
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
        let run = RunDir::create(dir.path().join("r")).unwrap();
        std::fs::write(run.config_path(), "{}").unwrap();
        let err = RunDir::create(dir.path().join("r"))
            .unwrap_err()
            .to_string();
        assert!(err.contains("--resume"), "{err}");
        assert!(RunDir::open(run.path()).is_ok());
        assert!(RunDir::open(dir.path())
            .unwrap_err()
            .to_string()
            .contains("not a run folder"));
    }

    /// A new run without `--out` gets a folder of its own, created new: a name that is
    /// taken (a folder, even one without a run, a file, a dangling link) is skipped, and a
    /// refusal of `check` leaves nothing created.
    #[test]
    fn default_run_folders_are_created_new_and_checked_first() {
        let dir = tempfile::tempdir().unwrap();
        let runs = dir.path().join("runs");
        let now = UNIX_EPOCH + Duration::from_secs(1_709_210_096);
        let refused = RunDir::create_default(&runs, now, |path| {
            Err(TrainError::run(path, "refused by the check"))
        })
        .unwrap_err()
        .to_string();
        assert!(
            refused.contains("refused by the check") && refused.contains("20240229-123456"),
            "{refused}"
        );
        assert!(!runs.exists());

        std::fs::create_dir_all(runs.join("20240229-123456")).unwrap();
        std::fs::write(runs.join("20240229-123456-2"), b"a file").unwrap();
        #[cfg(unix)]
        std::os::unix::fs::symlink(dir.path().join("nowhere"), runs.join("20240229-123456-3"))
            .unwrap();
        #[cfg(not(unix))]
        std::fs::create_dir(runs.join("20240229-123456-3")).unwrap();
        let mut checked = Vec::new();
        let run = RunDir::create_default(&runs, now, |path| {
            checked.push(path.to_path_buf());
            Ok(())
        })
        .unwrap();
        assert_eq!(run.path(), runs.join("20240229-123456-4"));
        assert_eq!(checked, [run.path().to_path_buf()]);
        assert!(run.path().is_dir() && std::fs::read_dir(run.path()).unwrap().next().is_none());
        assert!(std::fs::read_dir(runs.join("20240229-123456"))
            .unwrap()
            .next()
            .is_none());
        assert!(!dir.path().join("nowhere").exists());
        let next = RunDir::create_default(&runs, now, |_| Ok(())).unwrap();
        assert_eq!(next.path(), runs.join("20240229-123456-5"));
    }

    /// A resumed run removes the temporary files a killed write of its own files left,
    /// and nothing else.
    #[test]
    fn tidy_removes_only_unfinished_writes_of_the_run() {
        let dir = tempfile::tempdir().unwrap();
        let run = RunDir::create(dir.path().join("r")).unwrap();
        let left = [
            ".best.safetensors.0123456789abcdef.tmp",
            ".curves.png.fedcba9876543210.tmp",
        ];
        let kept = [
            "config.json",
            "metrics.jsonl",
            ".notes.txt.0123456789abcdef.tmp",
            "best.safetensors.tmp",
        ];
        for name in left.iter().chain(&kept) {
            std::fs::write(run.path().join(name), b"x").unwrap();
        }
        std::fs::create_dir(run.path().join(".model.json.0123456789abcdef.tmp")).unwrap();
        run.tidy().unwrap();
        let mut names: Vec<String> = std::fs::read_dir(run.path())
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        names.sort();
        let mut want: Vec<String> = kept.iter().map(|s| s.to_string()).collect();
        want.push(".model.json.0123456789abcdef.tmp".to_string());
        want.sort();
        assert_eq!(names, want);
    }
}
