//! Multi-scale ROIAlign over FPN levels, as `torchvision.ops.MultiScaleRoIAlign`.
//!
//! Torchvision's pooler, for feature maps `x_0 … x_{L-1}` (finest first) of images whose sizes
//! before the backbone are `image_shapes`:
//!
//! - **scales** ([`infer_scale`]): the original size is the largest height and the largest
//!   width over the images; a level's scale is `2^round(log2(H_l / H))` from its height alone
//!   (computed in `f32`, rounded half to even), so a map of 15 rows on a 64-row image has
//!   scale 1/4;
//! - **levels**: `k_min = -log2(scale_0)`, `k_max = -log2(scale_{L-1})` (truncated to
//!   integers), and a box `[x1, y1, x2, y2]` goes to level index
//!   `clamp(floor(k0 + log2(sqrt(area) / s0) + eps), k_min, k_max) - k_min` ([`LevelMapper`]),
//!   `area = (x2 - x1)·(y2 - y1)` (no `+1`), `s0 = 224`, `k0 = 4`, `eps = 1e-6` by default; a
//!   box of zero area goes to `k_min`;
//! - **pooling**: the ROIs of each level are pooled by [`roi_align`](crate::roi_align()) on
//!   that level's map with `spatial_scale = scale_l`, `aligned = false` (MultiScaleRoIAlign
//!   does not pass `aligned`, so it is the original ROIAlign) and the configured
//!   `sampling_ratio`, and written back at their input rows. With one map there is no level
//!   mapping: every ROI is pooled on it.
//!
//! Here each level's ROIs are pooled by [`pool`](crate::pool) with a [`SampleTable`](crate::SampleTable) built
//! for them, and the levels' outputs are concatenated and put back in input order (one
//! `index_select`): differentiable w.r.t. every level's features.
//!
//! Departures, all as errors where torchvision silently gives zeros or garbage: levels whose
//! scales are not successive halvings (torchvision's level index would then point at a missing
//! or wrong map), a box with `x2 < x1` or `y2 < y1` (a negative area, whose level is NaN in
//! torchvision), non-finite box coordinates, maps of different batch sizes, channel counts,
//! dtypes or devices. The level arithmetic is done in `f64` whatever the box dtype (torchvision
//! uses the boxes' dtype), which can only matter for `f32` boxes within rounding of a level
//! boundary.

use candle_core::Tensor;

use crate::error::{RcnnError, Result};
use crate::roi_align::{level_dims, pool_by_level, roi_rows, RoiAlignConfig};

/// torchvision's `LevelMapper`: the FPN level of a box by Eqn. (1) of the FPN paper.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LevelMapper {
    /// The finest level (its map has scale `2^-k_min`).
    pub k_min: i64,
    /// The coarsest level.
    pub k_max: i64,
    /// `s0`, the box size (`sqrt(area)`) that maps to `canonical_level` (224).
    pub canonical_scale: f64,
    /// `k0` (4).
    pub canonical_level: i64,
    /// Added before the floor (1e-6).
    pub eps: f64,
}

impl LevelMapper {
    /// torchvision's defaults: canonical scale 224, canonical level 4, eps 1e-6.
    pub fn new(k_min: i64, k_max: i64) -> Self {
        Self {
            k_min,
            k_max,
            canonical_scale: 224.0,
            canonical_level: 4,
            eps: 1e-6,
        }
    }

    /// The level `k` (not the index) of box `[x1, y1, x2, y2]`, before clamping:
    /// `floor(k0 + log2(sqrt(area) / s0) + eps)`, `-inf` for a box of zero area.
    ///
    /// Errors: a non-finite coordinate, or a negative width or height.
    pub fn raw_level(&self, b: [f64; 4]) -> std::result::Result<f64, String> {
        if b.iter().any(|v| !v.is_finite()) {
            return Err(format!("non-finite box {b:?}"));
        }
        let (w, h) = (b[2] - b[0], b[3] - b[1]);
        if w < 0.0 || h < 0.0 {
            return Err(format!("box {b:?} has x2 < x1 or y2 < y1"));
        }
        let s = (w * h).sqrt();
        Ok((self.canonical_level as f64 + (s / self.canonical_scale).log2() + self.eps).floor())
    }

    /// The level index (`k - k_min`, in `0..=k_max - k_min`) of box `[x1, y1, x2, y2]`.
    ///
    /// Errors: those of [`raw_level`](Self::raw_level).
    pub fn level_index(&self, b: [f64; 4]) -> std::result::Result<usize, String> {
        let k = self
            .raw_level(b)?
            .clamp(self.k_min as f64, self.k_max as f64);
        Ok((k as i64 - self.k_min) as usize)
    }
}

/// torchvision's `_infer_scale`: the power of two nearest (in log2, ties to even, in `f32`)
/// to `feature_size / original_size`.
///
/// Errors: a zero size.
pub fn infer_scale(feature_size: usize, original_size: usize) -> Result<f64> {
    if feature_size == 0 || original_size == 0 {
        return Err(RcnnError::Param(format!(
            "sizes {feature_size} / {original_size}"
        )));
    }
    let approx = (feature_size as f64 / original_size as f64) as f32;
    Ok(2f64.powf(approx.log2().round_ties_even() as f64))
}

/// `torchvision.ops.MultiScaleRoIAlign` with its scales and level mapper set up (as its
/// first forward does).
#[derive(Debug, Clone, PartialEq)]
pub struct MultiScaleRoiAlign {
    /// The scale of each level, finest first (powers of two).
    pub scales: Vec<f64>,
    /// The level of each box.
    pub mapper: LevelMapper,
    /// `(ph, pw)`, the bins per ROI.
    pub output_size: (usize, usize),
    /// Samples per bin along each axis; 0 or negative: adaptive.
    pub sampling_ratio: i64,
}

