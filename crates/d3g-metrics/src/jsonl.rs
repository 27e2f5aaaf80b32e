//! Reading the JSON Lines interchange file as a stream: one record per line, read a few
//! lines at a time, scored and dropped before the next ones are read. Blank lines are
//! skipped. Each image appears once: a second line with an `image_id` already seen is an
//! error naming both lines (only the ids and their line numbers are kept).

use std::fs::File;
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};

use crate::config::EvalConfig;
use crate::error::MetricsError;
use crate::evaluator::{par_map, Evaluator};
use crate::record::ImageRecord;
use crate::report::Report;

/// Scores every record of a JSONL file (see docs/metrics.md for the format). Errors name
/// the file, the line (counting from 1) and the field.
pub fn evaluate_jsonl(path: &Path, cfg: &EvalConfig) -> Result<Report, MetricsError> {
    evaluate_jsonl_with(path, cfg, |_| {})
}

/// Opens the input file, naming it in the error.
fn open(path: &Path) -> Result<File, MetricsError> {
    File::open(path).map_err(|source| MetricsError::Io {
        path: path.to_path_buf(),
        source,
    })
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
    let file = open(path)?;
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
    reader: impl BufRead,
    path: &Path,
    cfg: &EvalConfig,
    mut each: impl FnMut(&ImageRecord),
) -> Result<Report, MetricsError> {
    let mut evaluator = Evaluator::new(cfg.clone());
    let mut batches = Batches::new(reader, path);
    while let Some(batch) = batches.next_batch() {
        // In file order: the records up to the first line that fails to parse, checked
        // one by one; the first error of the batch is the first line that fails either way.
        let refs: Vec<&ImageRecord> = batch.records.iter().collect();
        evaluator.add_in_order(&refs, &|i| batches.location(batch.lines[i]))?;
        if let Some(e) = batch.error {
            return Err(e);
        }
        for record in &batch.records {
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

/// The records of an interchange JSON Lines file, parsed but not yet checked or scored
/// ([`read_jsonl`]), each with its line: what scoring the file does, in two steps.
#[derive(Clone, Debug, PartialEq)]
pub struct JsonlRecords {
    path: PathBuf,
    records: Vec<ImageRecord>,
    /// The line of each record (counting from 1).
    lines: Vec<usize>,
}

impl JsonlRecords {
    /// The file they were read from.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The records, in file order.
    pub fn records(&self) -> &[ImageRecord] {
        &self.records
    }

    /// The line of each record of [`JsonlRecords::records`], counting from 1.
    pub fn lines(&self) -> &[usize] {
        &self.lines
    }

    /// Number of records (at least one).
    pub fn len(&self) -> usize {
        self.records.len()
    }

    /// Whether there is no record (never, as [`read_jsonl`] refuses an empty file).
    pub fn is_empty(&self) -> bool {
        self.records.is_empty()
    }

    /// Checks and scores the records: the report [`evaluate_jsonl`] gives for the file,
    /// and its errors, naming the file and the line, for a record that fails a check or
    /// repeats an `image_id`. The records are checked and scored in parallel.
    pub fn evaluate(&self, cfg: &EvalConfig) -> Result<Report, MetricsError> {
        let mut evaluator = Evaluator::new(cfg.clone());
        let location = |i: usize| format!("{} line {}", self.path.display(), self.lines[i]);
        let refs: Vec<&ImageRecord> = self.records.iter().collect();
        evaluator.add_in_order(&refs, &location)?;
        evaluator.finish()
    }
}

/// Reads and parses every record of an interchange JSON Lines file (see docs/metrics.md
/// for the format), lines in parallel, without checking or scoring them; blank lines are
/// skipped. Errors name the file and the line: a line that is not a valid JSON record, or
/// a file that cannot be read or holds no record. [`JsonlRecords::evaluate`] then scores
/// them as [`evaluate_jsonl`] scores the file.
pub fn read_jsonl(path: &Path) -> Result<JsonlRecords, MetricsError> {
    let file = open(path)?;
    let mut batches = Batches::new(BufReader::new(file), path);
    let mut out = JsonlRecords {
        path: path.to_path_buf(),
        records: Vec::new(),
        lines: Vec::new(),
    };
    while let Some(batch) = batches.next_batch() {
        if let Some(e) = batch.error {
            return Err(e);
        }
        out.lines.extend(&batch.lines[..batch.records.len()]);
        out.records.extend(batch.records);
    }
    if out.records.is_empty() {
        return Err(MetricsError::EmptyFile {
            path: path.to_path_buf(),
        });
    }
    Ok(out)
}

/// A few lines of the file, parsed in parallel: the records up to the first line that
/// fails, the line of each line read, and the error that ends the batch, if any (a line
/// that does not parse, or a read error after the lines).
struct Batch {
    records: Vec<ImageRecord>,
    lines: Vec<usize>,
    error: Option<MetricsError>,
}

/// The non-blank lines of a JSONL stream, a batch at a time (a few per thread).
struct Batches<'p, R> {
    reader: R,
    path: &'p Path,
    line_no: usize,
    at_end: bool,
}

impl<'p, R: BufRead> Batches<'p, R> {
    fn new(reader: R, path: &'p Path) -> Self {
        Self {
            reader,
            path,
            line_no: 0,
            at_end: false,
        }
    }

    /// `"<file> line <n>"`.
    fn location(&self, line_no: usize) -> String {
        format!("{} line {line_no}", self.path.display())
    }

    /// The next batch; `None` once the stream (or a read error) has ended it.
    fn next_batch(&mut self) -> Option<Batch> {
        if self.at_end {
            return None;
        }
        let batch = Evaluator::batch_len();
        // The next non-blank lines, with their numbers, and a read error that ends them.
        let mut lines: Vec<(usize, Vec<u8>)> = Vec::with_capacity(batch);
        let mut read_error = None;
        while lines.len() < batch {
            let mut buf = Vec::new();
            match self.reader.read_until(b'\n', &mut buf) {
                Ok(0) => self.at_end = true,
                Ok(_) => {}
                Err(source) => {
                    read_error = Some(MetricsError::Io {
                        path: self.path.to_path_buf(),
                        source,
                    });
                    self.at_end = true;
                }
            }
            if self.at_end {
                break;
            }
            self.line_no += 1;
            // A UTF-8 byte-order mark (as some Windows editors write) opens the first line.
            if self.line_no == 1 && buf.starts_with(UTF8_BOM) {
                buf.drain(..UTF8_BOM.len());
            }
            if !buf.iter().all(u8::is_ascii_whitespace) {
                lines.push((self.line_no, buf));
            }
        }
        let path = self.path;
        let parsed: Vec<Result<ImageRecord, MetricsError>> = par_map(&lines, |(n, buf)| {
            serde_json::from_slice(buf).map_err(|e| MetricsError::Json {
                location: format!("{} line {n}", path.display()),
                message: json_message(&e),
            })
        });
        let mut records = Vec::with_capacity(parsed.len());
        let mut error = None;
        for r in parsed {
            match r {
                Ok(record) => records.push(record),
                Err(e) => {
                    error = Some(e);
                    break;
                }
            }
        }
        Some(Batch {
            records,
            lines: lines.into_iter().map(|(n, _)| n).collect(),
            error: error.or(read_error),
        })
    }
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
