//! Deformable DETR's building blocks (Zhu et al. 2021, "Deformable DETR: Deformable
//! Transformers for End-to-End Object Detection"), as D3G-Deformable uses them: [`msda`], the
//! multi-scale deformable attention that replaces dense attention over the flattened
//! multi-level feature map, with its differentiable sampling core.

pub mod msda;
