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
//! - **Sizes first**: a depth array's shape is read from its header and compared with the
//!   view (or image) it belongs to, and with [`crate::limits`], before its values are
//!   inflated.
//! - **A map without a single valid pixel** (all NaN, all zero) is used as it is, all
//!   missing, with a warning (`tracing`, once per file) naming the file: such a file is
//!   almost always a mistake (a wrong unit, a failed capture) that would otherwise go
//!   unnoticed.

use std::collections::HashSet;
use std::path::{Path, PathBuf};
use std::sync::{Mutex, OnceLock};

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

/// `W×H` of a `.npy` shape `[H, W]`; other ranks as `of shape [..]`.
fn shape_wh(shape: &[usize]) -> String {
    match shape {
        [rows, cols] => format!("{cols}×{rows}"),
        other => format!("of shape {other:?}"),
    }
}

/// Logs, once per file and process, that the depth map of `path` has no valid pixel.
fn warn_no_valid_pixel(path: &Path) {
    static WARNED: OnceLock<Mutex<HashSet<PathBuf>>> = OnceLock::new();
    let first = WARNED
        .get_or_init(|| Mutex::new(HashSet::new()))
        .lock()
        .map(|mut warned| warned.insert(path.to_path_buf()))
        .unwrap_or(true);
    if first {
        tracing::warn!(
            "{}: the depth map has no valid pixel (every value is 0, negative or not finite); \
             it is used as all missing",
            path.display()
        );
    }
}

/// Crops `[x0, y0, w, h]` of `depth` (H × W) and resizes it to `size × size` by nearest
/// neighbour; the crop must lie inside the array.
pub fn resize_nearest(depth: &Array2<f32>, [x0, y0, w, h]: [u32; 4], size: u32) -> Vec<f32> {
    let (size, w, h) = (size as usize, w.max(1) as usize, h.max(1) as usize);
    if depth.is_empty() {
        // Nothing measured: all missing.
        return vec![0.0; size * size];
    }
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
    let mut npz = Npz::open(path)?;
    // The shape from the header, before the values are inflated.
    let shape = npz.shape("depth")?;
    if shape != [height as usize, width as usize] {
        return Err(DataError::SizeMismatch {
            path: path.to_path_buf(),
            problem: format!(
                "depth is {} but the view is {width}×{height}",
                shape_wh(&shape)
            ),
        });
    }
    let depth = npz.array_f32("depth")?;
    let frame = crop.unwrap_or([0, 0, width, height]);
    let [x0, y0, w, h] = frame;
    if w == 0 || h == 0 || x0 + w > width || y0 + h > height {
        return Err(DataError::SizeMismatch {
            path: path.to_path_buf(),
            problem: format!("crop {frame:?} lies outside the {width}×{height} depth"),
        });
    }
    let plane = normalize(&resize_nearest(&depth, frame, size));
    if plane.median_cm.is_none() {
        warn_no_valid_pixel(path);
    }
    Ok(plane)
}

/// The unit of the values in a depth file.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DepthUnit {
    /// Millimetres (16-bit depth PNGs).
    Millimetres,
    /// Centimetres (MetaGraspNetV2's `.npz` views).
    Centimetres,
    /// Metres (`.npy` / `.npz` from most robot stacks).
    Metres,
}

impl DepthUnit {
    fn to_cm(self) -> f32 {
        match self {
            DepthUnit::Millimetres => 0.1,
            DepthUnit::Centimetres => 1.0,
            DepthUnit::Metres => 100.0,
        }
    }

    /// The unit a file of this extension is read in unless told otherwise: 16-bit PNG in
    /// millimetres, `.npy` and `.npz` in metres.
    pub fn default_for(path: &Path) -> DepthUnit {
        match extension(path).as_str() {
            "png" => DepthUnit::Millimetres,
            _ => DepthUnit::Metres,
        }
    }
}

