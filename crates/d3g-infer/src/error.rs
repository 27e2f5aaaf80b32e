//! The one error type of `d3g-infer`: every variant names the file or the input and the
//! problem.
//!
//! Variants that wrap a lower-level error expose it as their
//! [`source`](std::error::Error::source) and leave it out of their own message, so a caller
//! that prints the chain (`anyhow`'s `{:#}`) shows it once.

use std::path::PathBuf;

/// Everything that can go wrong while loading a model, predicting, rendering or evaluating.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum InferError {
    /// A file or folder could not be read, written, synced or renamed.
    #[error("{action} {}", path.display())]
    Io {
        /// What was being done (`"reading"`, `"renaming … to"`, …).
        action: String,
        /// The file or folder.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// A JSON file could not be parsed, or a value could not be serialised.
    #[error("parsing {}", path.display())]
    Json {
        /// The file.
        path: PathBuf,
        /// The parser's error.
        source: serde_json::Error,
    },
    /// An image could not be encoded.
    #[error("writing {}", path.display())]
    Image {
        /// The image file.
        path: PathBuf,
        /// The encoder's error.
        source: image::ImageError,
    },
    /// An input that does not fit the model (depth missing or of the wrong size, an RGB
    /// model given depth).
    #[error("{subject}: {problem}")]
    Input {
        /// The image, depth map or model file concerned.
        subject: String,
        /// What does not fit.
        problem: String,
    },
    /// Outputs that would replace an input or each other (the message names both).
    #[error("{0}")]
    OutputClash(String),
    /// An output that is the same file as an input or another output (`d3g_fsio`'s guard;
    /// the message names both files and their roles).
    #[error(transparent)]
    Clash(#[from] d3g_fsio::OutputClash),
    /// A split with no sample to evaluate.
    #[error("{}: the {split} split is empty", root.display())]
    EmptySplit {
        /// The manifest's data root.
        root: PathBuf,
        /// The split's name.
        split: &'static str,
    },
    /// An image record that the metrics refuse.
    #[error("scoring {image_id}")]
    Scoring {
        /// The image.
        image_id: String,
        /// The metrics crate's error.
        source: d3g_metrics::MetricsError,
    },
    /// A model error (weights files, non-finite outputs, tensor ops).
    #[error(transparent)]
    Model(#[from] d3g_model::ModelError),
    /// A data error (images, depth maps, manifests, samples).
    #[error(transparent)]
    Data(#[from] d3g_data::DataError),
    /// A metrics error.
    #[error(transparent)]
    Metrics(#[from] d3g_metrics::MetricsError),
    /// A tensor operation failed.
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
}

impl InferError {
    /// An I/O error of `path` while doing `action`.
    pub fn io(action: impl Into<String>, path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Self::Io {
            action: action.into(),
            path: path.into(),
            source,
        }
    }

    /// An input of `subject` that does not fit the model.
    pub fn input(subject: impl Into<String>, problem: impl Into<String>) -> Self {
        Self::Input {
            subject: subject.into(),
            problem: problem.into(),
        }
    }
}

/// `Result` with [`InferError`].
pub type Result<T, E = InferError> = std::result::Result<T, E>;

/// A failed write of `d3g_fsio`, as the [`InferError::Io`] it is.
impl From<d3g_fsio::WriteError> for InferError {
    fn from(e: d3g_fsio::WriteError) -> Self {
        InferError::Io {
            action: e.action,
            path: e.path,
            source: e.source,
        }
    }
}
