//! detectron2's pixel input from our samples' ImageNet-normalised planes.
//!
//! Our loader (`d3g_data::Sample::image`) gives each RGB plane as `(v − m_c) / s_c` with `v`
//! in `[0, 1]`, `m = (0.485, 0.456, 0.406)`, `s = (0.229, 0.224, 0.225)`. detectron2's R-CNN
//! expects `255·v − M_c` with `MODEL.PIXEL_MEAN` `M = (103.53, 116.28, 123.675)` and std 1.
//! The D3G configuration keeps detectron2's BGR-ordered mean while feeding RGB images, so
//! plane 0 (red) loses 103.53 and plane 2 (blue) 123.675 (baselines spec §1): reproduced here,
//! since the converted detectron2 weights were trained that way. A fourth (depth) plane
//! passes through unchanged.

use candle_core::Tensor;
use d3g_model::batch_norm::channel_affine;

use crate::error::{RcnnError, Result};

/// The ImageNet mean of our loader, per RGB plane (`d3g_data::preprocess::IMAGENET_MEAN`).
pub const IMAGENET_MEAN: [f64; 3] = [0.485, 0.456, 0.406];
/// The ImageNet std of our loader, per RGB plane (`d3g_data::preprocess::IMAGENET_STD`).
pub const IMAGENET_STD: [f64; 3] = [0.229, 0.224, 0.225];
/// detectron2's `MODEL.PIXEL_MEAN` (BGR order), subtracted from the planes in their own
/// (RGB) order.
pub const DETECTRON2_PIXEL_MEAN: [f64; 3] = [103.53, 116.28, 123.675];

/// The per-plane `(scale, shift)` of [`detectron2_pixels`] for `planes` (3 or 4) planes.
pub fn detectron2_pixel_affine(planes: usize) -> Result<Vec<(f64, f64)>> {
    if !matches!(planes, 3 | 4) {
        return Err(RcnnError::Shape(format!(
            "pixel input: {planes} planes, expected 3 (RGB) or 4 (RGB-D)"
        )));
    }
    let mut affine: Vec<(f64, f64)> = (0..3)
        .map(|c| {
            let scale = 255.0 * IMAGENET_STD[c];
            (scale, 255.0 * IMAGENET_MEAN[c] - DETECTRON2_PIXEL_MEAN[c])
        })
        .collect();
    if planes == 4 {
        affine.push((1.0, 0.0));
    }
    Ok(affine)
}

/// `x` (B, 3 or 4, H, W) of ImageNet-normalised planes → detectron2's input: plane `c < 3`
/// becomes `255·(x·s_c + m_c) − M_c`, a depth plane stays as it is. One affine per plane, in
/// `x`'s dtype (differentiable, though the input rarely needs it).
pub fn detectron2_pixels(x: &Tensor) -> Result<Tensor> {
    let (_, c, _, _) = x.dims4()?;
    if !x.dtype().is_float() {
        return Err(RcnnError::Shape(format!(
            "pixel input must be a float tensor, got {:?}",
            x.dtype()
        )));
    }
    let affine = detectron2_pixel_affine(c)?;
    let dev = x.device();
    let (scale, shift): (Vec<f64>, Vec<f64>) = affine.into_iter().unzip();
    let scale = Tensor::new(scale, dev)?.to_dtype(x.dtype())?;
    let shift = Tensor::new(shift, dev)?.to_dtype(x.dtype())?;
    Ok(channel_affine(x, &scale, &shift, false)?)
}