impl std::str::FromStr for DepthUnit {
    type Err = String;

    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "mm" => Ok(DepthUnit::Millimetres),
            "cm" => Ok(DepthUnit::Centimetres),
            "m" => Ok(DepthUnit::Metres),
            other => Err(format!(
                "unknown depth unit {other:?} (expected mm, cm or m)"
            )),
        }
    }
}

fn extension(path: &Path) -> String {
    path.extension()
        .map(|e| e.to_string_lossy().to_ascii_lowercase())
        .unwrap_or_default()
}

/// Reads a depth map for `d3g predict` and returns it in centimetres (`H × W`): a
/// single-channel PNG (16-bit or 8-bit), a 2-d `.npy`, or the `depth` array of an `.npz`,
/// with values in `unit` (0, negative and non-finite values stay missing). An image is
/// recognised by its content whatever its extension; other files go by extension. A size
/// beyond [`crate::limits`] is refused from the file's header.
pub fn load_file(path: &Path, unit: DepthUnit) -> Result<Array2<f32>> {
    load_file_checked(path, unit, None)
}

/// [`load_file`] for the image `image` of `width × height` pixels: the depth map's size,
/// from its header, must be the image's before any value is read or decoded.
pub fn load_file_for(
    path: &Path,
    unit: DepthUnit,
    image: &Path,
    (width, height): (u32, u32),
) -> Result<Array2<f32>> {
    load_file_checked(path, unit, Some((image, width, height)))
}

fn load_file_checked(
    path: &Path,
    unit: DepthUnit,
    image: Option<(&Path, u32, u32)>,
) -> Result<Array2<f32>> {
    let bad = |problem: String| DataError::Depth {
        path: path.to_path_buf(),
        problem,
    };
    // The depth map's size, as its header states it, against the image's.
    let fits = |size: String, same: bool| match image {
        Some((image, width, height)) if !same => Err(DataError::SizeMismatch {
            path: path.to_path_buf(),
            problem: format!(
                "the depth map is {size}, its image {} is {width}×{height}",
                image.display()
            ),
        }),
        _ => Ok(()),
    };
    let same_shape =
        |shape: &[usize]| image.is_none_or(|(_, w, h)| shape == [h as usize, w as usize]);
    // An image is recognised by its content (or, failing that, an image extension), so a
    // depth PNG under another name is still read as one.
    let reader = crate::preprocess::image_reader(path)?;
    let raw: Array2<f32> = match extension(path).as_str() {
        _ if reader.format().is_some() => {
            let (w, h) = crate::preprocess::dimensions(path)?;
            fits(format!("{w}×{h}"), same_shape(&[h as usize, w as usize]))?;
            let img = reader.decode().map_err(|source| DataError::Image {
                path: path.to_path_buf(),
                source,
            })?;
            // The stored values themselves: `into_luma16` would rescale 8-bit values by 257.
            let (w, h, values): (u32, u32, Vec<f32>) = match img {
                image::DynamicImage::ImageLuma16(g) => (
                    g.width(),
                    g.height(),
                    g.pixels().map(|p| f32::from(p.0[0])).collect(),
                ),
                image::DynamicImage::ImageLuma8(g) => (
                    g.width(),
                    g.height(),
                    g.pixels().map(|p| f32::from(p.0[0])).collect(),
                ),
                other => {
                    return Err(bad(format!(
                        "a depth image has one 8- or 16-bit channel, this one is {:?}",
                        other.color()
                    )))
                }
            };
            Array2::from_shape_vec((h as usize, w as usize), values)
                .map_err(|e| bad(e.to_string()))?
        }
        // Sizes checked against the file before anything is allocated (`npz::read_npy_f32`).
        "npy" => {
            let shape = crate::npz::npy_shape(path)?;
            fits(shape_wh(&shape), same_shape(&shape))?;
            crate::npz::read_npy_f32(path)?
        }
        "npz" => {
            let mut npz = Npz::open(path)?;
            let shape = npz.shape("depth")?;
            fits(shape_wh(&shape), same_shape(&shape))?;
            npz.array_f32("depth")?
        }
        other => {
            return Err(bad(format!(
                "unknown depth format {other:?} (expected .png, .npy or .npz)"
            )))
        }
    };
    let (h, w) = raw.dim();
    fits(format!("{w}×{h}"), same_shape(&[h, w]))?;
    if !raw.iter().any(|&v| is_valid(v)) {
        warn_no_valid_pixel(path);
    }
    let scale = unit.to_cm();
    Ok(raw.mapv(|v| if is_valid(v) { v * scale } else { 0.0 }))
}

