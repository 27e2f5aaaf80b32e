//! Python bindings of `d3g-metrics`: the module `d3g_metrics`, with the numbers of the
//! Rust crate and of `d3g eval`.
//!
//! * `evaluate(records, ...)` scores a list (or any iterable) of interchange records given
//!   as Python objects (dicts, lists, numbers, numpy arrays), or the `Records` of
//!   `load_jsonl`;
//! * `evaluate_jsonl(path, ...)` scores an interchange JSONL file, as `d3g eval --input`;
//! * `load_jsonl(path)` reads and parses such a file into `Records`, kept in Rust, so that
//!   scoring them (`evaluate`) can be timed (or repeated) apart from reading the file;
//! * `Evaluator` takes records one at a time.
//!
//! Each returns the report as the dict that `json.load` makes of `d3g eval --json`: the
//! report's serde serialisation builds the Python objects directly ([`to_python`]), as
//! `json.loads` would make them of the JSON text.
//!
//! Records are read by a serde deserializer over Python objects ([`convert`]) into
//! `d3g_metrics::ImageRecord` and checked by `Evaluator::add`, so parser and validation
//! messages are those of the Rust crate. As the JSONL reader, `evaluate` and `Evaluator`
//! refuse a repeated `image_id`. Errors raise `ValueError` with the message that `d3g eval`
//! prints after `d3g: error: ` (records are located as `record <n>`, counting from 1,
//! instead of `<file> line <n>`); a file that cannot be read raises `OSError`.
//!
//! The crate is built into a wheel by maturin (`pyproject.toml`); see docs/metrics.md,
//! section "Python".
#![deny(missing_docs)]

mod convert;
mod parse_hooks;
mod to_python;

use std::io::ErrorKind;
use std::path::PathBuf;

use d3g_metrics::{
    EvalConfig, Evaluator as RustEvaluator, GroundTruth, ImageRecord, JsonlRecords, MetricsError,
    Prediction, Report,
};
use pyo3::exceptions::{
    PyFileNotFoundError, PyIsADirectoryError, PyOSError, PyPermissionError, PyRuntimeError,
    PyValueError,
};
use pyo3::prelude::*;

/// The exception a `MetricsError` raises: `OSError` (or its subclass for the cause) for a
/// file that cannot be read, `ValueError` for everything else; the message is what `d3g
/// eval` prints: the error and its chain of sources, joined by `": "`.
fn py_err(err: MetricsError) -> PyErr {
    let message = chain_message(&err);
    match &err {
        MetricsError::Io { source, .. } => match source.kind() {
            ErrorKind::NotFound => PyFileNotFoundError::new_err(message),
            ErrorKind::PermissionDenied => PyPermissionError::new_err(message),
            ErrorKind::IsADirectory => PyIsADirectoryError::new_err(message),
            _ => PyOSError::new_err(message),
        },
        _ => PyValueError::new_err(message),
    }
}

/// An error and its sources, `": "` between them (what `anyhow`'s `{:#}` prints).
fn chain_message(err: &dyn std::error::Error) -> String {
    let mut message = err.to_string();
    let mut cause = err.source();
    while let Some(c) = cause {
        message.push_str(": ");
        message.push_str(&c.to_string());
        cause = c.source();
    }
    message
}

/// The settings of `d3g eval --protocol P --score-thresh S [--classless]
/// [--rank-by-edge-prob]`, checked.
fn eval_config(
    protocol: &str,
    score_thresh: f64,
    classless: bool,
    rank_by_edge_prob: bool,
) -> PyResult<EvalConfig> {
    let mut cfg = EvalConfig::new(protocol.parse().map_err(py_err)?);
    cfg.score_thresh = score_thresh;
    cfg.classless = classless;
    cfg.rank_by_edge_prob = rank_by_edge_prob;
    cfg.validate().map_err(py_err)?;
    Ok(cfg)
}

/// The report as `json.loads` reads `d3g eval --json`, built directly ([`to_python`]).
fn report_to_py(py: Python<'_>, report: &Report) -> PyResult<Py<PyAny>> {
    Ok(to_python::to_python(py, report)?.unbind())
}

