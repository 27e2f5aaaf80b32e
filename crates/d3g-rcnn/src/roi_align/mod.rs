//! ROIAlign, as `torchvision.ops.roi_align` (forward; the gradient reaches the features).
//!
//! Torchvision's CPU kernel, per ROI `[b, x1, y1, x2, y2]`:
//!
//! - the ROI is scaled by `spatial_scale`, and with `aligned` shifted by half a pixel
//!   (`x1 * scale - 0.5`); without `aligned` its width and height are raised to at least 1;
//! - it is split into `ph × pw` bins; each bin is sampled on a `gh × gw` grid at the centres
//!   of its cells, `gh = sampling_ratio` when it is positive, else `ceil(roi_h / ph)`
//!   (likewise `gw`); the bin's value is the mean of the samples (divided by
//!   `max(gh·gw, 1)`);
//! - a sample is bilinear in the four pixels around it: a sample with `y < -1`, `y > H`,
//!   `x < -1` or `x > W` is 0; otherwise a negative coordinate is clamped to 0, and one at or
//!   past the last row (column) is clamped to it, `H - 1` (`W - 1`).
//!
//! Here that sampling is a table built on the CPU ([`SampleTable`]: for every sample the
//! four flat pixel indices and bilinear weights, pre-divided by the sample count, and the bin
//! they add to), and the pooling applies it to the features ([`pool`]): on the CPU in f32 and
//! f64 by a custom op (the `kernel` module: one pass per ROI forward, a deterministic
//! scatter per image and channel block backward); on other devices and dtypes by candle ops
//! ([`pool_composed`]: the features as `(N·H·W, C)`, `index_select` of the indices, times the
//! weights, `index_add` into `(K·ph·pw, C)`, then `(K, C, ph, pw)`), which materialise one
//! `C`-row per table entry. The table is a constant, so the gradient reaches the features
//! only, as in torchvision (which has no gradient w.r.t. the boxes). The table is computed in `f64`
//! whatever the feature dtype (torchvision computes it in the input's dtype), so `f32`
//! results agree with torchvision's to rounding, not to the bit.

use candle_core::{DType, Device, Tensor};

use crate::error::{RcnnError, Result};

mod kernel;

/// The parameters of [`roi_align`] (torchvision's arguments, `output_size` as `(ph, pw)`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RoiAlignConfig {
    /// `(ph, pw)`, the bins per ROI.
    pub output_size: (usize, usize),
    /// Scale from box coordinates to feature-map pixels (1/stride, e.g. 0.25 for p2).
    pub spatial_scale: f64,
    /// Samples per bin along each axis; 0 or negative: adaptive, `ceil(roi_size / bins)`.
    pub sampling_ratio: i64,
    /// Half-pixel offset (ROIAlignV2, detectron2's `ROIAlignV2`); `false` is the original
    /// ROIAlign.
    pub aligned: bool,
}

impl RoiAlignConfig {
    /// detectron2's box-head pooler: 7×7, adaptive sampling, aligned, at `spatial_scale`.
    pub fn v2_7x7(spatial_scale: f64) -> Self {
        Self {
            output_size: (7, 7),
            spatial_scale,
            sampling_ratio: 0,
            aligned: true,
        }
    }
}

/// The sampling of a set of ROIs on a `(N, C, H, W)` map, independent of `C` and of the
/// feature values: entry `e` adds `weight[e] × features[index[e]]` (a row of the
/// `(N·H·W, C)` view) to output row `bin[e]` (a row of `(K·ph·pw, C)`).
///
/// Samples out of the map are left out (torchvision gives them weight 0).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SampleTable {
    /// Flat pixel rows `(b·H + y)·W + x`.
    pub index: Vec<u32>,
    /// Output rows `(k·ph + i)·pw + j`.
    pub bin: Vec<u32>,
    /// Bilinear weights, divided by the bin's sample count.
    pub weight: Vec<f64>,
}

