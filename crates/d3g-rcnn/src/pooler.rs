//! detectron2's `ROIPooler` with `ROIAlignV2`, the pooler of the box head, the mask head and
//! the relation heads on FPN levels p2–p5.
//!
//! detectron2, for per-image box lists and maps `x_0 … x_{L-1}` of strides `2^min_level …`:
//!
//! - **level of a box** ([`assign_boxes_to_levels`]): `floor(canonical_level +
//!   log2(sqrt(area) / canonical_box_size + 1e-8))` clamped to `[min_level, max_level]`, minus
//!   `min_level`; canonical box size 224 and canonical level 4 by default. The `1e-8` is inside
//!   the logarithm (torchvision's [`LevelMapper`](crate::LevelMapper) adds its eps after it).
//!   detectron2 evaluates this on `f32` boxes in `f32`, and so does this module, so that a box
//!   right at a level boundary (`sqrt(area) = canonical_box_size · 2^k`) lands where it does in
//!   detectron2. A box of zero area goes to the finest level.
//! - **pooling**: `ROIAlignV2` = [`roi_align`](crate::roi_align()) with `aligned = true` and
//!   `sampling_ratio = 0` (adaptive: `ceil(roi side / output side)` samples per bin and axis) on
//!   the level's map at `spatial_scale = 1 / stride`; the batch index of a box is the index of
//!   its list; the output `(R, C, out, out)` keeps the input order (all images' boxes
//!   concatenated). With one level every box is pooled on it.
//!
//! Each level's boxes are pooled by [`pool`](crate::pool) with their level's [`SampleTable`](crate::SampleTable),
//! and the levels' outputs are concatenated and put back in box order (one `index_select`):
//! differentiable w.r.t. the features of every level (not the boxes, as in detectron2).

use candle_core::Tensor;

use crate::boxes::Box4;
use crate::error::{RcnnError, Result};
use crate::roi_align::{level_dims, pool_by_level, RoiAlignConfig};

/// detectron2's `assign_boxes_to_levels` on `f32` boxes: the level index (`level −
/// min_level`) of every box.
///
/// Errors: a non-finite coordinate, a negative area (`x2 < x1` or `y2 < y1` with the other side
/// positive), `min_level > max_level`, or a non-positive canonical box size.
pub fn assign_boxes_to_levels(
    boxes: &[Box4],
    min_level: i32,
    max_level: i32,
    canonical_box_size: f32,
    canonical_level: i32,
) -> Result<Vec<usize>> {
    if min_level > max_level {
        return Err(RcnnError::Param(format!(
            "levels {min_level}..={max_level}"
        )));
    }
    if !(canonical_box_size.is_finite() && canonical_box_size > 0.0) {
        return Err(RcnnError::Param(format!(
            "canonical box size {canonical_box_size}"
        )));
    }
    boxes
        .iter()
        .enumerate()
        .map(|(index, b)| {
            if b.iter().any(|v| !v.is_finite()) {
                return Err(RcnnError::BadRoi {
                    index,
                    reason: format!("non-finite box {b:?}"),
                });
            }
            let area = (b[2] - b[0]) * (b[3] - b[1]);
            if area < 0.0 {
                return Err(RcnnError::BadRoi {
                    index,
                    reason: format!("box {b:?} has a negative area"),
                });
            }
            let level = (canonical_level as f32 + (area.sqrt() / canonical_box_size + 1e-8).log2())
                .floor()
                .clamp(min_level as f32, max_level as f32);
            Ok((level as i32 - min_level) as usize)
        })
        .collect()
}

/// detectron2's `ROIPooler(output_size, scales, sampling_ratio=0, "ROIAlignV2")`; see the
/// [module docs](self).
#[derive(Debug, Clone, PartialEq)]
pub struct RoiPooler {
    /// Bins per side of the output (7 for the box head, 14 for the mask head).
    pub output_size: usize,
    /// The stride of each level, finest first (4, 8, 16, 32 for p2–p5).
    pub strides: Vec<usize>,
    /// `log2` of the finest stride (2 for p2).
    pub min_level: i32,
    /// The box size that maps to `canonical_level` (224).
    pub canonical_box_size: f32,
    /// The level of a box of the canonical size (4).
    pub canonical_level: i32,
}

