//! The R-CNN detector family of the VMRN, GVMRN and GGNN relation baselines, in candle.
//!
//! Those baselines put their relation heads on a Mask R-CNN R50-FPN (detectron2); this crate
//! holds that detector, the three heads and their assembly ([`model`]: [`RcnnModel`], its
//! losses and predictions, its model files), under detectron2's and the D3G code's
//! state-dict names so that converted checkpoints load by name ([`weights`]). Its parts:
//!
//! - [`nms`](mod@nms): greedy non-maximum suppression ([`nms()`]) and its per-class form
//!   ([`batched_nms`]), plain Rust on `f32` slices, as `torchvision.ops.nms` /
//!   `batched_nms`.
//! - [`roi_align`](mod@roi_align): [`roi_align()`], `torchvision.ops.roi_align`'s forward as
//!   a CPU-side sample table applied by a CPU kernel (f32 / f64; candle ops elsewhere),
//!   differentiable w.r.t. the features.
//! - [`multi_scale`]: [`MultiScaleRoiAlign`], `torchvision.ops.MultiScaleRoIAlign`: each
//!   ROI pooled by [`roi_align()`] on the FPN level of its size ([`LevelMapper`]), in the
//!   input order.
//! - [`pairs`]: the pair utilities the relation heads share, plain Rust: pair orders
//!   ([`triu_pairs`], [`ordered_pairs`]), [`union_box`], the ROIs and 3-way labels of VMRN,
//!   GVMRN ([`GvmrnGraph`]) and GGNN, and the dense rules back to a blocked-by graph.
//! - [`vmrn_head`]: VMRN's relation head ([`VmrnHead`]): grouped convolutions per box role
//!   over the stacked `[subject, object, union]` maps, average pool, 3-way classifier.
//! - [`boxes`] (area, pairwise IoU, clipping), [`box_coder`] ([`BoxCoder`], detectron2's
//!   `Box2BoxTransform`), [`matcher`] ([`Matcher`]: IoU thresholds to foreground, background
//!   or ignored) and [`sampling`] ([`subsample_labels`]): the plain-Rust bookkeeping the RPN
//!   and the box head share.
//! - [`targets`]: each image's ground truth ([`ImageTargets`], [`InstanceMasks`]) and the
//!   RPN's [`Proposals`].
//! - [`anchors`]: detectron2's `DefaultAnchorGenerator` ([`AnchorGenerator`], [`AnchorConfig`]):
//!   the cell anchors of each FPN level shifted over its feature map, in the RPN head's order.
//! - [`rpn`]: detectron2's region proposal network ([`Rpn`], [`RpnConfig`]): the shared head,
//!   anchor labels and sampling, `loss_rpn_cls` / `loss_rpn_loc` and the top-k + NMS proposals.
//! - [`graph_input`]: the input layout of the graph heads (per-image object maps and the
//!   maps of the triu pairs' union boxes, [`triu_union_boxes`]).
//! - [`gvmrn_head`]: GVMRN's relation head ([`GvmrnHead`]): two GCN stacks (PyG's GCNConv,
//!   [`gcn_norm`]) over the object + relation graph, each node keeping its type's stack.
//! - [`ggnn_head`]: GGNN's relation head ([`GgnnHead`]): per ordered pair, a projection of the
//!   `[subject, object, union]` features with a position code, an optional gated graph
//!   convolution (off as released), and a 3-way classifier.
//! - [`relation_loss`](mod@relation_loss): the class-weighted relation cross-entropy with its
//!   accuracy and edge recall ([`relation_loss()`]).
//! - [`pooler`]: detectron2's `ROIPooler` with `ROIAlignV2` ([`RoiPooler`]): per-image box
//!   lists pooled on p2–p5, each box on the level of detectron2's [`assign_boxes_to_levels`].
//! - [`roi_sampling`]: detectron2's `label_and_sample_proposals` ([`RoiSampling`],
//!   [`SampledRois`]): proposals plus ground truth, matched and subsampled per image.
//! - [`box_head`]: the box head ([`BoxHead`]: two FC layers, class scores, class-specific
//!   deltas), its losses ([`fast_rcnn_losses`]) and its inference ([`fast_rcnn_inference`],
//!   [`Detections`]).
//! - [`mask_head`]: the mask head ([`MaskHead`]), its 28×28 targets ([`mask_targets`],
//!   `BitMasks.crop_and_resize`) and its loss ([`mask_rcnn_loss`]).
//! - [`roi_heads`]: detectron2's `StandardROIHeads` ([`RoiHeads`], [`RoiHeadsConfig`]): the
//!   losses of a training step or the detections of each image.
//! - [`backbone`]: detectron2's ResNet + FPN ([`RcnnBackbone`], p2..p6 at strides 4–64)
//!   under detectron2's state-dict names, its presets ([`RcnnBackboneConfig`]) and
//!   detectron2's pixel input ([`detectron2_pixels`]).
//! - [`weights`]: converted detectron2 checkpoints loaded by name ([`load_detectron2`]).
//! - [`model`]: the assembled baselines ([`RcnnConfig`]: `paper`, `small`, `tiny` per
//!   [`RelationKind`]; [`RcnnModel`]: `losses`, `predict`, `relation_scores_of`), the
//!   relation scores in the blocked-by convention, and the model files ([`model::RcnnCard`]).
//! - [`error`]: the error type, [`RcnnError`].
//!
//! Boxes are absolute `[x1, y1, x2, y2]` in pixels of the image (ROIAlign scales them to the
//! feature map with its `spatial_scale`).
#![deny(missing_docs)]