/// The Rust evaluator, with parser errors located at the record they come from.
struct Scorer {
    evaluator: RustEvaluator,
}

impl Scorer {
    fn new(cfg: EvalConfig) -> Self {
        Self {
            evaluator: RustEvaluator::new(cfg),
        }
    }

    /// `record <n>` of the next record, as `Evaluator::add` names it.
    fn location(&self) -> String {
        format!("record {}", self.evaluator.len() + 1)
    }

    /// Reads `obj` as a `T`; a parser error is located at the next record.
    fn parse<T: serde::de::DeserializeOwned>(&self, obj: &Bound<'_, PyAny>) -> PyResult<T> {
        convert::from_py(obj).map_err(|e| {
            py_err(MetricsError::Json {
                location: self.location(),
                message: e.to_string(),
            })
        })
    }

    /// Checks and scores one record; a refused record (invalid, or an `image_id` given
    /// before) leaves the evaluator as it was.
    fn add(&mut self, py: Python<'_>, record: &ImageRecord) -> PyResult<()> {
        let evaluator = &mut self.evaluator;
        py.detach(|| evaluator.add(record)).map_err(py_err)
    }

    /// The report.
    fn finish(self, py: Python<'_>) -> PyResult<Report> {
        let evaluator = self.evaluator;
        py.detach(|| evaluator.finish()).map_err(py_err)
    }
}

/// Scores interchange records (the format of docs/metrics.md, "Input") and returns the
/// report: the dict that `json.load` gives for `d3g eval --json` on the same records.
///
/// `records` is an iterable of dicts `{"image_id", "subset"?, "gt": {"boxes", "labels",
/// "graph"}, "pred": {"boxes", "labels", "scores", "graph"}}`, or the `Records` that
/// `load_jsonl` read (checked and scored in parallel, errors naming the file and the line,
/// as `evaluate_jsonl` on that file). Wherever the format has a
/// list or a number, a numpy array or scalar of any int, float or bool dtype is accepted
/// (boxes (N, 4), labels (N,), scores (N,), graphs (N, N)): in the labels and the GT graph
/// a whole-number float or a boolean of an array counts as that integer.
///
/// `protocol` ("d3g" or "clean"), `score_thresh`, `classless` and `rank_by_edge_prob` are
/// the options `--protocol`, `--score-thresh`, `--classless` and `--rank-by-edge-prob` of
/// `d3g eval`.
///
/// Raises `ValueError` for an invalid setting, a record that does not parse or does not
/// pass the checks, a repeated `image_id`, or no record at all, with the message `d3g eval`
/// prints for the same input, where records are numbered `record <n>` from 1
/// (`record 3: image "x": field `pred.scores[0]`: is NaN`).
#[pyfunction]
#[pyo3(signature = (records, protocol = "d3g", score_thresh = 0.5, classless = false, rank_by_edge_prob = false))]
fn evaluate(
    py: Python<'_>,
    records: &Bound<'_, PyAny>,
    protocol: &str,
    score_thresh: f64,
    classless: bool,
    rank_by_edge_prob: bool,
) -> PyResult<Py<PyAny>> {
    let cfg = eval_config(protocol, score_thresh, classless, rank_by_edge_prob)?;
    if let Ok(loaded) = records.cast::<Records>() {
        let loaded = &loaded.get().records;
        let report = py.detach(|| loaded.evaluate(&cfg)).map_err(py_err)?;
        return report_to_py(py, &report);
    }
    let mut scorer = Scorer::new(cfg);
    for obj in records.try_iter()? {
        let record: ImageRecord = scorer.parse(&obj?)?;
        scorer.add(py, &record)?;
    }
    let report = scorer.finish(py)?;
    report_to_py(py, &report)
}

