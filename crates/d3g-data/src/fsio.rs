//! Atomic file writes: write `path.tmp`, fsync, rename over `path`. On any error the
//! temporary file is removed, so a failed write leaves the old file and nothing else.

use std::io::Write;
use std::path::{Path, PathBuf};

use crate::error::{DataError, Result};

/// Writes `bytes` to `path` atomically: readers see the old file or the whole new one.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let mut tmp: PathBuf = path.as_os_str().to_owned().into();
    tmp.as_mut_os_string().push(".tmp");
    if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent).map_err(|e| DataError::io(parent, e))?;
    }
    let mut file = std::fs::File::create(&tmp).map_err(|e| DataError::io(&tmp, e))?;
    let written = file
        .write_all(bytes)
        .and_then(|()| file.sync_all())
        .map_err(|e| DataError::io(&tmp, e));
    drop(file);
    let result = written.and_then(|()| {
        std::fs::rename(&tmp, path).map_err(|e| DataError::Io {
            path: path.to_path_buf(),
            source: std::io::Error::new(
                e.kind(),
                format!("cannot rename {} into place: {e}", tmp.display()),
            ),
        })
    });
    if result.is_err() {
        // The temporary file is ours; a failed write must not leave it behind.
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn replaces_whole_file_and_leaves_no_tmp() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("sub/m.json");
        write_atomic(&p, b"first version").unwrap();
        write_atomic(&p, b"2nd").unwrap();
        assert_eq!(std::fs::read(&p).unwrap(), b"2nd");
        assert!(!dir.path().join("sub/m.json.tmp").exists());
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
        assert!(!dir.path().join("m.json.tmp").exists());
        assert_eq!(std::fs::read(p.join("keep")).unwrap(), b"x");
    }
}
