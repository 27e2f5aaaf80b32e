//! Reading the JSON Lines interchange file as a stream: one record per line, scored and
//! dropped before the next is read. Blank lines are skipped. Each image appears once: a
//! second line with an `image_id` already seen is an error naming both lines (only the ids
//! and their line numbers are kept).

use std::fs::File;
use std::io::{BufRead, BufReader};
use std::path::Path;

use crate::config::EvalConfig;
use crate::error::MetricsError;
use crate::evaluator::Evaluator;
use crate::record::ImageRecord;
use crate::report::Report;

/// Scores every record of a JSONL file (see docs/metrics.md for the format). Errors name
/// the file, the line (counting from 1) and the field.
pub fn evaluate_jsonl(path: &Path, cfg: &EvalConfig) -> Result<Report, MetricsError> {
    let file = File::open(path).map_err(|cause| MetricsError::Io {
        path: path.to_path_buf(),
        cause,
    })?;
    evaluate_reader(BufReader::new(file), path, cfg)
}

/// The UTF-8 byte-order mark.
const UTF8_BOM: &[u8] = b"\xEF\xBB\xBF";

/// As [`evaluate_jsonl`], also handing every record, once scored, to `each`: what a
/// caller needs to do more with the records (export them) without reading the file twice,
/// which a pipe or FIFO would not allow.
pub fn evaluate_jsonl_with(
    path: &Path,
    cfg: &EvalConfig,
    each: impl FnMut(&ImageRecord),
) -> Result<Report, MetricsError> {
    let file = File::open(path).map_err(|cause| MetricsError::Io {
        path: path.to_path_buf(),
        cause,
    })?;
    evaluate_reader_with(BufReader::new(file), path, cfg, each)
}

/// As [`evaluate_jsonl`] on any buffered reader; `path` only names the source in errors.
pub fn evaluate_reader(
    reader: impl BufRead,
    path: &Path,
    cfg: &EvalConfig,
) -> Result<Report, MetricsError> {
    evaluate_reader_with(reader, path, cfg, |_| {})
}

/// As [`evaluate_jsonl_with`] on any buffered reader.
pub fn evaluate_reader_with(
    mut reader: impl BufRead,
    path: &Path,
    cfg: &EvalConfig,
    mut each: impl FnMut(&ImageRecord),
) -> Result<Report, MetricsError> {
    let mut evaluator = Evaluator::new(cfg.clone());
    let mut buf = Vec::new();
    let mut line_no = 0usize;
    loop {
        buf.clear();
        let n = reader
            .read_until(b'\n', &mut buf)
            .map_err(|cause| MetricsError::Io {
                path: path.to_path_buf(),
                cause,
            })?;
        if n == 0 {
            break;
        }
        line_no += 1;
        // A UTF-8 byte-order mark (as some Windows editors write) opens the first line.
        if line_no == 1 && buf.starts_with(UTF8_BOM) {
            buf.drain(..UTF8_BOM.len());
        }
        if buf.iter().all(u8::is_ascii_whitespace) {
            continue;
        }
        let location = || format!("{} line {line_no}", path.display());
        let record: ImageRecord = serde_json::from_slice(&buf).map_err(|e| MetricsError::Json {
            location: location(),
            message: json_message(&e),
        })?;
        evaluator.add_at(&record, &location)?;
        each(&record);
    }
    if evaluator.is_empty() {
        return Err(MetricsError::EmptyFile {
            path: path.to_path_buf(),
        });
    }
    evaluator.finish()
}

/// serde_json's message without its "at line 1 column c" (we parse one line at a time).
fn json_message(e: &serde_json::Error) -> String {
    let full = e.to_string();
    let suffix = format!(" at line {} column {}", e.line(), e.column());
    match full.strip_suffix(&suffix) {
        Some(msg) => format!("{msg} (column {})", e.column()),
        None => full,
    }
}
