//! The crate's file writes, through `d3g_fsio`: a file is replaced through a fresh
//! temporary file beside it (never an existing name), fsynced and renamed into place; on
//! any error the temporary file is removed, so a failed write leaves the old file and
//! nothing else.

use std::path::Path;

use crate::error::Result;

/// Writes `bytes` to `path` atomically (creating its folder): readers see the old file or
/// the whole new one.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    d3g_fsio::create_parent(path)?;
    Ok(d3g_fsio::write_atomic(path, bytes)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    use d3g_testkit::file_names as names;

    #[test]
    fn replaces_whole_file_and_leaves_no_tmp() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("sub/m.json");
        write_atomic(&p, b"first version").unwrap();
        write_atomic(&p, b"2nd").unwrap();
        assert_eq!(std::fs::read(&p).unwrap(), b"2nd");
        assert_eq!(names(&dir.path().join("sub")), ["m.json"]);
    }

    #[test]
    fn failed_rename_names_the_target_and_removes_the_tmp() {
        let dir = tempfile::tempdir().unwrap();
        // A non-empty folder cannot be replaced by a file.
        let p = dir.path().join("m.json");
        std::fs::create_dir(&p).unwrap();
        std::fs::write(p.join("keep"), b"x").unwrap();
        let err = write_atomic(&p, b"data").unwrap_err().to_string();
        assert!(err.contains("m.json"), "{err}");
        assert_eq!(names(dir.path()), ["m.json"]);
        assert_eq!(std::fs::read(p.join("keep")).unwrap(), b"x");
    }

    /// A hard link placed where a temporary file used to be written (`<name>.tmp`) is not
    /// written through: the file it links to keeps its content.
    #[cfg(unix)]
    #[test]
    fn a_link_at_the_old_temporary_name_is_not_written_through() {
        let dir = tempfile::tempdir().unwrap();
        let kept = dir.path().join("kept.json");
        std::fs::write(&kept, b"the user's file").unwrap();
        std::fs::hard_link(&kept, dir.path().join("m.json.tmp")).unwrap();
        write_atomic(&dir.path().join("m.json"), b"manifest").unwrap();
        assert_eq!(std::fs::read(&kept).unwrap(), b"the user's file");
        assert_eq!(
            std::fs::read(dir.path().join("m.json")).unwrap(),
            b"manifest"
        );
    }
}