/// Scores an interchange JSON Lines file, exactly as `d3g eval --input PATH`, and returns
/// the report: the dict that `json.load` gives for `d3g eval --json` on that file.
///
/// `path` is a `str` or an `os.PathLike`. The options are those of `evaluate`. Raises
/// `ValueError` with the message `d3g eval` prints (it names the file, the line and the
/// field), and `OSError` (`FileNotFoundError`, ...) when the file cannot be read.
#[pyfunction]
#[pyo3(signature = (path, protocol = "d3g", score_thresh = 0.5, classless = false, rank_by_edge_prob = false))]
fn evaluate_jsonl(
    py: Python<'_>,
    path: PathBuf,
    protocol: &str,
    score_thresh: f64,
    classless: bool,
    rank_by_edge_prob: bool,
) -> PyResult<Py<PyAny>> {
    let cfg = eval_config(protocol, score_thresh, classless, rank_by_edge_prob)?;
    let report = py
        .detach(|| d3g_metrics::evaluate_jsonl(&path, &cfg))
        .map_err(py_err)?;
    report_to_py(py, &report)
}

/// The records of an interchange JSON Lines file, parsed and kept in Rust: what
/// `load_jsonl` returns and `evaluate` scores. Immutable.
#[pyclass(module = "d3g_metrics", name = "Records", frozen)]
struct Records {
    records: JsonlRecords,
}

#[pymethods]
impl Records {
    /// Number of records.
    fn __len__(&self) -> usize {
        self.records.len()
    }

    /// The file they were read from.
    #[getter]
    fn path(&self) -> PathBuf {
        self.records.path().to_path_buf()
    }

    /// The file and the number of records.
    fn __repr__(&self) -> String {
        format!(
            "<d3g_metrics.Records: {} records of {}>",
            self.records.len(),
            self.records.path().display()
        )
    }
}

/// Reads and parses an interchange JSON Lines file (lines in parallel, blank lines
/// skipped) into `Records`, without checking or scoring them: `evaluate(records)` then
/// returns what `evaluate_jsonl(path)` returns. Raises `ValueError` for a line that is not
/// a valid JSON record or a file without records, and `OSError` when the file cannot be
/// read, with the messages of `d3g eval`.
#[pyfunction]
fn load_jsonl(py: Python<'_>, path: PathBuf) -> PyResult<Records> {
    let records = py
        .detach(|| d3g_metrics::read_jsonl(&path))
        .map_err(py_err)?;
    Ok(Records { records })
}

/// Where an `Evaluator` stands.
enum State {
    /// Taking records.
    Open(Box<Scorer>),
    /// `summary()` was called: the report and the number of images.
    Finished {
        /// The report.
        report: Box<Report>,
        /// Images scored.
        images: usize,
    },
    /// `summary()` failed after the Rust evaluator was consumed.
    Failed,
}

/// Scores records one at a time (`add`) and returns the report (`summary`), with the
/// numbers `evaluate` gives for the same records in the same order.
///
/// The options are those of `evaluate`; an invalid one raises `ValueError` here. Only what
/// the dataset-level metrics need is kept between records (docs/metrics.md, "What the
/// evaluator keeps in memory"), plus the ids seen.
///
/// `summary()` ends the evaluation: later calls return the same report, and `add` raises
/// `RuntimeError`.
#[pyclass(module = "d3g_metrics", name = "Evaluator")]
struct Evaluator {
    cfg: EvalConfig,
    state: State,
}

#[pymethods]
impl Evaluator {
    #[new]
    #[pyo3(signature = (protocol = "d3g", score_thresh = 0.5, classless = false, rank_by_edge_prob = false))]
    fn new(
        protocol: &str,
        score_thresh: f64,
        classless: bool,
        rank_by_edge_prob: bool,
    ) -> PyResult<Self> {
        let cfg = eval_config(protocol, score_thresh, classless, rank_by_edge_prob)?;
        Ok(Self {
            state: State::Open(Box::new(Scorer::new(cfg.clone()))),
            cfg,
        })
    }

