//! detectron2's `DefaultAnchorGenerator`: the anchors of every FPN level, in the order the
//! RPN head's flattened outputs use.
//!
//! **Cell anchors.** Per level, for each size `s` (outer loop) and each aspect ratio `r`
//! (inner loop): area `s²`, `w = √(area / r)`, `h = r · w`, anchor `(−w/2, −h/2, w/2, h/2)`,
//! computed in `f64` and stored as `f32` (detectron2 builds them with Python floats and
//! converts; unlike torchvision's generator it does not round them).
//!
//! **Grid anchors.** A level of stride `t` and feature size `H × W` has the shifts
//! `x = offset · t + t · i` (`i < W`) and `y = offset · t + t · j` (`j < H`); its anchors are
//! ordered by location, row-major (`y` outer, `x` inner), then by cell anchor:
//! anchor `(j · W + i) · A + a` is cell anchor `a` shifted by `(x_i, y_j, x_i, y_j)` (an
//! `f32` addition, as detectron2). The levels follow one another in the order of the
//! features (p2 … p6).
//!
//! Anchors depend only on the feature sizes, so [`AnchorGenerator::anchors`] keeps the last
//! result and hands it out again while the sizes stay the same.

use std::ops::Range;
use std::sync::{Arc, Mutex};

use serde::{Deserialize, Serialize};

use crate::boxes::Box4;
use crate::error::{RcnnError, Result};

/// The sizes, aspect ratios, strides and offset of the anchors.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AnchorConfig {
    /// Per level, the anchor sizes (square roots of the anchor areas, in pixels); every level
    /// must have as many (detectron2's `ANCHOR_GENERATOR.SIZES`, e.g. `[[32], [64], …]`).
    pub sizes: Vec<Vec<f32>>,
    /// Height / width ratios, shared by all levels (`ASPECT_RATIOS`).
    pub aspect_ratios: Vec<f32>,
    /// Per level, the feature stride in pixels (4, 8, 16, 32, 64 for p2 … p6).
    pub strides: Vec<usize>,
    /// Where in its cell the first anchor centre sits, as a fraction of the stride, in
    /// `[0, 1)` (`ANCHOR_GENERATOR.OFFSET`, 0 by default).
    pub offset: f32,
}

impl AnchorConfig {
    /// The paper's anchors: sizes 32, 64, 128, 256, 512 on p2 … p6 (strides 4 … 64), one
    /// size per level, aspect ratios 0.5, 1, 2, offset 0.
    pub fn paper() -> Self {
        Self::fpn_with_sizes(&[32.0, 64.0, 128.0, 256.0, 512.0])
    }

    /// One size per level on the FPN strides 4, 8, 16, … (as many levels as `sizes`), aspect
    /// ratios 0.5, 1, 2, offset 0.
    pub fn fpn_with_sizes(sizes: &[f32]) -> Self {
        Self {
            sizes: sizes.iter().map(|&s| vec![s]).collect(),
            aspect_ratios: vec![0.5, 1.0, 2.0],
            strides: (0..sizes.len()).map(|l| 4usize << l).collect(),
            offset: 0.0,
        }
    }

    /// The number of levels.
    pub fn num_levels(&self) -> usize {
        self.sizes.len()
    }

    /// The anchors per location `A` (sizes per level × aspect ratios).
    pub fn num_cell_anchors(&self) -> usize {
        self.sizes.first().map_or(0, Vec::len) * self.aspect_ratios.len()
    }

    /// Checks the configuration.
    ///
    /// # Errors
    /// [`RcnnError::Param`] for no level, a stride per level missing, levels with different
    /// size counts, a size, ratio or stride that is not positive and finite, or an offset
    /// outside `[0, 1)`.
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(RcnnError::Param(format!("anchor config: {m}")));
        if self.sizes.is_empty() {
            return bad("no level".into());
        }
        if self.strides.len() != self.sizes.len() {
            return bad(format!(
                "{} strides for {} levels",
                self.strides.len(),
                self.sizes.len()
            ));
        }
        let per_level = self.sizes[0].len();
        if per_level == 0 || self.sizes.iter().any(|s| s.len() != per_level) {
            return bad(format!(
                "every level needs the same positive number of sizes, got {:?}",
                self.sizes
            ));
        }
        let positive = |v: f32| v.is_finite() && v > 0.0;
        if !self.sizes.iter().flatten().all(|&s| positive(s)) {
            return bad(format!("sizes {:?} must be positive", self.sizes));
        }
        if self.aspect_ratios.is_empty() || !self.aspect_ratios.iter().all(|&r| positive(r)) {
            return bad(format!(
                "aspect ratios {:?} must be positive (and at least one)",
                self.aspect_ratios
            ));
        }
        if self.strides.contains(&0) {
            return bad(format!("strides {:?} must be positive", self.strides));
        }
        if !(0.0..1.0).contains(&self.offset) {
            return bad(format!("offset {} is not in [0, 1)", self.offset));
        }
        Ok(())
    }
}

