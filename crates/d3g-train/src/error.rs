//! The one error type of `d3g-train`: every variant names the file, setting or step and the
//! problem.
//!
//! Variants that wrap a lower-level error expose it as their
//! [`source`](std::error::Error::source) and leave it out of their own message, so a caller
//! that prints the chain (`anyhow`'s `{:#}`) shows it once.

use std::path::PathBuf;

/// Everything that can go wrong while configuring, running or resuming a training run.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum TrainError {
    /// A file or folder could not be read, written, created or removed.
    #[error("{action} {}", path.display())]
    Io {
        /// What was being done (`"reading"`, `"creating"`, …).
        action: String,
        /// The file or folder.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// A training setting out of its range, or an unknown preset.
    #[error("{0}")]
    Config(String),
    /// A JSON file of a run (`config.json`, `state.json`) that does not parse, or a value
    /// that cannot be serialised.
    #[error("parsing {}", path.display())]
    Json {
        /// The file.
        path: PathBuf,
        /// The parser's error.
        source: serde_json::Error,
    },
    /// A TOML configuration file that does not parse.
    #[error("{}: not valid TOML", path.display())]
    Toml {
        /// The file.
        path: PathBuf,
        /// The parser's error.
        source: toml::de::Error,
    },
    /// A configuration file that names a key, or an enumeration value, that does not exist
    /// where it stands.
    #[error("{}: unknown {what} `{name}` {place}: {hint}", path.display())]
    UnknownName {
        /// The file.
        path: PathBuf,
        /// `"key"` or `"value"`.
        what: &'static str,
        /// The name as written.
        name: String,
        /// Where: `in table [model.detr]`, `at the top level`, `for key dtype`.
        place: String,
        /// The known name nearest to it (edit distance) and every known name there:
        /// ``did you mean `num_queries`? (expected one of `backbone`, …)``.
        hint: String,
    },
    /// An error about the content of a file (a configuration, a state file).
    #[error("{}: {what}", path.display())]
    InFile {
        /// The file.
        path: PathBuf,
        /// What was wrong (`"invalid configuration"`, `"bad preset"`).
        what: &'static str,
        /// The error found in it.
        source: Box<TrainError>,
    },
    /// A run folder, checkpoint or data set that cannot be trained on or resumed.
    #[error("{}: {problem}", path.display())]
    Run {
        /// The folder or file.
        path: PathBuf,
        /// What is wrong with it.
        problem: String,
    },
    /// An optimizer state file that does not fit the model.
    #[error("{}: {problem}", path.display())]
    OptimizerState {
        /// The `optim.safetensors` file.
        path: PathBuf,
        /// What does not fit.
        problem: String,
    },
    /// The loss or the gradient norm is not finite.
    #[error("{what} is {value}: training diverged (try a lower --lr)")]
    Diverged {
        /// `"loss"` or `"gradient norm"`.
        what: &'static str,
        /// The value.
        value: f64,
    },
    /// An error during one optimizer step.
    #[error("step {step}")]
    Step {
        /// The 1-based step.
        step: u64,
        /// What failed.
        source: Box<TrainError>,
    },
    /// A training sample that cannot be turned into a loss target.
    #[error("sample {id}")]
    Sample {
        /// The sample's image id.
        id: String,
        /// The loss crate's error.
        source: d3g_loss::LossError,
    },
    /// Samples of one batch that do not stack (inputs of different sizes or planes).
    #[error("{0}")]
    Batch(String),
    /// A replica thread panicked (a bug; the message went to stderr).
    #[error("a training replica panicked")]
    ReplicaPanicked,
    /// Another data-parallel worker stopped (its own error is reported by it), so this
    /// one cannot finish the step.
    #[error("another data-parallel worker stopped")]
    WorkerStopped,
    /// A data-parallel worker on a device failed.
    #[error("worker {rank} ({device})")]
    Worker {
        /// The worker's rank.
        rank: usize,
        /// Its device, as given (`cpu`, `cuda:1`).
        device: String,
        /// What failed.
        source: Box<TrainError>,
    },
    /// A collective operation (NCCL) failed.
    #[error("all-reduce: {0}")]
    Collective(String),
    /// A replica's thread pool could not be started.
    #[error("starting a replica thread pool")]
    ThreadPool(#[source] rayon::ThreadPoolBuildError),
    /// Evaluating the trained model; boxed, as it is large.
    #[error(transparent)]
    Infer(Box<d3g_infer::InferError>),
    /// An output that is the same file as an input or another output (`d3g_fsio`'s guard;
    /// the message names both files and their roles).
    #[error(transparent)]
    Clash(#[from] d3g_fsio::OutputClash),
    /// A model error (building, weights files).
    #[error(transparent)]
    Model(#[from] d3g_model::ModelError),
    /// A loss error.
    #[error(transparent)]
    Loss(#[from] d3g_loss::LossError),
    /// A data error (manifests, samples, the synthetic generator).
    #[error(transparent)]
    Data(#[from] d3g_data::DataError),
    /// A metrics error.
    #[error(transparent)]
    Metrics(#[from] d3g_metrics::MetricsError),
    /// A tensor operation failed.
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
}

impl From<d3g_infer::InferError> for TrainError {
    fn from(e: d3g_infer::InferError) -> Self {
        Self::Infer(Box::new(e))
    }
}

/// A failed or refused write of `d3g_fsio`, with its action, file and OS error as they are.
impl From<d3g_fsio::WriteError> for TrainError {
    fn from(e: d3g_fsio::WriteError) -> Self {
        Self::Io {
            action: e.action,
            path: e.path,
            source: e.source,
        }
    }
}

impl TrainError {
    /// An I/O error of `path` while doing `action`.
    pub fn io(action: impl Into<String>, path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Self::Io {
            action: action.into(),
            path: path.into(),
            source,
        }
    }

    /// A problem with the run folder, checkpoint or data at `path`.
    pub fn run(path: impl Into<PathBuf>, problem: impl Into<String>) -> Self {
        Self::Run {
            path: path.into(),
            problem: problem.into(),
        }
    }

    /// `self`, found in the file `path` while checking `what`.
    pub fn in_file(self, path: impl Into<PathBuf>, what: &'static str) -> Self {
        Self::InFile {
            path: path.into(),
            what,
            source: Box::new(self),
        }
    }
}

/// `Result` with [`TrainError`].
pub type Result<T, E = TrainError> = std::result::Result<T, E>;
