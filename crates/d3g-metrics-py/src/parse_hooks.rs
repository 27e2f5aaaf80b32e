//! Two hooks for the Python test suite, not part of the module's API: how a Python object
//! and how a JSON text parse as an interchange record or ground truth. The suite checks that
//! the object reader (`convert`) agrees with `serde_json` on the text `json.dumps` writes,
//! message for message, which needs both parsers inside one interpreter.

use d3g_metrics::{GroundTruth, ImageRecord};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;

use crate::convert::from_py;

fn parsed<T: std::fmt::Debug>(r: Result<T, serde_json::Error>, text: bool) -> PyResult<String> {
    match r {
        Ok(v) => Ok(format!("{v:?}")),
        Err(e) => {
            let full = e.to_string();
            // serde_json's position: the object reader has no text to point into.
            let position = format!(" at line {} column {}", e.line(), e.column());
            let message = match text {
                true => full.strip_suffix(&position).unwrap_or(&full).to_string(),
                false => full,
            };
            Err(PyValueError::new_err(message))
        }
    }
}

/// `obj` read as a `record` or `gt` (`what`): the value's Rust `Debug` text, or
/// `ValueError` with the parser's message.
#[pyfunction]
pub fn _parse_object(what: &str, obj: &Bound<'_, PyAny>) -> PyResult<String> {
    match what {
        "record" => parsed(from_py::<ImageRecord>(obj), false),
        "gt" => parsed(from_py::<GroundTruth>(obj), false),
        _ => Err(PyValueError::new_err(format!("unknown kind {what:?}"))),
    }
}

/// `text` parsed by `serde_json` as a `record` or `gt`, as [`_parse_object`] answers.
#[pyfunction]
pub fn _parse_json(what: &str, text: &str) -> PyResult<String> {
    match what {
        "record" => parsed(serde_json::from_str::<ImageRecord>(text), true),
        "gt" => parsed(serde_json::from_str::<GroundTruth>(text), true),
        _ => Err(PyValueError::new_err(format!("unknown kind {what:?}"))),
    }
}
