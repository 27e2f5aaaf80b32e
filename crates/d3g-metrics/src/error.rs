//! The one error type of `d3g-metrics`: every variant names where the problem is (file and
//! line, or record number) and which field is wrong.
//!
//! A variant that wraps a lower-level error (`Io`) exposes it as its
//! [`source`](std::error::Error::source) and leaves it out of its own message, so a caller
//! that prints the chain (`anyhow`'s `{:#}`) shows it once.

use std::path::PathBuf;

/// Everything that can go wrong while scoring predictions.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum MetricsError {
    /// The input file could not be opened or read. The OS error is the source.
    #[error("cannot read {path}")]
    Io {
        /// The file.
        path: PathBuf,
        /// What the operating system said.
        source: std::io::Error,
    },
    /// The input file holds no image record (empty, or only blank lines).
    #[error("{path}: no image record (the file is empty)")]
    EmptyFile {
        /// The file.
        path: PathBuf,
    },
    /// `Evaluator::finish` was called before any record was added.
    #[error("no image record was given to the evaluator")]
    NoImages,
    /// A line is not a valid JSON image record.
    #[error("{location}: malformed JSON record: {message}")]
    Json {
        /// `"<file> line <n>"`.
        location: String,
        /// The parser's message.
        message: String,
    },
    /// A record parsed but one of its fields is inconsistent or out of range.
    #[error("{location}: image {image_id:?}: field `{field}`: {problem}")]
    InvalidRecord {
        /// `"<file> line <n>"`, or `"record <n>"` when records come through `Evaluator::add`.
        location: String,
        /// The record's `image_id`.
        image_id: String,
        /// The offending field, e.g. `pred.scores[3]`.
        field: String,
        /// What is wrong with it.
        problem: String,
    },
    /// Two lines of a JSONL file share an `image_id`: scoring both would count one image
    /// twice.
    #[error("{location}: image {image_id:?}: duplicate `image_id`, first given at {first}")]
    DuplicateImage {
        /// `"<file> line <n>"` of the second record.
        location: String,
        /// The repeated id.
        image_id: String,
        /// `"<file> line <n>"` of the first record with that id.
        first: String,
    },
    /// An `EvalConfig` setting is out of range or not allowed with the chosen protocol.
    #[error("invalid evaluation setting `{field}`: {problem}")]
    Config {
        /// The setting.
        field: &'static str,
        /// What is wrong with it.
        problem: String,
    },
    /// A protocol name other than `d3g` or `clean`.
    #[error("unknown protocol {given:?} (expected \"d3g\" or \"clean\")")]
    UnknownProtocol {
        /// The name that was given.
        given: String,
    },
}

/// A problem with one field of a record, before it is placed (file, line) by the caller.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FieldError {
    /// The offending field, e.g. `gt.graph[2]`.
    pub field: String,
    /// What is wrong with it.
    pub problem: String,
}

impl FieldError {
    pub(crate) fn new(field: impl Into<String>, problem: impl Into<String>) -> Self {
        Self {
            field: field.into(),
            problem: problem.into(),
        }
    }
}
