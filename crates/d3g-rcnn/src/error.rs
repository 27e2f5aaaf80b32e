//! The error type of d3g-rcnn.

/// What can go wrong in this crate's operations.
#[derive(Debug, thiserror::Error)]
pub enum RcnnError {
    /// Two inputs that must have one entry per box have different lengths.
    #[error("length mismatch: {what} has {got} entries, expected {expected}")]
    LengthMismatch {
        /// Which input.
        what: &'static str,
        /// Its length.
        got: usize,
        /// The length it should have.
        expected: usize,
    },
    /// A box coordinate, a score or a logit is NaN.
    #[error("{what} {index} is NaN")]
    NaN {
        /// `"box"`, `"score"` or `"logit row"`.
        what: &'static str,
        /// The index of the box (or of the logit row).
        index: usize,
    },
    /// An input tensor has the wrong rank or shape.
    #[error("bad shape: {0}")]
    Shape(String),
    /// A ROI's batch index is not an integer in `0..N`, or one of its coordinates is not finite.
    #[error("ROI {index}: {reason}")]
    BadRoi {
        /// The row of the ROI.
        index: usize,
        /// What is wrong with it.
        reason: String,
    },
    /// An invalid parameter (output size, scale).
    #[error("bad parameter: {0}")]
    Param(String),
    /// A relation graph is not square or has an entry other than 0 or 1.
    #[error("bad graph: {0}")]
    BadGraph(String),
    /// More objects than a pair utility accepts.
    #[error("{n} objects, more than the limit of {max}")]
    TooManyObjects {
        /// The object count asked for.
        n: usize,
        /// The limit ([`crate::pairs::MAX_OBJECTS`]).
        max: usize,
    },
    /// A relation label is not 0, 1 or 2.
    #[error("relation label {index} is {value}, expected 0, 1 or 2")]
    BadLabel {
        /// The index of the label.
        index: usize,
        /// Its value.
        value: u8,
    },
    /// An invalid configuration field.
    #[error("invalid config: {field}: {reason}")]
    Config {
        /// The field, as a path (`backbone.blocks[2]`).
        field: String,
        /// What is wrong with it.
        reason: String,
    },
    /// Loading weights failed (the message names the file and the keys).
    #[error(transparent)]
    Model(#[from] d3g_model::ModelError),
    /// A model file or its card cannot be read, written or used.
    #[error("{}: {problem}", path.display())]
    File {
        /// The file.
        path: std::path::PathBuf,
        /// What is wrong.
        problem: String,
    },
    /// A candle operation failed.
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
}

/// The result type of this crate.
pub type Result<T> = std::result::Result<T, RcnnError>;
