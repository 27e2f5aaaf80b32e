//! The D3G network in candle.
//!
//! Module map (mirrors facebookresearch/detr, one concept per file):
//! - [`ops`]: differentiable softmax / layer norm (candle 0.11's fused kernels drop gradients).
//! - [`error`]: the crate's error type.
//! - [`conv`], [`batch_norm`], [`backbone`]: the convolutional backbone (fast CPU conv).
//! - [`position_encoding`], [`attention`], [`transformer`], [`mlp`], [`detr`]: the detector;
//!   [`query_selection`]: two-stage queries with box refinement (CPU preset only).
//! - [`graph_head`]: the dense graph transformer of D3G.
//! - [`config`], [`d3g`]: the whole model and its presets.
//! - [`weights`]: all safetensors I/O and state-dict key checks.
//! - [`isa`]: which instruction set (baseline, AVX2, AVX-512) the CPU kernels run with.

pub mod attention;
pub mod backbone;
pub mod batch_norm;
pub mod config;
pub mod conv;
pub mod d3g;
pub mod detr;
pub mod error;
pub mod graph_head;
pub mod isa;
mod kernels;
pub mod mlp;
pub mod ops;
pub mod pool;
pub mod position_encoding;
pub mod query_selection;
pub mod transformer;
pub mod weights;

pub use error::{ModelError, Result};
