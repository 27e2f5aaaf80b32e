//! Deformable DETR (Zhu et al., 2021) and its multi-scale deformable attention, the
//! detector of D3G-Deformable, the paper's best model.
//!
//! - [`msda`]: multi-scale deformable attention, the core op and the `MSDeformAttn` layer.
//! - [`encoder`], [`decoder`]: the deformable transformer's layers.
//! - [`detector`]: the whole detector (multi-scale backbone levels, input projections,
//!   learned queries with reference points, shared class and box heads).

pub mod decoder;
pub mod detector;
pub mod encoder;
pub mod msda;
