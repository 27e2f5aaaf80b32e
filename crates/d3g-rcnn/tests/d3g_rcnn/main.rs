//! The integration tests of d3g-rcnn, in one test binary: NMS, ROIAlign and multi-scale
//! ROIAlign against torchvision fixtures (fixtures/rcnn/, made by
//! scripts/torch_reference_rcnn_ops.py), hand-computed cases and finite differences; the
//! relation heads' pair utilities by hand-computed cases and round trips; VMRN's relation head
//! against a PyTorch fixture (scripts/torch_reference_vmrn_head.py) and by a gradient check;
//! the detectron2 ResNet + FPN backbone against PyTorch (scripts/torch_reference_rcnn_backbone.py),
//! by gradients and by hand values; loading detectron2 weights and the checkpoint converter.

mod backbone;
mod detectron2_weights;
mod fixtures;
mod multi_scale;
mod nms;
mod pairs;
mod roi_align;
mod vmrn_head;