impl MultiScaleRoiAlign {
    /// The pooler of maps of sizes `feature_sizes` (`(H_l, W_l)`, finest first) for images of
    /// sizes `image_shapes` (`(h, w)` before the backbone), as torchvision's `_setup_scales`
    /// with `canonical_scale` (224 in torchvision) and canonical level 4.
    ///
    /// Errors: no map, no image, a zero size or output size, a non-positive or non-finite
    /// canonical scale, or scales that are not successive halvings.
    pub fn new(
        feature_sizes: &[(usize, usize)],
        image_shapes: &[(usize, usize)],
        output_size: (usize, usize),
        sampling_ratio: i64,
        canonical_scale: f64,
    ) -> Result<Self> {
        if feature_sizes.is_empty() {
            return Err(RcnnError::Param("no feature map".into()));
        }
        if image_shapes.is_empty() {
            return Err(RcnnError::Param("images list should not be empty".into()));
        }
        if output_size.0 == 0 || output_size.1 == 0 {
            return Err(RcnnError::Param(format!(
                "output size {}×{}",
                output_size.0, output_size.1
            )));
        }
        if !(canonical_scale.is_finite() && canonical_scale > 0.0) {
            return Err(RcnnError::Param(format!(
                "canonical scale {canonical_scale}"
            )));
        }
        let max_h = image_shapes.iter().map(|s| s.0).max().unwrap_or(0);
        let scales = feature_sizes
            .iter()
            .map(|&(h, _)| infer_scale(h, max_h))
            .collect::<Result<Vec<f64>>>()?;
        for (l, pair) in scales.windows(2).enumerate() {
            if pair[1] != pair[0] / 2.0 {
                return Err(RcnnError::Param(format!(
                    "scales of levels {l} and {} are {} and {}, not successive halvings",
                    l + 1,
                    pair[0],
                    pair[1]
                )));
            }
        }
        let level = |s: f64| -(s as f32).log2() as i64;
        let mapper = LevelMapper {
            canonical_scale,
            ..LevelMapper::new(level(scales[0]), level(scales[scales.len() - 1]))
        };
        Ok(Self {
            scales,
            mapper,
            output_size,
            sampling_ratio,
        })
    }

    /// The level index of each ROI (`[batch, x1, y1, x2, y2]`); all 0 with one level.
    ///
    /// Errors: a bad box (see [`LevelMapper::raw_level`]).
    pub fn levels(&self, rois: &[[f64; 5]]) -> Result<Vec<usize>> {
        rois.iter()
            .enumerate()
            .map(|(k, r)| {
                if self.scales.len() == 1 {
                    return Ok(0);
                }
                self.mapper
                    .level_index([r[1], r[2], r[3], r[4]])
                    .map_err(|reason| RcnnError::BadRoi { index: k, reason })
            })
            .collect()
    }

    /// Pools `rois` (rows `[batch, x1, y1, x2, y2]`, image coordinates) from `features` (one
    /// `(N, C, H_l, W_l)` map per level, finest first) into `(K, C, ph, pw)`, in the order of
    /// `rois`, differentiable w.r.t. the features.
    ///
    /// As torchvision's pooler keeps the scales of its first call, the maps' sizes are not
    /// checked against those the pooler was built for.
    ///
    /// Errors: a number of maps other than the pooler's, maps of different `N`, `C`, dtype or
    /// device, a bad ROI, or a candle failure.
    pub fn forward_rows(&self, features: &[Tensor], rois: &[[f64; 5]]) -> Result<Tensor> {
        if features.len() != self.scales.len() {
            return Err(RcnnError::LengthMismatch {
                what: "features",
                got: features.len(),
                expected: self.scales.len(),
            });
        }
        let dims = level_dims(features, "multi-scale")?;
        let levels = self.levels(rois)?;
        pool_by_level(features, &dims, rois, &levels, self.output_size, |l| {
            RoiAlignConfig {
                output_size: self.output_size,
                spatial_scale: self.scales[l],
                sampling_ratio: self.sampling_ratio,
                aligned: false,
            }
        })
    }

    /// [`forward_rows`](Self::forward_rows) with the ROIs as a `(K, 5)` tensor (read on the
    /// CPU, no gradient).
    ///
    /// Errors: `rois` not `(K, 5)`, and those of [`forward_rows`](Self::forward_rows).
    pub fn forward(&self, features: &[Tensor], rois: &Tensor) -> Result<Tensor> {
        self.forward_rows(features, &roi_rows(rois)?)
    }
}

/// Builds a [`MultiScaleRoiAlign`] for `features` and `image_shapes` (torchvision's defaults:
/// canonical scale 224, level 4) and pools `rois` with it.
///
/// Errors: those of [`MultiScaleRoiAlign::new`] and [`MultiScaleRoiAlign::forward`].
pub fn multi_scale_roi_align(
    features: &[Tensor],
    rois: &Tensor,
    image_shapes: &[(usize, usize)],
    output_size: (usize, usize),
    sampling_ratio: i64,
) -> Result<Tensor> {
    let mut sizes = Vec::with_capacity(features.len());
    for (l, f) in features.iter().enumerate() {
        let d = f.dims();
        if d.len() != 4 {
            return Err(RcnnError::Shape(format!(
                "level {l}: {d:?}, expected (N, C, H, W)"
            )));
        }
        sizes.push((d[2], d[3]));
    }
    MultiScaleRoiAlign::new(&sizes, image_shapes, output_size, sampling_ratio, 224.0)?
        .forward(features, rois)
}
