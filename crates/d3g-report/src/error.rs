//! The error type of `d3g-report`.

use std::path::PathBuf;

/// Result alias of this crate.
pub type Result<T> = std::result::Result<T, ReportError>;

/// Everything that can go wrong while reading results or writing a comparison. Every
/// variant names the file.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ReportError {
    /// A file could not be read. The message is the path; the OS error is the source.
    #[error("{}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// What the operating system reported.
        #[source]
        source: std::io::Error,
    },
    /// A file is not what it should be (not JSON, or JSON of another shape).
    #[error("{}: {reason}", path.display())]
    Format {
        /// The file.
        path: PathBuf,
        /// What is wrong, with the line where it applies.
        reason: String,
    },
    /// A run folder has no evaluation report.
    #[error(
        "{}: the run folder has no report.json (its final test evaluation has not run: \
         finish it with `d3g train --resume`, or score it with `d3g eval --checkpoint … --json`)",
        path.display()
    )]
    NoReport {
        /// The run folder.
        path: PathBuf,
    },
    /// Two models were not scored the same way, or not on the same data.
    #[error(
        "{} and {} cannot be compared: {what}",
        first.display(),
        other.display()
    )]
    NotComparable {
        /// The first model's source.
        first: PathBuf,
        /// The one that differs.
        other: PathBuf,
        /// What differs, with both values.
        what: String,
    },
    /// Nothing to compare.
    #[error("no model to compare")]
    Empty,
    /// The names given do not fit the models.
    #[error("{given} names for {models} models: give one per model, in order")]
    Names {
        /// Names given.
        given: usize,
        /// Models given.
        models: usize,
    },
    /// An output could not be written.
    #[error(transparent)]
    Write(#[from] d3g_fsio::WriteError),
    /// The chart could not be drawn or written.
    #[error(transparent)]
    Plot(#[from] d3g_plots::PlotError),
}
