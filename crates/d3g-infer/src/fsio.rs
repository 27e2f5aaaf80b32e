//! Atomic file writes (temporary file, fsync, rename) and JSON reads that name the file:
//! the one write helper of `d3g-infer` and `d3g-train`. A reader sees the old file or the
//! whole new one, and a failed write leaves no temporary file behind.

use std::fs::{self, File};
use std::io::Write;
use std::path::{Path, PathBuf};

use serde::{de::DeserializeOwned, Serialize};

use crate::error::{InferError, Result};

/// The temporary file that the atomic writes go through: `path` + `.tmp`.
pub fn tmp_path(path: &Path) -> PathBuf {
    let mut name = path
        .file_name()
        .map(|n| n.to_os_string())
        .unwrap_or_default();
    name.push(".tmp");
    path.with_file_name(name)
}

/// Writes a file through `write(tmp_path)`, fsyncs it, then renames it onto `path`. On any
/// error the temporary file is removed and `path` keeps its old content. `write` may fail
/// with any error that an [`InferError`] converts into.
pub fn write_atomic_with<E: From<InferError>>(
    path: &Path,
    write: impl FnOnce(&Path) -> Result<(), E>,
) -> Result<(), E> {
    let tmp = tmp_path(path);
    let result = write(&tmp).and_then(|()| {
        File::open(&tmp)
            .and_then(|f| f.sync_all())
            .map_err(|e| E::from(InferError::io("syncing", &tmp, e)))?;
        fs::rename(&tmp, path).map_err(|e| {
            E::from(InferError::io(
                format!("renaming {} to", tmp.display()),
                path,
                e,
            ))
        })
    });
    if result.is_err() {
        // Whatever `write` left at the temporary path is incomplete: remove it.
        let _ = fs::remove_file(&tmp);
    }
    result?;
    sync_parent(path);
    Ok(())
}

/// Writes `bytes` to `path` atomically.
pub fn write_bytes_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    write_atomic_with(path, |tmp| {
        File::create(tmp)
            .and_then(|mut f| f.write_all(bytes))
            .map_err(|e| InferError::io("writing", tmp, e))
    })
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

/// Fsyncs the folder holding `path`, which makes a rename into it durable. Not every
/// platform allows opening a folder, so a failure is ignored.
pub fn sync_parent(path: &Path) {
    if let Some(parent) = path.parent() {
        let _ = File::open(parent).and_then(|d| d.sync_all());
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn disk_full() -> InferError {
        InferError::io("writing", "disk", std::io::Error::other("disk full"))
    }

    #[test]
    fn atomic_write_replaces_and_leaves_no_tmp() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.json");
        write_json_atomic(&p, &vec![1, 2]).unwrap();
        write_json_atomic(&p, &vec![3]).unwrap();
        assert_eq!(read_json::<Vec<i32>>(&p).unwrap(), vec![3]);
        assert!(!dir.path().join("a.json.tmp").exists());
    }

    #[test]
    fn failed_write_keeps_the_old_file() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.txt");
        write_bytes_atomic(&p, b"good").unwrap();
        let err = write_atomic_with(&p, |_| Err(disk_full()));
        assert!(err.is_err());
        assert_eq!(fs::read(&p).unwrap(), b"good");
    }

    #[test]
    fn failed_rename_sync_or_write_removes_the_tmp() {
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
        assert!(!dir.path().join("report.json.tmp").exists());
        assert_eq!(fs::read(p.join("inside")).unwrap(), b"x");

        // A writer that fails after creating the temporary file.
        let q = dir.path().join("a.bin");
        let err = write_atomic_with(&q, |tmp| {
            fs::write(tmp, b"half").unwrap();
            Err(disk_full())
        });
        assert!(err.is_err());
        assert!(!dir.path().join("a.bin.tmp").exists() && !q.exists());

        // A writer that reports success without writing: syncing fails.
        let err = write_atomic_with(&q, |_| Ok::<(), InferError>(()))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("syncing") && err.contains("a.bin.tmp"),
            "{err}"
        );
        assert!(!dir.path().join("a.bin.tmp").exists() && !q.exists());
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
}
