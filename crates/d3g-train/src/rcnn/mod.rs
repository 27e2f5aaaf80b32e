//! Training the R-CNN relation baselines (VMRN, GVMRN, GGNN of `d3g_rcnn`): their presets
//! and two-stage schedule ([`config`]) and their training loop ([`session`]), in the run
//! folder layout of D3G's runs.

pub mod config;
pub mod session;

pub use config::{is_preset, RcnnTrainConfig, PRESETS};
pub use session::{is_rcnn_run, train_rcnn, RcnnRun};
