//! Image preprocessing shared by training and `d3g predict`: decode, crop, resize, and
//! ImageNet normalisation into CHW `f32`.
//!
//! Images are opened by content, not by extension: a PNG named `.jpg` (or a JPEG named
//! `_rgb.png`) is read as what it is.

use std::fs::File;
use std::io::BufReader;
use std::path::Path;

use image::imageops::{self, FilterType};
use image::RgbImage;

use crate::error::{DataError, Result};
use crate::limits;

/// ImageNet channel means (RGB), as DETR / D3G normalise.
pub const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
/// ImageNet channel standard deviations (RGB).
pub const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];

/// Opens an image file with its format taken from the file's first bytes (the extension
/// decides only when the content matches no known format).
pub fn image_reader(path: &Path) -> Result<image::ImageReader<BufReader<File>>> {
    image::ImageReader::open(path)
        .and_then(|reader| reader.with_guessed_format())
        .map_err(|e| DataError::io(path, e))
}

/// Decodes an image file (format by content) as 8-bit RGB. Its size, from the header, must
/// be within [`MAX_IMAGE_SIDE`](crate::limits::MAX_IMAGE_SIDE) and
/// [`MAX_IMAGE_PIXELS`](crate::limits::MAX_IMAGE_PIXELS) before it is decoded.
pub fn load_rgb(path: &Path) -> Result<RgbImage> {
    dimensions(path)?;
    let img = image_reader(path)?
        .decode()
        .map_err(|source| DataError::Image {
            path: path.to_path_buf(),
            source,
        })?;
    Ok(img.into_rgb8())
}

/// Width and height of an image file (format by content), reading only its header; a size
/// beyond [`crate::limits`] is an error ([`DataError::TooLarge`]).
pub fn dimensions(path: &Path) -> Result<(u32, u32)> {
    let (width, height) =
        image_reader(path)?
            .into_dimensions()
            .map_err(|source| DataError::Image {
                path: path.to_path_buf(),
                source,
            })?;
    check_size(path, "the image", (width, height))?;
    Ok((width, height))
}

/// Refuses `what` (an image or depth map of `path`) of `width × height` pixels beyond
/// [`crate::limits`].
pub(crate) fn check_size(path: &Path, what: &str, (width, height): (u32, u32)) -> Result<()> {
    limits::check_image_size(width.into(), height.into()).map_err(|problem| DataError::TooLarge {
        path: path.to_path_buf(),
        problem: format!("{what} is {problem}"),
    })
}

/// Crops `[x0, y0, w, h]` (clamped to the image).
pub fn crop(image: &RgbImage, [x0, y0, w, h]: [u32; 4]) -> RgbImage {
    let x0 = x0.min(image.width());
    let y0 = y0.min(image.height());
    let w = w.min(image.width() - x0);
    let h = h.min(image.height() - y0);
    imageops::crop_imm(image, x0, y0, w, h).to_image()
}

/// Resizes to `size × size` (triangle filter; a no-op copy when already that size).
pub fn resize_square(image: &RgbImage, size: u32) -> RgbImage {
    if image.width() == size && image.height() == size {
        return image.clone();
    }
    imageops::resize(image, size, size, FilterType::Triangle)
}

/// CHW `f32` ImageNet-normalised planes of an RGB image.
pub fn normalize(image: &RgbImage) -> Vec<f32> {
    let plane = (image.width() * image.height()) as usize;
    let mut out = vec![0.0f32; 3 * plane];
    for (i, px) in image.pixels().enumerate() {
        for c in 0..3 {
            out[c * plane + i] = (f32::from(px[c]) / 255.0 - IMAGENET_MEAN[c]) / IMAGENET_STD[c];
        }
    }
    out
}

/// Resizes to `size × size` and normalises: returns the CHW planes and the scale factors
/// `(size / width, size / height)` that map original pixel coordinates into the model frame.
pub fn to_model_input(image: &RgbImage, size: u32) -> (Vec<f32>, f32, f32) {
    let scale_x = size as f32 / image.width().max(1) as f32;
    let scale_y = size as f32 / image.height().max(1) as f32;
    (normalize(&resize_square(image, size)), scale_x, scale_y)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn normalisation_and_scales() {
        let img = RgbImage::from_pixel(4, 2, image::Rgb([255, 0, 124]));
        let (x, sx, sy) = to_model_input(&img, 8);
        assert_eq!(x.len(), 3 * 64);
        assert_eq!((sx, sy), (2.0, 4.0));
        assert!((x[0] - (1.0 - 0.485) / 0.229).abs() < 1e-5);
        assert!((x[64] - (0.0 - 0.456) / 0.224).abs() < 1e-5);
        assert!((x[128] - (124.0 / 255.0 - 0.406) / 0.225).abs() < 1e-4);
    }

    #[test]
    fn crop_is_clamped() {
        let img = RgbImage::from_fn(6, 4, |x, y| image::Rgb([x as u8, y as u8, 0]));
        let c = crop(&img, [1, 0, 4, 4]);
        assert_eq!(c.dimensions(), (4, 4));
        assert_eq!(c.get_pixel(0, 3).0, [1, 3, 0]);
        assert_eq!(crop(&img, [5, 0, 4, 4]).dimensions(), (1, 4));
    }

    #[test]
    fn the_format_comes_from_the_content_not_the_extension() {
        let dir = tempfile::tempdir().unwrap();
        let img = RgbImage::from_fn(5, 3, |x, y| image::Rgb([40 * x as u8, 60 * y as u8, 7]));
        // PNG bytes under a JPEG name: read losslessly as the PNG they are.
        let png_as_jpg = dir.path().join("photo.jpg");
        img.save_with_format(&png_as_jpg, image::ImageFormat::Png)
            .unwrap();
        assert_eq!(load_rgb(&png_as_jpg).unwrap(), img);
        assert_eq!(dimensions(&png_as_jpg).unwrap(), (5, 3));
        // JPEG bytes under a PNG name.
        let jpg_as_png = dir.path().join("0_rgb.png");
        img.save_with_format(&jpg_as_png, image::ImageFormat::Jpeg)
            .unwrap();
        assert_eq!(load_rgb(&jpg_as_png).unwrap().dimensions(), (5, 3));
        assert_eq!(dimensions(&jpg_as_png).unwrap(), (5, 3));
    }

    #[test]
    fn corrupt_png_names_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("0_rgb.png");
        std::fs::write(&p, b"\x89PNG\r\n\x1a\nnot really").unwrap();
        let err = load_rgb(&p).unwrap_err().to_string();
        assert!(err.contains("0_rgb.png: image error"), "{err}");
    }
}
