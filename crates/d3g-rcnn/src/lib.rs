//! The R-CNN detector family of the VMRN, GVMRN and GGNN relation baselines, in candle.
//!
//! Those baselines put their relation heads on a Mask R-CNN R50-FPN (detectron2). This crate
//! is growing towards that detector; so far it holds a few of its building blocks (the
//! `torchvision.ops` ones checked against torchvision):
//!
//! - [`nms`](mod@nms): greedy non-maximum suppression ([`nms()`]) and its per-class form
//!   ([`batched_nms`]), plain Rust on `f32` slices, as `torchvision.ops.nms` /
//!   `batched_nms`.
//! - [`roi_align`](mod@roi_align): [`roi_align()`], `torchvision.ops.roi_align`'s forward as
//!   candle ops (a CPU-side sample table, `index_select`, `index_add`), differentiable
//!   w.r.t. the features.
//! - [`multi_scale`]: [`MultiScaleRoiAlign`], `torchvision.ops.MultiScaleRoIAlign`: each
//!   ROI pooled by [`roi_align()`] on the FPN level of its size ([`LevelMapper`]), in the
//!   input order.
//! - [`pairs`]: the pair utilities the relation heads share, plain Rust: pair orders
//!   ([`triu_pairs`], [`ordered_pairs`]), [`union_box`], the ROIs and 3-way labels of VMRN,
//!   GVMRN ([`GvmrnGraph`]) and GGNN, and the dense rules back to a blocked-by graph.
//! - [`vmrn_head`]: VMRN's relation head ([`VmrnHead`]): grouped convolutions per box role
//!   over the stacked `[subject, object, union]` maps, average pool, 3-way classifier.
//! - [`backbone`]: detectron2's ResNet + FPN ([`RcnnBackbone`], p2..p6 at strides 4–64)
//!   under detectron2's state-dict names, its presets ([`RcnnBackboneConfig`]) and
//!   detectron2's pixel input ([`detectron2_pixels`]).
//! - [`weights`]: converted detectron2 checkpoints loaded by name ([`load_detectron2`]).
//! - [`error`]: the error type, [`RcnnError`].
//!
//! Boxes are absolute `[x1, y1, x2, y2]` in pixels of the image (ROIAlign scales them to the
//! feature map with its `spatial_scale`).
#![deny(missing_docs)]

pub mod backbone;
pub mod error;
pub mod multi_scale;
pub mod nms;
pub mod pairs;
pub mod roi_align;
pub mod vmrn_head;
pub mod weights;

pub use backbone::{detectron2_pixels, NormKind, RcnnBackbone, RcnnBackboneConfig};
pub use error::RcnnError;
pub use multi_scale::{infer_scale, multi_scale_roi_align, LevelMapper, MultiScaleRoiAlign};
pub use nms::{batched_nms, nms};
pub use pairs::{
    ggnn_labels, ggnn_rois, ggnn_to_blocked_by, gvmrn_labels, gvmrn_to_blocked_by,
    ordered_pair_labels, ordered_pairs, ordered_pairs_to_blocked_by, triu_pairs, union_box,
    vmrn_labels, vmrn_rois, vmrn_to_blocked_by, GvmrnGraph, GvmrnNode, MAX_OBJECTS,
};
pub use roi_align::{pool, roi_align, roi_align_rows, RoiAlignConfig, SampleTable};
pub use vmrn_head::{VmrnHead, VmrnHeadConfig, VMRN_CLASSES, VMRN_POOLED};
pub use weights::{load_detectron2, Detectron2LoadOptions};