/// Bilinear corners of one sample, as torchvision's `pre_calc_for_bilinear_interpolate`:
/// `None` out of range, else the four `(y, x)` corners and weights.
fn bilinear(y: f64, x: f64, h: usize, w: usize) -> Option<[(usize, usize, f64); 4]> {
    let (hf, wf) = (h as f64, w as f64);
    if y < -1.0 || y > hf || x < -1.0 || x > wf {
        return None;
    }
    let mut y = y.max(0.0);
    let mut x = x.max(0.0);
    let mut y_low = y as usize;
    let mut x_low = x as usize;
    let y_high;
    let x_high;
    if y_low >= h - 1 {
        y_low = h - 1;
        y_high = h - 1;
        y = y_low as f64;
    } else {
        y_high = y_low + 1;
    }
    if x_low >= w - 1 {
        x_low = w - 1;
        x_high = w - 1;
        x = x_low as f64;
    } else {
        x_high = x_low + 1;
    }
    let ly = y - y_low as f64;
    let lx = x - x_low as f64;
    let (hy, hx) = (1.0 - ly, 1.0 - lx);
    Some([
        (y_low, x_low, hy * hx),
        (y_low, x_high, hy * lx),
        (y_high, x_low, ly * hx),
        (y_high, x_high, ly * lx),
    ])
}

impl SampleTable {
    /// The table of `rois` (`[batch, x1, y1, x2, y2]`, box coordinates) on an `n × h × w` map.
    ///
    /// Errors: an empty map or output size, a non-finite `spatial_scale`, a non-finite ROI
    /// coordinate, or a batch index that is not an integer in `0..n`.
    pub fn build(
        rois: &[[f64; 5]],
        n: usize,
        h: usize,
        w: usize,
        cfg: &RoiAlignConfig,
    ) -> Result<Self> {
        let (ph, pw) = cfg.output_size;
        if ph == 0 || pw == 0 {
            return Err(RcnnError::Param(format!("output size {ph}×{pw}")));
        }
        if n == 0 || h == 0 || w == 0 {
            return Err(RcnnError::Param(format!("empty feature map {n}×{h}×{w}")));
        }
        if !cfg.spatial_scale.is_finite() {
            return Err(RcnnError::Param(format!(
                "spatial_scale {}",
                cfg.spatial_scale
            )));
        }
        if n * h * w > u32::MAX as usize || rois.len() * ph * pw > u32::MAX as usize {
            return Err(RcnnError::Param("more than 2^32 pixels or bins".into()));
        }
        let offset = if cfg.aligned { 0.5 } else { 0.0 };
        let mut table = SampleTable::default();
        for (k, roi) in rois.iter().enumerate() {
            if roi.iter().any(|v| !v.is_finite()) {
                return Err(RcnnError::BadRoi {
                    index: k,
                    reason: format!("non-finite value in {roi:?}"),
                });
            }
            let b = roi[0];
            if b.fract() != 0.0 || b < 0.0 || b >= n as f64 {
                return Err(RcnnError::BadRoi {
                    index: k,
                    reason: format!("batch index {b} not in 0..{n}"),
                });
            }
            let base = b as usize * h * w;
            let start_w = roi[1] * cfg.spatial_scale - offset;
            let start_h = roi[2] * cfg.spatial_scale - offset;
            let end_w = roi[3] * cfg.spatial_scale - offset;
            let end_h = roi[4] * cfg.spatial_scale - offset;
            let mut roi_w = end_w - start_w;
            let mut roi_h = end_h - start_h;
            if !cfg.aligned {
                roi_w = roi_w.max(1.0);
                roi_h = roi_h.max(1.0);
            }
            let bin_h = roi_h / ph as f64;
            let bin_w = roi_w / pw as f64;
            let (grid_h, grid_w) = if cfg.sampling_ratio > 0 {
                (cfg.sampling_ratio, cfg.sampling_ratio)
            } else {
                (
                    (roi_h / ph as f64).ceil() as i64,
                    (roi_w / pw as f64).ceil() as i64,
                )
            };
            let count = (grid_h * grid_w).max(1) as f64;
            for i in 0..ph {
                for j in 0..pw {
                    let out_row = ((k * ph + i) * pw + j) as u32;
                    for iy in 0..grid_h.max(0) {
                        let y =
                            start_h + i as f64 * bin_h + (iy as f64 + 0.5) * bin_h / grid_h as f64;
                        for ix in 0..grid_w.max(0) {
                            let x = start_w
                                + j as f64 * bin_w
                                + (ix as f64 + 0.5) * bin_w / grid_w as f64;
                            let Some(corners) = bilinear(y, x, h, w) else {
                                continue;
                            };
                            for (yy, xx, wt) in corners {
                                table.index.push((base + yy * w + xx) as u32);
                                table.bin.push(out_row);
                                table.weight.push(wt / count);
                            }
                        }
                    }
                }
            }
        }
        Ok(table)
    }
}

