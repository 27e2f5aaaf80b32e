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
}