/// The depth plane of a whole depth map (cm, `H × W`, the image's size) resized to the model
/// input, as the loader makes it for a view without crop.
pub fn plane_of(depth_cm: &Array2<f32>, size: u32) -> DepthPlane {
    let (h, w) = depth_cm.dim();
    normalize(&resize_nearest(depth_cm, [0, 0, w as u32, h as u32], size))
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
    fn png_depth_keeps_its_stored_values_in_8_and_16_bits() {
        let dir = tempfile::tempdir().unwrap();
        let p16 = dir.path().join("d16.png");
        image::ImageBuffer::<image::Luma<u16>, _>::from_raw(2, 1, vec![1000u16, 0])
            .unwrap()
            .save(&p16)
            .unwrap();
        let p8 = dir.path().join("d8.png");
        image::GrayImage::from_raw(2, 1, vec![200u8, 0])
            .unwrap()
            .save(&p8)
            .unwrap();
        // Millimetres to centimetres; 0 stays missing.
        let d16 = load_file(&p16, DepthUnit::default_for(&p16)).unwrap();
        assert_eq!(d16.iter().copied().collect::<Vec<_>>(), vec![100.0, 0.0]);
        let d8 = load_file(&p8, DepthUnit::Centimetres).unwrap();
        assert_eq!(d8.iter().copied().collect::<Vec<_>>(), vec![200.0, 0.0]);
        let rgb = dir.path().join("rgb.png");
        image::RgbImage::new(2, 1).save(&rgb).unwrap();
        let err = load_file(&rgb, DepthUnit::Millimetres)
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("rgb.png") && err.contains("one 8- or 16-bit channel"),
            "{err}"
        );
    }

    #[test]
    fn a_depth_png_is_read_by_content_whatever_its_name() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("depth.npy");
        image::ImageBuffer::<image::Luma<u16>, _>::from_raw(2, 1, vec![1000u16, 0])
            .unwrap()
            .save_with_format(&p, image::ImageFormat::Png)
            .unwrap();
        let d = load_file(&p, DepthUnit::Millimetres).unwrap();
        assert_eq!(d.iter().copied().collect::<Vec<_>>(), vec![100.0, 0.0]);
    }

    #[test]
    fn flip_mirrors_each_row() {
        let mut p = vec![1, 2, 3, 4, 5, 6];
        flip_horizontal(&mut p, 3);
        assert_eq!(p, vec![3, 2, 1, 6, 5, 4]);
    }

    #[test]
    fn a_forged_npy_header_is_an_error_not_an_allocation() {
        // A valid v1.0 header claiming 100000 × 100000 f32 values, followed by 16 bytes.
        let dict = "{'descr': '<f4', 'fortran_order': False, 'shape': (100000, 100000), }";
        let mut header = dict.to_string();
        while !(10 + header.len() + 1).is_multiple_of(64) {
            header.push(' ');
        }
        header.push('\n');
        let mut bytes = b"\x93NUMPY\x01\x00".to_vec();
        bytes.extend_from_slice(&(header.len() as u16).to_le_bytes());
        bytes.extend_from_slice(header.as_bytes());
        bytes.extend_from_slice(&[0u8; 16]);
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("forged.npy");
        std::fs::write(&path, bytes).unwrap();
        let err = load_file(&path, DepthUnit::Metres).unwrap_err().to_string();
        assert!(err.contains("forged.npy"), "{err}");
    }
}
