//! Pictures of d3g results, as PNG (and SVG for the evaluation charts):
//!
//! - [`write_eval_plots`]: from an evaluation [`Report`](d3g_metrics::Report), the AP_rel and
//!   mAP@50 precision–recall curves of every group (subsets and overall) and the per-class
//!   AP of the overall group; what `d3g eval --plots DIR` writes.
//! - [`write_training_curves`]: from a run's `metrics.jsonl`, its loss and validation
//!   mAP@50 / AP_rel against the step, one PNG of two panels; what `d3g train` leaves as
//!   `<run>/curves.png`.
//! - [`write_comparison_chart`]: several models' metrics per difficulty level as grouped
//!   bars; what `d3g compare --plots DIR` writes.
//!
//! Text is drawn with an embedded DejaVu Sans subset (fonts/, with its license), so the
//! pictures are the same on every machine and need no system font. Every file is written
//! atomically (temporary file, then rename). Errors ([`PlotError`]) name the file.
//!
//! Invariant: no dependency on candle or on any d3g crate other than d3g-metrics and
//! d3g-fsio (std only).
//!
//! # Example
//!
//! ```
//! use d3g_metrics::{evaluate_jsonl, EvalConfig, Protocol};
//!
//! let fixture = concat!(env!("CARGO_MANIFEST_DIR"), "/../../fixtures/metrics/ex1.jsonl");
//! let report = evaluate_jsonl(fixture.as_ref(), &EvalConfig::new(Protocol::D3g))?;
//! let dir = tempfile::tempdir()?;
//! let written = d3g_plots::write_eval_plots(&report, dir.path())?;
//! assert_eq!(written, d3g_plots::eval_plot_paths(dir.path()));
//! assert!(dir.path().join("pr_map50.png").is_file());
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```
#![deny(missing_docs)]

mod comparison;
mod error;
mod eval;
mod fsio;
mod render;
mod text;
mod training;

pub use comparison::{write_comparison_chart, ChartPanel, ComparisonChart};
pub use error::{PlotError, Result};
pub use eval::{eval_plot_paths, write_eval_plots, AP_REL_PR, MAP50_PR, PER_CLASS_AP};
pub use training::{write_training_curves, TrainingLog};
