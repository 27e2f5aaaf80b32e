//! The crate's file writes and JSON reads, naming the file: writes go through
//! `d3g_fsio::write_atomic` (a fresh temporary file beside the target, fsynced and renamed
//! into place), their errors as [`InferError`]s.

use std::fs;
use std::path::Path;

use serde::{de::DeserializeOwned, Serialize};

use crate::error::{InferError, Result};

/// Writes `bytes` to `path` atomically (`d3g_fsio::write_atomic`).
pub fn write_bytes_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    Ok(d3g_fsio::write_atomic(path, bytes)?)
}

/// Writes `value` as pretty JSON to `path` atomically.
pub fn write_json_atomic<T: Serialize>(path: &Path, value: &T) -> Result<()> {
    let mut bytes = serde_json::to_vec_pretty(value).map_err(|source| InferError::Json {
        path: path.to_path_buf(),
        source,
    })?;
    bytes.push(b'\n');
    write_bytes_atomic(path, &bytes)
}

/// Reads and parses a JSON file, naming the file in every error.
pub fn read_json<T: DeserializeOwned>(path: &Path) -> Result<T> {
    let text = fs::read_to_string(path).map_err(|e| InferError::io("reading", path, e))?;
    serde_json::from_str(&text).map_err(|source| InferError::Json {
        path: path.to_path_buf(),
        source,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    use std::io::Write;

    use d3g_testkit::file_names as names;

    /// A writer's own failure, as `d3g_fsio::write_atomic_with` sees it.
    fn disk_full() -> d3g_fsio::WriteError {
        d3g_fsio::WriteError::new("writing", "disk", std::io::Error::other("disk full"))
    }

    #[test]
    fn atomic_write_replaces_and_leaves_no_tmp() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.json");
        write_json_atomic(&p, &vec![1, 2]).unwrap();
        write_json_atomic(&p, &vec![3]).unwrap();
        assert_eq!(read_json::<Vec<i32>>(&p).unwrap(), vec![3]);
        assert_eq!(names(dir.path()), ["a.json"]);
    }

    #[test]
    fn read_json_names_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("card.json");
        fs::write(&p, b"{not json").unwrap();
        let err = read_json::<Vec<i32>>(&p).unwrap_err().to_string();
        assert!(err.contains("card.json"), "{err}");
        let err = read_json::<Vec<i32>>(&dir.path().join("absent.json"))
            .unwrap_err()
            .to_string();
        assert!(err.contains("absent.json"), "{err}");
    }

    #[test]
    fn failed_write_keeps_the_old_file() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.txt");
        write_bytes_atomic(&p, b"good").unwrap();
        let err = d3g_fsio::write_atomic_with(&p, |_| Err(disk_full()));
        assert!(err.is_err());
        assert_eq!(fs::read(&p).unwrap(), b"good");
        assert_eq!(names(dir.path()), ["a.txt"]);
    }

    #[test]
    fn failed_rename_or_write_removes_the_tmp() {
        let dir = tempfile::tempdir().unwrap();
        // A non-empty folder cannot be replaced by a file: the rename fails.
        let p = dir.path().join("report.json");
        fs::create_dir(&p).unwrap();
        fs::write(p.join("inside"), b"x").unwrap();
        let err = write_json_atomic(&p, &vec![1]).unwrap_err().to_string();
        assert!(
            err.contains("renaming") && err.contains("report.json"),
            "{err}"
        );
        assert_eq!(names(dir.path()), ["report.json"]);
        assert_eq!(fs::read(p.join("inside")).unwrap(), b"x");

        // A writer that fails after writing part of the file.
        let q = dir.path().join("a.bin");
        let err = d3g_fsio::write_atomic_with(&q, |f| {
            f.write_all(b"half").unwrap();
            Err(disk_full())
        });
        assert!(err.is_err());
        assert!(!q.exists());
        assert_eq!(names(dir.path()), ["report.json"]);
    }

    /// A hard link where the temporary file used to be written (`<name>.tmp`), pointing at
    /// a model card, is not written through: the card keeps its bytes.
    #[cfg(unix)]
    #[test]
    fn a_link_at_the_old_temporary_name_is_not_written_through() {
        let dir = tempfile::tempdir().unwrap();
        let card = dir.path().join("m.json");
        fs::write(&card, b"{\"card\": 1}").unwrap();
        fs::hard_link(&card, dir.path().join("report.json.tmp")).unwrap();
        write_json_atomic(&dir.path().join("report.json"), &vec![1]).unwrap();
        assert_eq!(fs::read(&card).unwrap(), b"{\"card\": 1}");
        assert_eq!(
            read_json::<Vec<i32>>(&dir.path().join("report.json")).unwrap(),
            vec![1]
        );
    }
}
