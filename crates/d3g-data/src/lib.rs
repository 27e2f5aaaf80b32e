//! MetaGraspNetV2 / D3GD and VMRD data for D3G (Rabino & Tommasi 2024).
//!
//! * reading MGN-Sim and MGN-Real views ([`order`], [`npz`], [`sample`]);
//! * reading VMRD (VOC XML with `father` / `children` relations) into the same manifest
//!   ([`vmrd`]);
//! * dependency-graph statistics, Table I levels and the scene split ([`graph`], [`level`],
//!   [`split`]);
//! * the testbed builder and its manifest, one JSON document (`manifest.json`) with a record
//!   per labelled view ([`build`], [`manifest`], [`summary`]);
//! * a synthetic bin-scene generator in the same layout ([`synth`]);
//! * the training loader and shared preprocessing ([`dataset`], [`preprocess`]), depth as
//!   a fourth input plane ([`depth`]);
//! * the largest inputs accepted, checked before anything is allocated for them
//!   ([`limits`]);
//! * how long jobs (generation, training, evaluation) report how far they are
//!   ([`progress`]).
//!
//! Graph convention everywhere: `graph[i][j] = 1` means object i is blocked by object j
//! (j lies on i, pick j first), which is MetaGraspNetV2's `order == -1` with no transpose,
//! and VMRD's `j ∈ children(i)` (a child lies on its father).
//!
//! # Example
//!
//! ```
//! use d3g_data::{GraphStats, Level};
//! // Object 2 lies on object 1, object 3 lies on object 2.
//! let graph = vec![vec![0, 1, 0], vec![0, 0, 1], vec![0, 0, 0]];
//! let stats = GraphStats::compute(&graph);
//! assert_eq!((stats.depth, stats.width, stats.edges), (3, 3, 2));
//! assert_eq!(Level::classify(&stats), Level::Easy);
//! ```

#![deny(missing_docs)]

pub mod build;
pub mod categories;
pub mod dataset;
pub mod depth;
pub mod error;
pub mod format;
mod fsio;
pub mod graph;
pub mod level;
pub mod limits;
pub mod manifest;
pub mod masks;
pub mod npz;
pub mod order;
pub mod preprocess;
pub mod progress;
pub mod sample;
pub mod split;
pub mod summary;
pub mod synth;
pub mod vmrd;

pub use build::{build_manifest, BuildConfig, BuildOutput, Skipped};
pub use dataset::{Dataset, LoaderConfig, Sample};
pub use error::{DataError, Result};
pub use graph::{Graph, GraphStats};
pub use level::Level;
pub use manifest::{Domain, Manifest, ManifestRecord};
pub use progress::{Progress, Silent};
pub use split::Split;
pub use summary::Summary;
pub use synth::{SynthConfig, SynthSummary};
