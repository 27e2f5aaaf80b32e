//! The one error type of `d3g-data`: every variant names the file (or record) and the problem.
//!
//! Variants that wrap a lower-level error (`Io`, `Image`) expose it as their
//! [`source`](std::error::Error::source) and leave it out of their own message, so a caller
//! that prints the chain (`anyhow`'s `{:#}`, [`chain`]) shows it once.

use std::path::PathBuf;

/// Everything that can go wrong while reading, building, generating or loading data.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum DataError {
    /// A file or folder could not be read or written. The message is the path; the OS error
    /// is the source.
    #[error("{}", path.display())]
    Io {
        /// The file or folder.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// A file that a view needs is not there.
    #[error("{}: missing {what}", path.display())]
    Missing {
        /// The path that was expected.
        path: PathBuf,
        /// What the file would have held.
        what: &'static str,
    },
    /// An image could not be decoded or encoded. The decoder's error is the source.
    #[error("{}: image error", path.display())]
    Image {
        /// The image file.
        path: PathBuf,
        /// The decoder's error.
        source: image::ImageError,
    },
    /// An `.npz` archive or one of its arrays is unreadable.
    #[error("{}: {problem}", path.display())]
    Npz {
        /// The archive.
        path: PathBuf,
        /// What is wrong with it.
        problem: String,
    },
    /// An `.npz` archive lacks an array the reader needs.
    #[error("{}: no array `{key}` (arrays present: {present})", path.display())]
    NpzKey {
        /// The archive.
        path: PathBuf,
        /// The missing key.
        key: String,
        /// The keys that are there, comma separated.
        present: String,
    },
    /// A malformed line of an order-matrix CSV.
    #[error("{}: line {line}: {problem}", path.display())]
    Csv {
        /// The CSV file.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// What is wrong with it.
        problem: String,
    },
    /// An order JSON that does not follow the MetaGraspNetV2 schema.
    #[error("{}: {problem}", path.display())]
    Json {
        /// The JSON file.
        path: PathBuf,
        /// What is wrong with it.
        problem: String,
    },
    /// A VMRD annotation (VOC XML) that is not well-formed or does not follow the VMRD
    /// schema: a missing or malformed field, a duplicate `index`, a `father` / `children`
    /// entry that names no object of the image.
    #[error("{}: {problem}", path.display())]
    Xml {
        /// The annotation file.
        path: PathBuf,
        /// What is wrong with it (with the line and column for XML syntax errors).
        problem: String,
    },
    /// A VMRD object whose class name is not one of the 31 VMRD classes.
    #[error("{}: {object}: unknown class `{name}` (not one of the 31 VMRD classes)", path.display())]
    UnknownClass {
        /// The annotation file.
        path: PathBuf,
        /// Which object (position in the file and its `index`).
        object: String,
        /// The name as written.
        name: String,
    },
    /// A VMRD split list (`ImageSets/Main/*.txt`) entry that cannot be used.
    #[error("{}: {problem}", path.display())]
    SplitList {
        /// The list file.
        path: PathBuf,
        /// What is wrong with the entry.
        problem: String,
    },
    /// Two files of one view disagree on a size.
    #[error("{}: {problem}", path.display())]
    SizeMismatch {
        /// The file that does not fit the others.
        path: PathBuf,
        /// Which sizes differ.
        problem: String,
    },
    /// The dependency graph has a cycle, so it is not a valid pick order.
    #[error("{}: the dependency graph has a cycle: {cycle}", path.display())]
    Cycle {
        /// The order file (or VMRD annotation) the graph came from.
        path: PathBuf,
        /// The objects on the cycle, upper -> lower: e.g. `3 -> 5 -> 3` (1-based object ids;
        /// VMRD: `index 3 -> index 5 -> index 3`, the annotation's own ids).
        cycle: String,
    },
    /// A file that states a size above one of the limits of [`crate::limits`]; nothing
    /// was allocated for it.
    #[error("{}: {problem}", path.display())]
    TooLarge {
        /// The file.
        path: PathBuf,
        /// Which size, and the limit it exceeds (named, with its value).
        problem: String,
    },
    /// A manifest that cannot be used.
    #[error("{}: {problem}", path.display())]
    Manifest {
        /// The manifest file.
        path: PathBuf,
        /// What is wrong with it.
        problem: String,
    },
    /// A depth file that cannot be used (format, values).
    #[error("{}: {problem}", path.display())]
    Depth {
        /// The depth file.
        path: PathBuf,
        /// What is wrong with it.
        problem: String,
    },
    /// An output path that would overwrite a file this crate must not replace.
    #[error("{}: refusing to overwrite: {problem}", path.display())]
    Output {
        /// The output path.
        path: PathBuf,
        /// What the file is and why it is kept.
        problem: String,
    },
    /// A scene folder that the builder cannot use as a whole.
    #[error("{}: {problem}", path.display())]
    SceneFolder {
        /// The folder.
        path: PathBuf,
        /// What is wrong with it.
        problem: String,
    },
    /// A build in which no sample was usable.
    #[error("{}: no usable sample found: {problem}", root.display())]
    NoSamples {
        /// The dataset root.
        root: PathBuf,
        /// Why: the skip reasons, grouped by kind, with the first few in full.
        problem: String,
    },
    /// A configuration value out of range.
    #[error("invalid configuration: {problem}")]
    Config {
        /// Which value and why.
        problem: String,
    },
    /// A file could not be written (`d3g_fsio`); the message names it.
    #[error(transparent)]
    Write(#[from] d3g_fsio::WriteError),
    /// Outputs that would replace an input or each other; the message names both.
    #[error(transparent)]
    OutputClash(#[from] d3g_fsio::OutputClash),
    /// A dataset index past the end.
    #[error("sample index {index} out of range for a dataset of {len} samples")]
    Index {
        /// The index asked for.
        index: usize,
        /// The dataset length.
        len: usize,
    },
}

/// The message of `error` followed by those of its sources, joined by `": "`: the whole
/// story in one line, each part once (as `anyhow` prints with `{:#}`).
pub fn chain(error: &dyn std::error::Error) -> String {
    let mut out = error.to_string();
    let mut source = error.source();
    while let Some(cause) = source {
        out.push_str(": ");
        out.push_str(&cause.to_string());
        source = cause.source();
    }
    out
}

/// Shorthand for results of this crate.
pub type Result<T, E = DataError> = std::result::Result<T, E>;

impl DataError {
    /// Wraps an I/O error with the path it happened on.
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        DataError::Io {
            path: path.into(),
            source,
        }
    }

    /// A short machine-readable kind, used to group the builder's skipped-sample report.
    pub fn kind(&self) -> &'static str {
        match self {
            DataError::Io { .. } => "unreadable",
            DataError::Missing { .. } => "missing_file",
            DataError::Image { .. } => "corrupt_image",
            DataError::Npz { .. } | DataError::NpzKey { .. } => "bad_npz",
            DataError::Csv { .. } | DataError::Json { .. } => "bad_order",
            DataError::Xml { .. } => "bad_xml",
            DataError::UnknownClass { .. } => "unknown_class",
            DataError::SplitList { .. } => "bad_split_list",
            DataError::SizeMismatch { .. } => "size_mismatch",
            DataError::Cycle { .. } => "cycle",
            DataError::TooLarge { .. } => "too_large",
            DataError::Manifest { .. } => "bad_manifest",
            DataError::Depth { .. } => "bad_depth",
            DataError::Output { .. } => "refused_output",
            DataError::SceneFolder { .. } => "bad_scene_folder",
            DataError::NoSamples { .. } => "no_samples",
            DataError::Config { .. } => "config",
            DataError::Index { .. } => "index",
            DataError::Write(_) => "unwritable",
            DataError::OutputClash(_) => "refused_output",
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_wrapped_os_error_is_told_once() {
        let missing = std::path::Path::new("no/such/file.npz");
        let os = std::fs::read(missing).unwrap_err();
        let os_text = os.to_string();
        let err = DataError::io(missing, os);
        assert!(!err.to_string().contains(&os_text), "{err}");
        let told = chain(&err);
        assert_eq!(told, format!("no/such/file.npz: {os_text}"));
    }
}