pub mod anchors;
pub mod backbone;
pub mod box_coder;
pub mod box_head;
pub mod boxes;
pub mod error;
pub mod ggnn_head;
pub mod graph_input;
pub mod gvmrn_head;
pub mod mask_head;
pub mod matcher;
pub mod model;
pub mod multi_scale;
pub mod nms;
pub mod pairs;
pub mod pooler;
pub mod relation_loss;
pub mod roi_align;
pub mod roi_heads;
pub mod roi_sampling;
pub mod rpn;
pub mod sampling;
pub mod targets;
pub mod vmrn_head;
pub mod weights;

pub use anchors::{AnchorConfig, AnchorGenerator, Anchors};
pub use backbone::{detectron2_pixels, NormKind, RcnnBackbone, RcnnBackboneConfig};
pub use box_coder::BoxCoder;
pub use box_head::{
    fast_rcnn_inference, fast_rcnn_losses, log_softmax_rows, BoxHead, Detections, InferenceParams,
};
pub use boxes::{pairwise_iou, Box4};
pub use error::RcnnError;
pub use ggnn_head::{position_code, GgnnHead, GgnnHeadConfig, GGNN_CLASSES};
pub use graph_input::triu_union_boxes;
pub use gvmrn_head::{gcn_norm, GvmrnHead, GvmrnHeadConfig, GVMRN_CLASSES};
pub use mask_head::{conv_transpose_2x2, crop_and_resize, mask_rcnn_loss, mask_targets, MaskHead};
pub use matcher::{Matcher, Matches};
pub use model::{RcnnConfig, RcnnModel, RcnnPrediction, RelationHeadConfig, RelationKind};
pub use multi_scale::{infer_scale, multi_scale_roi_align, LevelMapper, MultiScaleRoiAlign};
pub use nms::{batched_nms, nms};
pub use pairs::{
    ggnn_labels, ggnn_rois, ggnn_to_blocked_by, gvmrn_labels, gvmrn_to_blocked_by,
    ordered_pair_labels, ordered_pairs, ordered_pairs_to_blocked_by, triu_pairs, union_box,
    vmrn_labels, vmrn_rois, vmrn_to_blocked_by, GvmrnGraph, GvmrnNode, MAX_OBJECTS,
};
pub use pooler::{assign_boxes_to_levels, RoiPooler};
pub use relation_loss::{relation_loss, RelationLoss, RELATION_CLASS_WEIGHTS};
pub use roi_align::{pool, pool_composed, roi_align, roi_align_rows, RoiAlignConfig, SampleTable};
pub use roi_heads::{RoiHeads, RoiHeadsConfig, RoiHeadsLosses, RoiHeadsOutput};
pub use roi_sampling::{RoiSampling, SampledRois};
pub use rpn::{Rpn, RpnConfig, RpnHead, RpnLosses, RpnOutput};
pub use sampling::{image_seed, subsample_labels, Sampled};
pub use targets::{ImageTargets, InstanceMasks, Proposals};
pub use vmrn_head::{VmrnHead, VmrnHeadConfig, VMRN_CLASSES, VMRN_POOLED};
pub use weights::{load_detectron2, Detectron2LoadOptions};
