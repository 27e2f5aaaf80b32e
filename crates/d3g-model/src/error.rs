//! The error type of `d3g-model`.
//!
//! A variant that wraps a lower-level error (`Io`, `Json`, `Card`) exposes it as its
//! [`source`](std::error::Error::source) and leaves it out of its own message, so a caller
//! that prints the chain (`anyhow`'s `{:#}`) shows it once.

use std::path::PathBuf;

/// Result alias of this crate.
pub type Result<T> = std::result::Result<T, ModelError>;

/// Everything that can go wrong while building, loading or running the model.
///
/// Variants are appended, never renamed, so that downstream `match`es stay valid.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ModelError {
    /// A tensor operation failed.
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    /// A configuration value breaks a rule.
    #[error("invalid config: {field}: {reason}")]
    Config {
        /// The offending field, as a path into the config (`graph.hidden_dim`).
        field: String,
        /// The rule it breaks, with the value found.
        reason: String,
    },
    /// A file could not be read or written. The message is the path; the OS error is the
    /// source.
    #[error("{}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// What the operating system reported.
        #[source]
        source: std::io::Error,
    },
    /// A file could not be written (`d3g_fsio`); the message names it.
    #[error(transparent)]
    Write(#[from] d3g_fsio::WriteError),
    /// A safetensors file is malformed or truncated.
    #[error("{path}: not a readable safetensors file: {reason}")]
    Safetensors {
        /// The file.
        path: PathBuf,
        /// What is wrong with it (the parser's message, or a missing or mis-shaped tensor).
        reason: String,
    },
    /// A checkpoint does not match the model's parameters.
    #[error("{path}: checkpoint does not match the model:{details}")]
    StateDict {
        /// The checkpoint.
        path: PathBuf,
        /// Every difference found, each on its own line and naming the key.
        details: String,
    },
    /// A tensor handed to the model has the wrong shape, or an index lies past its batch.
    #[error("invalid input {what}: {reason}")]
    Input {
        /// The input (`hs`, `pair boxes`, `postprocess index`).
        what: String,
        /// What is wrong with it, with the shape or value found.
        reason: String,
    },
    /// A weights file holds NaN or infinite values.
    #[error("{path}: tensor {key} holds {count} non-finite values (NaN or infinity), the first at flat index {first}")]
    NonFiniteWeights {
        /// The weights file.
        path: PathBuf,
        /// The state-dict key of the tensor.
        key: String,
        /// How many of its values are NaN or infinite.
        count: usize,
        /// Flat (row-major) index of the first one.
        first: usize,
    },
    /// The model produced NaN or infinite outputs (broken weights or input).
    #[error("the model's {output} hold {count} non-finite values (NaN or infinity) for image {index}: the weights or the input are broken")]
    NonFiniteOutput {
        /// Which output (`class logits`, `boxes`, `graph logits`).
        output: String,
        /// The image's index in the batch.
        index: usize,
        /// How many of its values are NaN or infinite.
        count: usize,
    },
    /// A JSON file (a model card) could not be parsed, or a value could not be serialised.
    #[error("parsing {}", path.display())]
    Json {
        /// The file.
        path: PathBuf,
        /// The parser's error.
        source: serde_json::Error,
    },
    /// A model file, card or checkpoint folder is missing or unusable.
    #[error("{}: {problem}", path.display())]
    Checkpoint {
        /// The file or folder.
        path: PathBuf,
        /// What is wrong with it.
        problem: String,
    },
    /// A model card whose configuration the model refuses.
    #[error("{}: {what}", path.display())]
    Card {
        /// The card (`.json` beside the weights).
        path: PathBuf,
        /// `"invalid model configuration"` or `"cannot build the model"`.
        what: &'static str,
        /// Why the configuration is refused.
        source: Box<ModelError>,
    },
}

impl ModelError {
    /// A failed read or write of `path`.
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Self::Io {
            path: path.into(),
            source,
        }
    }

    /// A problem with the checkpoint file or folder `path`.
    pub(crate) fn checkpoint(path: impl Into<PathBuf>, problem: impl Into<String>) -> Self {
        Self::Checkpoint {
            path: path.into(),
            problem: problem.into(),
        }
    }
}
