//! Depth as a model input: the `depth` array of a view's `.npz` (centimetres from the camera,
//! MGN-Sim, MGN-Real and the synthetic data alike) mapped into the model frame, normalised
//! and masked.
//!
//! - **Missing depth** is a value that is not finite or not positive (MGN-Real has zeros
//!   and NaN where the sensor saw nothing). Such pixels are marked invalid in the mask and
//!   hold 0 after normalisation, the value of a pixel at the view's median depth.
//! - **Resize** samples the nearest source pixel of each output pixel's centre, so a depth
//!   edge stays an edge and a missing pixel never blends into a valid one.
//! - **Normalisation**: `(d − median of the view's valid pixels) / 10 cm`. Relative to the
//!   view's own median, the values do not depend on how high the camera hangs above the bin
//!   (which differs between cameras, scenes and the synthetic generator's views); 10 cm is
//!   the scale of a few stacked objects, so the inputs stay near unit range. Positive values
//!   are farther from the camera than the median, i.e. lower in the bin.
//! - **Augmentation**: geometric only (the loader's horizontal flip mirrors the plane with
//!   the image); the colour jitter never touches depth.

use std::path::Path;

use ndarray::Array2;

use crate::error::{DataError, Result};
use crate::npz::Npz;

/// Centimetres of depth per unit of the normalised input.
pub const DEPTH_SCALE_CM: f32 = 10.0;

/// A depth plane in the model frame: `S × S` row-major normalised values and their mask.
#[derive(Clone, Debug, PartialEq)]
pub struct DepthPlane {
    /// Normalised depth ([module docs](self)); 0 where invalid.
    pub values: Vec<f32>,
    /// Whether the sensor measured the pixel.
    pub valid: Vec<bool>,
    /// The view's median valid depth in cm (`None`: no valid pixel at all).
    pub median_cm: Option<f32>,
}

/// Whether a raw depth value (cm) is a measurement.
pub fn is_valid(d: f32) -> bool {
    d.is_finite() && d > 0.0
}

/// Reads the `depth` array (cm) of a view's `.npz`.
pub fn load_npz(path: &Path) -> Result<Array2<f32>> {
    Npz::open(path)?.array_f32("depth")
}

/// Crops `[x0, y0, w, h]` of `depth` (H × W) and resizes it to `size × size` by nearest
/// neighbour; the crop must lie inside the array.
pub fn resize_nearest(depth: &Array2<f32>, [x0, y0, w, h]: [u32; 4], size: u32) -> Vec<f32> {
    let (size, w, h) = (size as usize, w.max(1) as usize, h.max(1) as usize);
    let (x0, y0) = (x0 as usize, y0 as usize);
    let src = |o: usize, n: usize| ((o as f64 + 0.5) * n as f64 / size as f64) as usize;
    let cols: Vec<usize> = (0..size).map(|x| x0 + src(x, w).min(w - 1)).collect();
    let mut out = Vec::with_capacity(size * size);
    for y in 0..size {
        let row = y0 + src(y, h).min(h - 1);
        out.extend(cols.iter().map(|&c| depth[[row, c]]));
    }
    out
}

/// Normalises a plane of raw depth (cm) as the [module docs](self) say.
pub fn normalize(raw_cm: &[f32]) -> DepthPlane {
    let valid: Vec<bool> = raw_cm.iter().map(|&d| is_valid(d)).collect();
    let mut measured: Vec<f32> = raw_cm.iter().copied().filter(|&d| is_valid(d)).collect();
    let median_cm = if measured.is_empty() {
        None
    } else {
        let mid = measured.len() / 2;
        let (_, m, _) = measured.select_nth_unstable_by(mid, f32::total_cmp);
        Some(*m)
    };
    let values = raw_cm
        .iter()
        .zip(&valid)
        .map(|(&d, &ok)| match (ok, median_cm) {
            (true, Some(m)) => (d - m) / DEPTH_SCALE_CM,
            _ => 0.0,
        })
        .collect();
    DepthPlane {
        values,
        valid,
        median_cm,
    }
}

/// The depth plane of a view whose `.npz` is `path`: the array must be `height × width`
/// (the frame of the view's labels), `crop` is cut out of it, the result is resized to
/// `size × size` and normalised.
pub fn load_plane(
    path: &Path,
    (width, height): (u32, u32),
    crop: Option<[u32; 4]>,
    size: u32,
) -> Result<DepthPlane> {
    let depth = load_npz(path)?;
    let (rows, cols) = depth.dim();
    if (rows, cols) != (height as usize, width as usize) {
        return Err(DataError::SizeMismatch {
            path: path.to_path_buf(),
            problem: format!("depth is {cols}×{rows} but the view is {width}×{height}"),
        });
    }
    let frame = crop.unwrap_or([0, 0, width, height]);
    let [x0, y0, w, h] = frame;
    if w == 0 || h == 0 || x0 + w > width || y0 + h > height {
        return Err(DataError::SizeMismatch {
            path: path.to_path_buf(),
            problem: format!("crop {frame:?} lies outside the {width}×{height} depth"),
        });
    }
    Ok(normalize(&resize_nearest(&depth, frame, size)))
}

/// Mirrors a row-major `size × size` plane left to right (the loader's flip).
pub fn flip_horizontal<T: Copy>(plane: &mut [T], size: usize) {
    for row in plane.chunks_exact_mut(size.max(1)) {
        row.reverse();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn missing_values_are_masked_and_sit_at_the_median() {
        let raw = [100.0, f32::NAN, 90.0, 0.0, 110.0, -3.0, f32::INFINITY];
        let p = normalize(&raw);
        assert_eq!(p.median_cm, Some(100.0));
        assert_eq!(
            p.valid,
            [true, false, true, false, true, false, false].to_vec()
        );
        assert_eq!(p.values, [0.0, 0.0, -1.0, 0.0, 1.0, 0.0, 0.0].to_vec());
    }

    #[test]
    fn a_view_without_depth_is_all_invalid_zeros() {
        let p = normalize(&[0.0, f32::NAN]);
        assert_eq!(p.median_cm, None);
        assert_eq!(p.values, vec![0.0, 0.0]);
        assert_eq!(p.valid, vec![false, false]);
    }

    #[test]
    fn nearest_resize_samples_pixel_centres_inside_the_crop() {
        // 4 × 6 array with value 10·row + col.
        let a = Array2::from_shape_fn((4, 6), |(r, c)| (10 * r + c) as f32);
        // Whole array to 2 × 2: centres at rows 1, 3 and columns 1.5 → 1, 4.5 → 4.
        assert_eq!(
            resize_nearest(&a, [0, 0, 6, 4], 2),
            vec![11.0, 14.0, 31.0, 34.0]
        );
        // Crop columns 2..4, rows 1..3 upsampled to 4 × 4.
        assert_eq!(
            resize_nearest(&a, [2, 1, 2, 2], 4),
            vec![
                12.0, 12.0, 13.0, 13.0, 12.0, 12.0, 13.0, 13.0, 22.0, 22.0, 23.0, 23.0, 22.0, 22.0,
                23.0, 23.0
            ]
        );
    }

    #[test]
    fn flip_mirrors_each_row() {
        let mut p = vec![1, 2, 3, 4, 5, 6];
        flip_horizontal(&mut p, 3);
        assert_eq!(p, vec![3, 2, 1, 6, 5, 4]);
    }
}
