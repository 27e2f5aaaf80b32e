//! The integration tests of d3g-rcnn, in one test binary: NMS, ROIAlign and multi-scale
//! ROIAlign against torchvision fixtures (fixtures/rcnn/, made by
//! scripts/torch_reference_rcnn_ops.py), hand-computed cases and finite differences; ROIAlign's
//! CPU kernel against the composed candle-op path; the
//! relation heads' pair utilities by hand-computed cases and round trips; VMRN's relation head
//! against a PyTorch fixture (scripts/torch_reference_vmrn_head.py) and by a gradient check; the
//! anchor generator and the RPN by hand-computed cases, finite differences and a PyTorch
//! re-write of detectron2's RPN steps (scripts/torch_reference_rpn.py);
//! GVMRN's and GGNN's relation heads and the relation loss against a PyTorch fixture
//! (scripts/torch_reference_graph_heads.py), hand-computed cases and finite differences; the
//! ROI heads (pooler, ROI sampling, box and mask heads, losses, inference) against an independent
//! PyTorch reference (scripts/torch_reference_roi_heads.py), by hand and by finite differences;
//! the detectron2 ResNet + FPN backbone against PyTorch (scripts/torch_reference_rcnn_backbone.py),
//! by gradients and by hand values; loading detectron2 weights and the checkpoint converter.

mod anchors;
mod backbone;
mod detectron2_weights;
mod fixtures;
mod ggnn_head;
mod gvmrn_head;
mod mask_head;
mod model;
mod multi_scale;
mod nms;
mod pairs;
mod pooler;
mod relation_loss;
mod roi_align;
mod roi_align_kernel;
mod roi_heads;
mod rpn;
mod vmrn_head;
