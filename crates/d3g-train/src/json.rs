//! The run's JSON files (`config.json`, a checkpoint's `state.json`, the test report):
//! pretty JSON written atomically through `d3g_fsio`, read with errors that name the file.

use std::fs;
use std::path::Path;

use serde::{de::DeserializeOwned, Serialize};

use crate::error::{Result, TrainError};

/// Writes `value` as pretty JSON (with a final newline) to `path` atomically
/// (`d3g_fsio::write_atomic`).
pub fn write_json_atomic<T: Serialize>(path: &Path, value: &T) -> Result<()> {
    let mut bytes = serde_json::to_vec_pretty(value).map_err(|source| TrainError::Json {
        path: path.to_path_buf(),
        source,
    })?;
    bytes.push(b'\n');
    Ok(d3g_fsio::write_atomic(path, &bytes)?)
}

/// Reads and parses a JSON file, naming the file in every error.
pub fn read_json<T: DeserializeOwned>(path: &Path) -> Result<T> {
    let text = fs::read_to_string(path).map_err(|e| TrainError::io("reading", path, e))?;
    serde_json::from_str(&text).map_err(|source| TrainError::Json {
        path: path.to_path_buf(),
        source,
    })
}