/// `torchvision.ops.roi_align(input, rois, output_size, spatial_scale, sampling_ratio,
/// aligned)`: `input` `(N, C, H, W)` (any float dtype, any device), `rois` `(K, 5)` rows
/// `[batch, x1, y1, x2, y2]` (any float dtype; read on the CPU, no gradient), output
/// `(K, C, ph, pw)` in the dtype of `input`.
///
/// When no sample of any ROI falls on the map the output is zeros with no gradient path (a
/// zero gradient).
///
/// Errors: the shapes, and those of [`SampleTable::build`].
pub fn roi_align(input: &Tensor, rois: &Tensor, cfg: &RoiAlignConfig) -> Result<Tensor> {
    roi_align_rows(input, &roi_rows(rois)?, cfg)
}

/// The rows `[batch, x1, y1, x2, y2]` of a `(K, 5)` ROI tensor (any float dtype, read on the
/// CPU).
pub(crate) fn roi_rows(rois: &Tensor) -> Result<Vec<[f64; 5]>> {
    let dims = rois.dims();
    if dims.len() != 2 || dims[1] != 5 {
        return Err(RcnnError::Shape(format!("rois {dims:?}, expected (K, 5)")));
    }
    Ok(rois
        .to_dtype(DType::F64)?
        .to_vec2::<f64>()?
        .into_iter()
        .map(|r| [r[0], r[1], r[2], r[3], r[4]])
        .collect())
}

/// [`roi_align`] with the ROIs as rows `[batch, x1, y1, x2, y2]`.
pub fn roi_align_rows(input: &Tensor, rois: &[[f64; 5]], cfg: &RoiAlignConfig) -> Result<Tensor> {
    let dims = input.dims();
    if dims.len() != 4 {
        return Err(RcnnError::Shape(format!(
            "input {dims:?}, expected (N, C, H, W)"
        )));
    }
    let (n, _, h, w) = (dims[0], dims[1], dims[2], dims[3]);
    let table = SampleTable::build(rois, n, h, w, cfg)?;
    pool(input, &table, rois.len(), cfg.output_size)
}

/// Pools `input` `(N, C, H, W)` with a prebuilt `table` of `k` ROIs into `(k, C, ph, pw)`:
/// by the CPU kernel for f32 and f64 CPU tensors, else by [`pool_composed`].
///
/// Errors: `input` not of rank 4, a table built for another map or ROI count (an entry out
/// of range), or a candle failure.
pub fn pool(
    input: &Tensor,
    table: &SampleTable,
    k: usize,
    output_size: (usize, usize),
) -> Result<Tensor> {
    check_rank4(input)?;
    if kernel::runs(input) {
        kernel::pool(input, table, k, output_size)
    } else {
        pool_composed(input, table, k, output_size)
    }
}

fn check_rank4(input: &Tensor) -> Result<()> {
    let dims = input.dims();
    if dims.len() != 4 {
        return Err(RcnnError::Shape(format!(
            "input {dims:?}, expected (N, C, H, W)"
        )));
    }
    Ok(())
}

/// [`pool`] as candle ops on any device and dtype (`index_select`, multiply, `index_add`;
/// differentiable through candle's own backward), the path that devices other than the CPU
/// take.
///
/// Errors: `input` not of rank 4, or a candle failure (a table built for another map).
pub fn pool_composed(
    input: &Tensor,
    table: &SampleTable,
    k: usize,
    (ph, pw): (usize, usize),
) -> Result<Tensor> {
    check_rank4(input)?;
    let dims = input.dims();
    let (n, c, h, w) = (dims[0], dims[1], dims[2], dims[3]);
    let (dtype, dev) = (input.dtype(), input.device());
    if table.index.is_empty() {
        return Ok(Tensor::zeros((k, c, ph, pw), dtype, dev)?);
    }
    let len = table.index.len();
    let flat = input
        .permute((0, 2, 3, 1))?
        .contiguous()?
        .reshape((n * h * w, c))?;
    let index = Tensor::from_slice(&table.index, len, dev)?;
    let bin = Tensor::from_slice(&table.bin, len, dev)?;
    let weight = Tensor::from_slice(&table.weight, (len, 1), dev)?.to_dtype(dtype)?;
    let samples = flat.index_select(&index, 0)?.broadcast_mul(&weight)?;
    let out = Tensor::zeros((k * ph * pw, c), dtype, dev)?.index_add(&bin, &samples, 0)?;
    Ok(out
        .reshape((k, ph, pw, c))?
        .permute((0, 3, 1, 2))?
        .contiguous()?)
}