impl Default for AnchorConfig {
    fn default() -> Self {
        Self::paper()
    }
}

/// The cell anchors of one level, centred on the origin: sizes outer, aspect ratios inner
/// (see the [module docs](self)).
pub fn cell_anchors(sizes: &[f32], aspect_ratios: &[f32]) -> Vec<Box4> {
    let mut out = Vec::with_capacity(sizes.len() * aspect_ratios.len());
    for &size in sizes {
        let area = f64::from(size) * f64::from(size);
        for &ratio in aspect_ratios {
            let w = (area / f64::from(ratio)).sqrt();
            let h = f64::from(ratio) * w;
            out.push([
                (-w / 2.0) as f32,
                (-h / 2.0) as f32,
                (w / 2.0) as f32,
                (h / 2.0) as f32,
            ]);
        }
    }
    out
}

/// The anchors of one level of `stride` over a `(height, width)` feature map: `cell` shifted
/// to every location, location-major (row-major), cell anchor minor.
pub fn grid_anchors(
    cell: &[Box4],
    stride: usize,
    offset: f32,
    (height, width): (usize, usize),
) -> Vec<Box4> {
    let shift = |i: usize| (f64::from(offset) * stride as f64 + (stride * i) as f64) as f32;
    let mut out = Vec::with_capacity(height * width * cell.len());
    for j in 0..height {
        let y = shift(j);
        for i in 0..width {
            let x = shift(i);
            out.extend(
                cell.iter()
                    .map(|c| [c[0] + x, c[1] + y, c[2] + x, c[3] + y]),
            );
        }
    }
    out
}

/// The anchors of all levels, concatenated in level order.
#[derive(Debug, Clone, PartialEq)]
pub struct Anchors {
    /// Every anchor, level after level.
    pub boxes: Vec<Box4>,
    /// Each level's range in `boxes`.
    pub levels: Vec<Range<usize>>,
    /// The feature sizes `(height, width)` they were made for.
    pub feature_sizes: Vec<(usize, usize)>,
}

impl Anchors {
    /// The anchors of level `l`.
    pub fn level(&self, l: usize) -> &[Box4] {
        &self.boxes[self.levels[l].clone()]
    }
}

/// detectron2's `DefaultAnchorGenerator`; see the [module docs](self).
#[derive(Debug)]
pub struct AnchorGenerator {
    config: AnchorConfig,
    cells: Vec<Vec<Box4>>,
    last: Mutex<Option<Arc<Anchors>>>,
}

impl Clone for AnchorGenerator {
    fn clone(&self) -> Self {
        Self {
            config: self.config.clone(),
            cells: self.cells.clone(),
            last: Mutex::new(None),
        }
    }
}

impl AnchorGenerator {
    /// A generator for `config`.
    ///
    /// # Errors
    /// [`RcnnError::Param`] if the configuration is invalid ([`AnchorConfig::validate`]).
    pub fn new(config: AnchorConfig) -> Result<Self> {
        config.validate()?;
        let cells = config
            .sizes
            .iter()
            .map(|s| cell_anchors(s, &config.aspect_ratios))
            .collect();
        Ok(Self {
            config,
            cells,
            last: Mutex::new(None),
        })
    }

    /// The configuration.
    pub fn config(&self) -> &AnchorConfig {
        &self.config
    }

    /// The anchors per location `A`.
    pub fn num_cell_anchors(&self) -> usize {
        self.config.num_cell_anchors()
    }

    /// The cell anchors of level `l` (`None` past the last level).
    pub fn cell_anchors(&self, l: usize) -> Option<&[Box4]> {
        self.cells.get(l).map(Vec::as_slice)
    }

    /// The anchors for feature maps of `feature_sizes` (`(height, width)` per level, in
    /// level order), reused while the sizes do not change.
    ///
    /// # Errors
    /// [`RcnnError::LengthMismatch`] if there is not one size per level.
    pub fn anchors(&self, feature_sizes: &[(usize, usize)]) -> Result<Arc<Anchors>> {
        if feature_sizes.len() != self.cells.len() {
            return Err(RcnnError::LengthMismatch {
                what: "feature levels",
                got: feature_sizes.len(),
                expected: self.cells.len(),
            });
        }
        let mut last = self.last.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(a) = last.as_ref() {
            if a.feature_sizes == feature_sizes {
                return Ok(Arc::clone(a));
            }
        }
        let mut boxes = Vec::new();
        let mut levels = Vec::with_capacity(self.cells.len());
        for ((cell, &stride), &size) in self
            .cells
            .iter()
            .zip(&self.config.strides)
            .zip(feature_sizes)
        {
            let start = boxes.len();
            boxes.extend(grid_anchors(cell, stride, self.config.offset, size));
            levels.push(start..boxes.len());
        }
        let a = Arc::new(Anchors {
            boxes,
            levels,
            feature_sizes: feature_sizes.to_vec(),
        });
        *last = Some(Arc::clone(&a));
        Ok(a)
    }
}
