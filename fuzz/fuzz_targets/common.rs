//! A per-process scratch folder: the parsers that take a path read the fuzz input from a
//! file there.

use std::path::PathBuf;
use std::sync::OnceLock;

static DIR: OnceLock<tempfile::TempDir> = OnceLock::new();

/// Writes `data` to `name` in the scratch folder and returns its path.
pub fn write(name: &str, data: &[u8]) -> PathBuf {
    let dir = DIR.get_or_init(|| tempfile::tempdir().expect("scratch folder"));
    let path = dir.path().join(name);
    std::fs::write(&path, data).expect("write fuzz input");
    path
}
