//! The error type of `d3g-model`.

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
    Config { field: String, reason: String },
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// A safetensors file is malformed or truncated.
    #[error("{path}: not a readable safetensors file: {reason}")]
    Safetensors { path: PathBuf, reason: String },
    /// A checkpoint does not match the model's parameters.
    #[error("{path}: checkpoint does not match the model:{details}")]
    StateDict { path: PathBuf, details: String },
    /// A tensor handed to the model has the wrong shape, or an index lies past its batch.
    #[error("invalid input {what}: {reason}")]
    Input { what: String, reason: String },
    /// A weights file holds NaN or infinite values.
    #[error("{path}: tensor {key} holds {count} non-finite values (NaN or infinity), the first at flat index {first}")]
    NonFiniteWeights {
        path: PathBuf,
        key: String,
        count: usize,
        first: usize,
    },
    /// The model produced NaN or infinite outputs (broken weights or input).
    #[error("the model's {output} hold {count} non-finite values (NaN or infinity) for image {index}: the weights or the input are broken")]
    NonFiniteOutput {
        output: String,
        index: usize,
        count: usize,
    },
}