    /// Checks and scores one image: `gt` is `{"boxes", "labels", "graph"}`, `pred` is
    /// `{"boxes", "labels", "scores", "graph"}`, in the forms `evaluate` accepts; `subset`
    /// names the image's group ("easy", "hard", ...), or None.
    ///
    /// Raises `ValueError` as `evaluate` does (a record that does not parse, fails a check
    /// or repeats an `image_id`), naming it `record <n>` where n − 1 records were added; the
    /// refused record is not added. Raises `RuntimeError` after `summary()`.
    #[pyo3(signature = (image_id, gt, pred, subset = None))]
    fn add(
        &mut self,
        py: Python<'_>,
        image_id: String,
        gt: &Bound<'_, PyAny>,
        pred: &Bound<'_, PyAny>,
        subset: Option<String>,
    ) -> PyResult<()> {
        let State::Open(scorer) = &mut self.state else {
            return Err(PyRuntimeError::new_err(
                "the evaluation is over (summary() was called); use a new Evaluator",
            ));
        };
        let gt: GroundTruth = scorer.parse(gt)?;
        let pred: Prediction = scorer.parse(pred)?;
        let record = ImageRecord {
            image_id,
            subset,
            gt,
            pred,
        };
        scorer.add(py, &record)
    }

    /// The report of the images added: the dict that `evaluate` returns for them.
    ///
    /// Ends the evaluation: a second call returns the same report (a new dict), and `add`
    /// raises `RuntimeError` from then on. Raises `ValueError` when no image was added (the
    /// evaluator stays open).
    fn summary(&mut self, py: Python<'_>) -> PyResult<Py<PyAny>> {
        if let State::Open(scorer) = &self.state {
            if scorer.evaluator.is_empty() {
                return Err(py_err(MetricsError::NoImages));
            }
            let State::Open(scorer) = std::mem::replace(&mut self.state, State::Failed) else {
                unreachable!("the state was just matched as open");
            };
            let images = scorer.evaluator.len();
            let report = scorer.finish(py)?;
            self.state = State::Finished {
                report: Box::new(report),
                images,
            };
        }
        match &self.state {
            State::Finished { report, .. } => report_to_py(py, report),
            _ => Err(PyRuntimeError::new_err(
                "the evaluation failed in an earlier summary(); use a new Evaluator",
            )),
        }
    }

    /// Number of images added.
    fn __len__(&self) -> usize {
        match &self.state {
            State::Open(scorer) => scorer.evaluator.len(),
            State::Finished { images, .. } => *images,
            State::Failed => 0,
        }
    }

    /// The settings and the number of images, as a constructor call plus a comment.
    fn __repr__(&self) -> String {
        let py_bool = |b: bool| if b { "True" } else { "False" };
        format!(
            "Evaluator(protocol='{}', score_thresh={:?}, classless={}, rank_by_edge_prob={})  # {} images{}",
            self.cfg.protocol.as_str(),
            self.cfg.score_thresh,
            py_bool(self.cfg.classless),
            py_bool(self.cfg.rank_by_edge_prob),
            self.__len__(),
            if matches!(self.state, State::Open(_)) { "" } else { ", finished" },
        )
    }
}

/// The D3G relationship-reasoning metrics (COCO and PascalVOC mAP, AP_rel, phrase AP, R@50,
/// OR, OP, IA, relation quality, class confusion), computed by the Rust crate d3g-metrics:
/// the numbers of `d3g eval`. `evaluate` scores records given as Python objects (numpy
/// arrays accepted) or read by `load_jsonl`, `evaluate_jsonl` an interchange JSON Lines
/// file, and `Evaluator` records one at a time. Reports are the dicts of `d3g eval --json`.
#[pymodule(name = "d3g_metrics")]
mod d3g_metrics_py {
    #[pymodule_export]
    use super::{evaluate, evaluate_jsonl, load_jsonl, Evaluator, Records};
    #[pymodule_export]
    use crate::parse_hooks::{_parse_json, _parse_object};

    /// Adds `__version__`, the crate version.
    #[pymodule_init]
    fn init(m: &pyo3::Bound<'_, pyo3::types::PyModule>) -> pyo3::PyResult<()> {
        use pyo3::types::PyModuleMethods;
        m.add("__version__", env!("CARGO_PKG_VERSION"))
    }
}
