//! Reading the JSON Lines interchange file as a stream: one record per line, read a few
//! lines at a time, scored and dropped before the next ones are read. Blank lines are
//! skipped. Each image appears once: a second line with an `image_id` already seen is an
//! error naming both lines (only the ids and their line numbers are kept).

use std::fs::File;
use std::io::{BufRead, BufReader};
use std::path::Path;

use crate::config::EvalConfig;
use crate::error::MetricsError;
use crate::evaluator::{par_map, Evaluator};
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
///
/// Lines are read a batch at a time (a few per thread), parsed and scored in parallel, and
/// checked and added in file order, so the report and the first error reported are those
/// of reading one line after the other.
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
    let batch = Evaluator::batch_len();
    let location = |line_no: usize| format!("{} line {line_no}", path.display());
    let mut line_no = 0usize;
    let mut at_end = false;
    while !at_end {
        // The next non-blank lines, with their numbers, and a read error that ends them.
        let mut lines: Vec<(usize, Vec<u8>)> = Vec::with_capacity(batch);
        let mut read_error = None;
        while lines.len() < batch {
            let mut buf = Vec::new();
            match reader.read_until(b'\n', &mut buf) {
                Ok(0) => at_end = true,
                Ok(_) => {}
                Err(cause) => {
                    read_error = Some(MetricsError::Io {
                        path: path.to_path_buf(),
                        cause,
                    });
                    at_end = true;
                }
            }
            if at_end {
                break;
            }
            line_no += 1;
            // A UTF-8 byte-order mark (as some Windows editors write) opens the first line.
            if line_no == 1 && buf.starts_with(UTF8_BOM) {
                buf.drain(..UTF8_BOM.len());
            }
            if !buf.iter().all(u8::is_ascii_whitespace) {
                lines.push((line_no, buf));
            }
        }
        let parsed: Vec<Result<ImageRecord, MetricsError>> = par_map(&lines, |(n, buf)| {
            serde_json::from_slice(buf).map_err(|e| MetricsError::Json {
                location: location(*n),
                message: json_message(&e),
            })
        });
        // In file order: the records up to the first that fails to parse, checked one by
        // one; the first error of the batch is the first line that fails either way.
        let mut records = Vec::with_capacity(parsed.len());
        let mut parse_error = None;
        for r in parsed {
            match r {
                Ok(record) => records.push(record),
                Err(e) => {
                    parse_error = Some(e);
                    break;
                }
            }
        }
        let refs: Vec<&ImageRecord> = records.iter().collect();
        evaluator.add_in_order(&refs, &|i| location(lines[i].0))?;
        if let Some(e) = parse_error.or(read_error) {
            return Err(e);
        }
        for record in &records {
            each(record);
        }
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