/// The `(N, C, H, W)` of each of `features`, checked to be rank 4 and to agree in `N`, `C`,
/// dtype and device (`what` names them in the error).
pub(crate) fn level_dims(
    features: &[Tensor],
    what: &str,
) -> Result<Vec<(usize, usize, usize, usize)>> {
    let mut dims = Vec::with_capacity(features.len());
    for (l, f) in features.iter().enumerate() {
        let d = f.dims();
        let first = &features[0];
        if d.len() != 4
            || d[..2] != first.dims()[..2]
            || f.dtype() != first.dtype()
            || !f.device().same_device(first.device())
        {
            return Err(RcnnError::Shape(format!(
                "{what} level {l}: {d:?} {:?}, level 0: {:?} {:?} (rank 4; N, C, dtype and device must agree)",
                f.dtype(),
                first.dims(),
                first.dtype()
            )));
        }
        dims.push((d[0], d[1], d[2], d[3]));
    }
    Ok(dims)
}

/// Pools `rois` (rows `[batch, x1, y1, x2, y2]`) each on its level `levels[i]` of `features`
/// (maps of `dims`, [`level_dims`]) with `cfg_of(level)`, into `(K, C, ph, pw)` in input
/// order (`output_size` `(ph, pw)`, every level's). A bad ROI's error names its input row.
pub(crate) fn pool_by_level(
    features: &[Tensor],
    dims: &[(usize, usize, usize, usize)],
    rois: &[[f64; 5]],
    levels: &[usize],
    output_size: (usize, usize),
    cfg_of: impl Fn(usize) -> RoiAlignConfig,
) -> Result<Tensor> {
    let (n, c) = (dims[0].0, dims[0].1);
    let k = rois.len();
    let (dtype, dev) = (features[0].dtype(), features[0].device());
    let mut parts = Vec::new();
    for (l, feat) in features.iter().enumerate() {
        let idx: Vec<usize> = (0..k).filter(|&i| levels[i] == l).collect();
        if idx.is_empty() {
            continue;
        }
        let level_rois: Vec<[f64; 5]> = idx.iter().map(|&i| rois[i]).collect();
        let cfg = cfg_of(l);
        let (_, _, h, w) = dims[l];
        let table = SampleTable::build(&level_rois, n, h, w, &cfg).map_err(|e| match e {
            RcnnError::BadRoi { index, reason } => RcnnError::BadRoi {
                index: idx[index],
                reason,
            },
            e => e,
        })?;
        parts.push((idx, pool(feat, &table, level_rois.len(), output_size)?));
    }
    assemble(parts, (k, c), output_size, dtype, dev)
}

/// The pooled maps of ROI subsets, each `(idx.len(), C, ph, pw)` for the ROIs `idx` of
/// `0..k` (together every ROI once), put back in ROI order: `(k, C, ph, pw)`. With no parts,
/// zeros of `(k, c, ph, pw)` in `dtype` on `dev`.
pub(crate) fn assemble(
    parts: Vec<(Vec<usize>, Tensor)>,
    (k, c): (usize, usize),
    (ph, pw): (usize, usize),
    dtype: DType,
    dev: &Device,
) -> Result<Tensor> {
    if parts.is_empty() {
        return Ok(Tensor::zeros((k, c, ph, pw), dtype, dev)?);
    }
    let mut order = Vec::with_capacity(k);
    let mut maps = Vec::with_capacity(parts.len());
    for (idx, t) in parts {
        order.extend(idx);
        maps.push(t);
    }
    if order.len() != k {
        return Err(RcnnError::Shape(format!(
            "{} pooled ROIs, expected {k}",
            order.len()
        )));
    }
    let all = if maps.len() == 1 {
        maps.pop().expect("one part")
    } else {
        Tensor::cat(&maps, 0)?
    };
    if order.iter().enumerate().all(|(i, &r)| i == r) {
        return Ok(all);
    }
    let mut at = vec![0u32; k];
    for (pos, &r) in order.iter().enumerate() {
        at[r] = pos as u32;
    }
    let at = Tensor::from_vec(at, k, dev)?;
    Ok(all.index_select(&at, 0)?.contiguous()?)
}