impl RoiPooler {
    /// A pooler of `output_size × output_size` bins on maps of `strides` (finest first, each
    /// twice the one before), detectron2's canonical level 4.
    ///
    /// Errors: no stride, a stride that is not a power of two, strides that are not
    /// successive doublings, a zero output size, or a non-positive canonical box size.
    pub fn new(output_size: usize, strides: &[usize], canonical_box_size: f64) -> Result<Self> {
        if output_size == 0 {
            return Err(RcnnError::Param("pooler output size 0".into()));
        }
        let Some(&first) = strides.first() else {
            return Err(RcnnError::Param("pooler without levels".into()));
        };
        if strides.iter().any(|s| !s.is_power_of_two()) {
            return Err(RcnnError::Param(format!(
                "pooler strides {strides:?} must be powers of two"
            )));
        }
        if strides.windows(2).any(|w| w[1] != 2 * w[0]) {
            return Err(RcnnError::Param(format!(
                "pooler strides {strides:?} are not successive doublings"
            )));
        }
        let canonical_box_size = canonical_box_size as f32;
        if !(canonical_box_size.is_finite() && canonical_box_size > 0.0) {
            return Err(RcnnError::Param(format!(
                "canonical box size {canonical_box_size}"
            )));
        }
        Ok(Self {
            output_size,
            strides: strides.to_vec(),
            min_level: first.trailing_zeros() as i32,
            canonical_box_size,
            canonical_level: 4,
        })
    }

    /// The level index of every box (all 0 with one level).
    ///
    /// Errors: those of [`assign_boxes_to_levels`].
    pub fn levels(&self, boxes: &[Box4]) -> Result<Vec<usize>> {
        if self.strides.len() == 1 {
            return Ok(vec![0; boxes.len()]);
        }
        let max_level = self.min_level + self.strides.len() as i32 - 1;
        assign_boxes_to_levels(
            boxes,
            self.min_level,
            max_level,
            self.canonical_box_size,
            self.canonical_level,
        )
    }

    /// Pools the boxes of every image (`boxes[i]` on image `i` of the maps) from `features`
    /// (one `(N, C, H_l, W_l)` map per stride, finest first) into `(R, C, out, out)`, `R` the
    /// total box count, in input order, differentiable w.r.t. the features.
    ///
    /// Errors: a number of maps other than the strides', maps of different `N`, `C`, dtype or
    /// device, a number of box lists other than `N`, a bad box, or a candle failure.
    pub fn forward<B: AsRef<[Box4]>>(&self, features: &[Tensor], boxes: &[B]) -> Result<Tensor> {
        if features.len() != self.strides.len() {
            return Err(RcnnError::LengthMismatch {
                what: "pooler feature maps",
                got: features.len(),
                expected: self.strides.len(),
            });
        }
        let dims = level_dims(features, "pooler")?;
        let n = dims[0].0;
        if boxes.len() != n {
            return Err(RcnnError::LengthMismatch {
                what: "pooler box lists",
                got: boxes.len(),
                expected: n,
            });
        }
        let mut rois: Vec<[f64; 5]> = Vec::new();
        let mut all: Vec<Box4> = Vec::new();
        for (i, list) in boxes.iter().enumerate() {
            for b in list.as_ref() {
                rois.push([i as f64, b[0].into(), b[1].into(), b[2].into(), b[3].into()]);
                all.push(*b);
            }
        }
        let levels = self.levels(&all)?;
        let s = self.output_size;
        pool_by_level(features, &dims, &rois, &levels, (s, s), |l| {
            RoiAlignConfig {
                output_size: (s, s),
                spatial_scale: 1.0 / self.strides[l] as f64,
                sampling_ratio: 0,
                aligned: true,
            }
        })
    }
}
