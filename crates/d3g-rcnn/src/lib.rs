//! The R-CNN detector family of the VMRN, GVMRN and GGNN relation baselines, in candle.
//!
//! Those baselines put their relation heads on a Mask R-CNN R50-FPN (detectron2). This crate
//! is growing towards that detector; so far it holds two of its building blocks, both checked
//! against `torchvision.ops`:
//!
//! - [`nms`](mod@nms): greedy non-maximum suppression ([`nms()`]) and its per-class form
//!   ([`batched_nms`]), plain Rust on `f32` slices, as `torchvision.ops.nms` /
//!   `batched_nms`.
//! - [`roi_align`](mod@roi_align): [`roi_align()`], `torchvision.ops.roi_align`'s forward as
//!   candle ops (a CPU-side sample table, `index_select`, `index_add`), differentiable
//!   w.r.t. the features.
//! - [`error`]: the error type, [`RcnnError`].
//!
//! Boxes are absolute `[x1, y1, x2, y2]` in pixels of the image (ROIAlign scales them to the
//! feature map with its `spatial_scale`).
#![deny(missing_docs)]

pub mod error;
pub mod nms;
pub mod roi_align;

pub use error::RcnnError;
pub use nms::{batched_nms, nms};
pub use roi_align::{pool, roi_align, roi_align_rows, RoiAlignConfig, SampleTable};
