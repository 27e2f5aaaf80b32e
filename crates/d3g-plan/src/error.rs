//! The one error type of the crate.
//!
//! A variant that wraps a lower-level error (`Read`) exposes it as its
//! [`source`](std::error::Error::source) and leaves it out of its own message, so a caller
//! that prints the chain (`anyhow`'s `{:#}`) shows it once.

/// Errors of planning on user-supplied predictions.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum PlanError {
    /// `--target` names no kept object.
    #[error("unknown target id {target}: the kept objects are {kept:?}")]
    UnknownTarget {
        /// The requested id.
        target: usize,
        /// Ids that pass the score threshold.
        kept: Vec<usize>,
    },
    /// The prediction's edge matrix does not match its object list.
    #[error("edge_probs is {rows}×{cols:?} but there are {objects} objects")]
    RaggedGraph {
        /// Rows present.
        rows: usize,
        /// Length of each row.
        cols: Vec<usize>,
        /// Number of objects.
        objects: usize,
    },
    /// A probability is NaN or outside [0, 1].
    #[error("edge_probs[{row}][{col}] = {value} is not a probability")]
    BadProbability {
        /// Row (blocked object).
        row: usize,
        /// Column (blocker).
        col: usize,
        /// The value found.
        value: f64,
    },
    /// An object's score is NaN or outside [0, 1].
    #[error("objects[{object}].score = {value} is not a score in [0, 1]")]
    BadScore {
        /// The object id.
        object: usize,
        /// The value found.
        value: f64,
    },
    /// A listed edge's probability is NaN or outside [0, 1].
    #[error("edges[{index}].prob = {value} is not a probability")]
    BadEdgeProbability {
        /// Position in `edges`.
        index: usize,
        /// The value found.
        value: f64,
    },
    /// A threshold is NaN or out of its range (scores: [0, 1]; edges: (0, 1], since at 0
    /// every pair would be an edge).
    #[error("{name} = {value} is not a threshold in {range}")]
    BadThreshold {
        /// `score_thresh` or `edge_thresh`.
        name: &'static str,
        /// The value found.
        value: f64,
        /// The allowed range, as text.
        range: &'static str,
    },
    /// A prediction file could not be read.
    #[error("{}: cannot read the prediction file", .path.display())]
    Read {
        /// The file.
        path: std::path::PathBuf,
        /// What the OS said.
        #[source]
        source: std::io::Error,
    },
    /// A prediction file is not valid JSON of the prediction format, or its parts do not
    /// fit together.
    #[error("{}: {problem}", .path.display())]
    Format {
        /// The file.
        path: std::path::PathBuf,
        /// What is wrong (serde's message names line and column).
        problem: String,
    },
}
