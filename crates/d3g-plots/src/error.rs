//! The one error type of the crate; every variant names the file it is about.
//!
//! Variants that wrap a lower-level error (`Io`, `Encode`) expose it as their
//! [`source`](std::error::Error::source) and leave it out of their own message, so a caller
//! that prints the chain (`anyhow`'s `{:#}`) shows it once.

use std::path::{Path, PathBuf};

/// What can go wrong while drawing or writing a picture.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum PlotError {
    /// A file or folder could not be read, created or written.
    #[error("{action} {}", path.display())]
    Io {
        /// What was being done ("reading", "creating", "writing", ...).
        action: &'static str,
        /// The file or folder.
        path: PathBuf,
        /// The cause.
        #[source]
        source: std::io::Error,
    },
    /// A picture could not be written (`d3g_fsio`); the message names it.
    #[error(transparent)]
    Write(#[from] d3g_fsio::WriteError),
    /// A line of a metrics log is not what the trainer writes.
    #[error("{} line {line}: {problem}", path.display())]
    Parse {
        /// The log.
        path: PathBuf,
        /// Line number, counting from 1.
        line: usize,
        /// What is wrong with it.
        problem: String,
    },
    /// The chart library refused to draw.
    #[error("drawing {}: {message}", path.display())]
    Draw {
        /// The picture being drawn.
        path: PathBuf,
        /// The library's message.
        message: String,
    },
    /// The drawn picture could not be encoded as PNG.
    #[error("encoding {} as PNG", path.display())]
    Encode {
        /// The picture.
        path: PathBuf,
        /// The cause.
        #[source]
        source: image::ImageError,
    },
}

impl PlotError {
    pub(crate) fn io(action: &'static str, path: &Path, source: std::io::Error) -> Self {
        PlotError::Io {
            action,
            path: path.to_path_buf(),
            source,
        }
    }
}

/// The crate's result type.
pub type Result<T, E = PlotError> = std::result::Result<T, E>;
