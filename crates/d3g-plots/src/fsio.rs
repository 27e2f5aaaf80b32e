//! The one write helper of the crate, through `d3g_fsio`: a fresh temporary file beside the
//! picture (never an existing name), fsync, rename. A reader sees the old picture or the
//! whole new one, and a failed write leaves no temporary file behind.

use std::path::Path;

use crate::error::Result;

/// Writes `bytes` to `path` atomically; creates the parent folder if it is missing.
pub(crate) fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    d3g_fsio::create_parent(path)?;
    Ok(d3g_fsio::write_atomic(path, bytes)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::fs;

    use d3g_testkit::file_names as names;

    #[test]
    fn replaces_the_file_and_leaves_no_temporary() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("sub/a.png");
        write_atomic(&path, b"one").unwrap();
        write_atomic(&path, b"two").unwrap();
        assert_eq!(fs::read(&path).unwrap(), b"two");
        assert_eq!(names(path.parent().unwrap()), ["a.png"]);
    }

    #[test]
    fn a_failed_write_names_the_file() {
        let dir = tempfile::tempdir().unwrap();
        // The target is a folder: the rename fails and the temporary file goes away.
        let path = dir.path().join("taken");
        fs::create_dir_all(path.join("inner")).unwrap();
        let err = write_atomic(&path, b"x").unwrap_err().to_string();
        assert!(err.contains("taken"), "{err}");
        assert_eq!(names(dir.path()), ["taken"]);
    }

    /// A hard link where the temporary file used to be (`<name>.tmp`) is not written
    /// through.
    #[cfg(unix)]
    #[test]
    fn a_link_at_the_old_temporary_name_is_not_written_through() {
        let dir = tempfile::tempdir().unwrap();
        let kept = dir.path().join("kept.svg");
        fs::write(&kept, b"<svg>mine</svg>").unwrap();
        fs::hard_link(&kept, dir.path().join("pr_map50.svg.tmp")).unwrap();
        write_atomic(&dir.path().join("pr_map50.svg"), b"<svg/>").unwrap();
        assert_eq!(fs::read(&kept).unwrap(), b"<svg>mine</svg>");
    }
}
