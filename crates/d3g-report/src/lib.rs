//! Tables of d3g results: several trained models compared as the paper's Table III.
//!
//! - [`ScoredModel::load`] reads one model's results from a `d3g train` run folder
//!   (`report.json`, with `config.json` and `metrics.jsonl` when present) or from a report
//!   that `d3g eval --json` wrote.
//! - [`Comparison::new`] checks that the models were scored the same way on the same data,
//!   then renders the tables as Markdown ([`Comparison::to_markdown`]) or CSV
//!   ([`Comparison::to_csv`]), and a chart ([`Comparison::write_plots`]). `d3g compare` is
//!   this crate on the command line.
//!
//! Invariant: no dependency on candle; a report's JSON is all it needs.
//!
//! # Example
//!
//! ```
//! use d3g_metrics::{evaluate_jsonl, EvalConfig, Protocol};
//! use d3g_report::{Comparison, ScoredModel};
//!
//! let fixture = concat!(env!("CARGO_MANIFEST_DIR"), "/../../fixtures/metrics/synthetic_subsets.jsonl");
//! let report = evaluate_jsonl(fixture.as_ref(), &EvalConfig::new(Protocol::D3g))?;
//! let dir = tempfile::tempdir()?;
//! let path = dir.path().join("model_a.json");
//! std::fs::write(&path, serde_json::to_string(&report)?)?;
//!
//! let a = ScoredModel::load(&path)?;
//! let table = Comparison::new(vec![a.clone(), a])?.to_markdown();
//! assert!(table.contains("| model_a |"));
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

#![deny(missing_docs)]

mod comparison;
mod error;
mod scored;

pub use comparison::{Comparison, CHART_FILE};
pub use error::{ReportError, Result};
pub use scored::ScoredModel;
