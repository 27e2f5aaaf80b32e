//! detectron2's mask head (`MaskRCNNConvUpsampleHead`), its targets
//! (`BitMasks.crop_and_resize`) and its loss (`mask_rcnn_loss`).
//!
//! Layers, under detectron2's names below `roi_heads.mask_head`: `mask_fcn1 … mask_fcnN`
//! (3×3, padding 1, `C → D` then `D → D`, ReLU), `deconv` (`ConvTranspose2d` `D → D`, kernel 2,
//! stride 2, ReLU; weight `(D_in, D_out, 2, 2)` as PyTorch), `predictor` (1×1 `D → K`, one mask
//! per class). `(F, C, 14, 14)` pooled maps give `(F, K, 28, 28)` mask logits. Initialisation
//! as detectron2: `c2_msra_fill` (normal, std `sqrt(2 / fan_out)`, PyTorch's fan-out
//! `size(0)·k·k`) for the convolutions and the deconvolution, normal std 0.001 for the
//! predictor, biases 0.
//!
//! The 3×3 and 1×1 convolutions are `d3g_model`'s [`Conv2d`] (gemm
//! forward and backward on the CPU). A 2×2 stride-2 transposed convolution writes every input
//! pixel to its own 2×2 output block, so it is computed exactly as one matrix product
//! ([`conv_transpose_2x2`]): `(F·H·W, D_in) × (D_in, D_out·4)`, then the blocks interleaved;
//! its gradient is the matmul's.
//!
//! Targets ([`crop_and_resize`], [`mask_targets`]): the matched object's 0/1 mask ROIAligned to
//! `side × side` at the ROI box (scale 1, adaptive sampling, aligned), in plain Rust with the
//! [`SampleTable`] of [`roi_align`](crate::roi_align()), then thresholded at ≥ 0.5.
//!
//! Loss ([`mask_rcnn_loss`]): the mean binary cross-entropy with logits over the foreground ROIs
//! × side × side of each ROI's gt-class channel, in the stable composed form
//! `max(x, 0) − x·z + log(1 + exp(−|x|))`.

use candle_core::{Module, Tensor};
use candle_nn::{Init, VarBuilder};
use d3g_model::conv::{Conv2d, Conv2dConfig};

use crate::boxes::Box4;
use crate::error::{RcnnError, Result};
use crate::roi_align::{RoiAlignConfig, SampleTable};
use crate::targets::InstanceMasks;

/// The mask head's layers; see the [module docs](self).
#[derive(Debug, Clone)]
pub struct MaskHead {
    fcn: Vec<Conv2d>,
    deconv_weight: Tensor,
    deconv_bias: Tensor,
    predictor: Conv2d,
    in_channels: usize,
    num_classes: usize,
}

fn conv(
    cin: usize,
    cout: usize,
    kernel: usize,
    padding: usize,
    init: Init,
    vb: VarBuilder,
) -> Result<Conv2d> {
    let w = vb.get_with_hints((cout, cin, kernel, kernel), "weight", init)?;
    let b = vb.get_with_hints(cout, "bias", Init::Const(0.0))?;
    let cfg = Conv2dConfig {
        padding,
        ..Default::default()
    };
    Ok(Conv2d::from_tensors(w, Some(b), cfg)?)
}

fn msra(fan_out: usize) -> Init {
    Init::Randn {
        mean: 0.0,
        stdev: (2.0 / fan_out as f64).sqrt(),
    }
}

impl MaskHead {
    /// The head on `in_channels`-channel pooled maps, `num_conv` convolutions of `conv_dim`
    /// channels, for `num_classes` classes, built from `vb` at `roi_heads.mask_head`.
    ///
    /// # Errors
    /// [`RcnnError::Param`] for a zero size; [`RcnnError::Candle`] for missing or misshapen
    /// parameters.
    pub fn new(
        in_channels: usize,
        conv_dim: usize,
        num_conv: usize,
        num_classes: usize,
        vb: VarBuilder,
    ) -> Result<Self> {
        if in_channels == 0 || conv_dim == 0 || num_classes == 0 {
            return Err(RcnnError::Param(format!(
                "mask head sizes must be positive: {in_channels} channels, {conv_dim} wide, {num_classes} classes"
            )));
        }
        let mut fcn = Vec::with_capacity(num_conv);
        let mut cin = in_channels;
        for i in 0..num_conv {
            let name = format!("mask_fcn{}", i + 1);
            fcn.push(conv(cin, conv_dim, 3, 1, msra(conv_dim * 9), vb.pp(name))?);
            cin = conv_dim;
        }
        let dvb = vb.pp("deconv");
        let deconv_weight = dvb.get_with_hints((cin, conv_dim, 2, 2), "weight", msra(cin * 4))?;
        let deconv_bias = dvb.get_with_hints(conv_dim, "bias", Init::Const(0.0))?;
        let predictor = conv(
            conv_dim,
            num_classes,
            1,
            0,
            Init::Randn {
                mean: 0.0,
                stdev: 0.001,
            },
            vb.pp("predictor"),
        )?;
        Ok(Self {
            fcn,
            deconv_weight,
            deconv_bias,
            predictor,
            in_channels,
            num_classes,
        })
    }

    /// The class count `K`.
    pub fn num_classes(&self) -> usize {
        self.num_classes
    }

    /// Mask logits `(F, K, 2s, 2s)` of pooled maps `(F, C, s, s)`.
    ///
    /// # Errors
    /// [`RcnnError::Shape`] for an input of another rank or channel count; candle failures.
    pub fn forward(&self, pooled: &Tensor) -> Result<Tensor> {
        let (f, c, h, w) = pooled
            .dims4()
            .map_err(|_| RcnnError::Shape(format!("mask head input {:?}", pooled.dims())))?;
        if c != self.in_channels {
            return Err(RcnnError::Shape(format!(
                "mask head input {:?}, expected {} channels",
                pooled.dims(),
                self.in_channels
            )));
        }
        if f == 0 {
            return Ok(Tensor::zeros(
                (0, self.num_classes, 2 * h, 2 * w),
                pooled.dtype(),
                pooled.device(),
            )?);
        }
        let mut x = pooled.clone();
        for layer in &self.fcn {
            x = layer.forward(&x)?.relu()?;
        }
        let x = conv_transpose_2x2(&x, &self.deconv_weight, &self.deconv_bias)?.relu()?;
        Ok(self.predictor.forward(&x)?)
    }
}

/// `torch.nn.functional.conv_transpose2d(x, weight, bias, stride=2)` for a 2×2 kernel:
/// `x` `(N, Cin, H, W)`, `weight` `(Cin, Cout, 2, 2)`, `bias` `(Cout)`, output
/// `(N, Cout, 2H, 2W)` with `out[n, o, 2i + a, 2j + b] = bias[o] + Σ_c x[n, c, i, j] ·
/// weight[c, o, a, b]`, as one matrix product (differentiable w.r.t. all three).
///
/// # Errors
/// Shapes that do not fit; candle failures.
pub fn conv_transpose_2x2(x: &Tensor, weight: &Tensor, bias: &Tensor) -> Result<Tensor> {
    let (n, cin, h, w) = x.dims4()?;
    let (wc, cout, kh, kw) = weight.dims4()?;
    if wc != cin || kh != 2 || kw != 2 || bias.dims() != [cout] {
        return Err(RcnnError::Shape(format!(
            "transposed convolution of {:?} with weight {:?} and bias {:?}: expected weight ({cin}, Cout, 2, 2) and bias (Cout)",
            x.dims(),
            weight.dims(),
            bias.dims()
        )));
    }
    let rows = x.permute((0, 2, 3, 1))?.reshape((n * h * w, cin))?;
    let y = rows.matmul(&weight.reshape((cin, cout * 4))?)?;
    let y = y
        .reshape((n, h, w, cout, 2, 2))?
        .permute((0, 3, 1, 4, 2, 5))?
        .reshape((n, cout, 2 * h, 2 * w))?;
    Ok(y.broadcast_add(&bias.reshape((1, cout, 1, 1))?)?)
}

/// detectron2's `BitMasks.crop_and_resize` before its threshold: for ROI `i`, object
/// `objects[i]`'s 0/1 mask of `masks` ROIAligned at `boxes[i]` (mask pixels, scale 1, sampling
/// ratio 0, aligned) to `side × side`; row-major values, ROI after ROI.
///
/// # Errors
/// `objects` and `boxes` of different lengths, a zero side, an empty mask, a non-finite box.
pub fn crop_and_resize(
    masks: &InstanceMasks,
    objects: &[usize],
    boxes: &[Box4],
    side: usize,
) -> Result<Vec<f32>> {
    if objects.len() != boxes.len() {
        return Err(RcnnError::LengthMismatch {
            what: "mask objects",
            got: objects.len(),
            expected: boxes.len(),
        });
    }
    let (h, w) = masks.size;
    let cfg = RoiAlignConfig {
        output_size: (side, side),
        spatial_scale: 1.0,
        sampling_ratio: 0,
        aligned: true,
    };
    let mut out = vec![0f32; boxes.len() * side * side];
    for (i, (&k, b)) in objects.iter().zip(boxes).enumerate() {
        let roi = [0.0, b[0].into(), b[1].into(), b[2].into(), b[3].into()];
        let table = SampleTable::build(&[roi], 1, h, w, &cfg).map_err(|e| match e {
            RcnnError::BadRoi { reason, .. } => RcnnError::BadRoi { index: i, reason },
            e => e,
        })?;
        let want = k + 1;
        let mut acc = vec![0f64; side * side];
        for ((&p, &bin), &wt) in table.index.iter().zip(&table.bin).zip(&table.weight) {
            if usize::from(masks.labels[p as usize]) == want {
                acc[bin as usize] += wt;
            }
        }
        for (o, v) in out[i * side * side..(i + 1) * side * side]
            .iter_mut()
            .zip(acc)
        {
            *o = v as f32;
        }
    }
    Ok(out)
}

/// The mask targets: [`crop_and_resize`] thresholded at ≥ 0.5, as 0/1 values.
///
/// # Errors
/// Those of [`crop_and_resize`].
pub fn mask_targets(
    masks: &InstanceMasks,
    objects: &[usize],
    boxes: &[Box4],
    side: usize,
) -> Result<Vec<f32>> {
    Ok(crop_and_resize(masks, objects, boxes, side)?
        .into_iter()
        .map(|v| if v >= 0.5 { 1.0 } else { 0.0 })
        .collect())
}

/// `mask_rcnn_loss`: the mean BCE with logits of `logits` `(F, K, S, S)`, channel `classes[i]`
/// of ROI `i`, against `targets` `(F, S, S)` (0/1); 0 (with a zero gradient) when `F = 0`.
///
/// # Errors
/// Shapes that do not fit, a class not below `K`; candle failures.
pub fn mask_rcnn_loss(logits: &Tensor, classes: &[usize], targets: &Tensor) -> Result<Tensor> {
    let (f, k, s1, s2) = logits.dims4()?;
    if classes.len() != f {
        return Err(RcnnError::LengthMismatch {
            what: "mask classes",
            got: classes.len(),
            expected: f,
        });
    }
    if targets.dims() != [f, s1, s2] {
        return Err(RcnnError::Shape(format!(
            "mask targets {:?}, expected ({f}, {s1}, {s2})",
            targets.dims()
        )));
    }
    if let Some(&c) = classes.iter().find(|&&c| c >= k) {
        return Err(RcnnError::Param(format!(
            "mask class {c} is not below the {k} mask channels"
        )));
    }
    if f == 0 {
        return Ok((logits.sum_all()? * 0.0)?);
    }
    let index: Vec<u32> = classes
        .iter()
        .enumerate()
        .map(|(i, &c)| (i * k + c) as u32)
        .collect();
    let index = Tensor::from_vec(index, f, logits.device())?;
    let x = logits
        .reshape((f * k, s1 * s2))?
        .index_select(&index, 0)?
        .reshape((f, s1, s2))?;
    let z = targets.to_dtype(x.dtype())?;
    let loss = ((x.relu()? - (&x * &z)?)? + (x.abs()?.neg()?.exp()? + 1.0)?.log()?)?;
    Ok(loss.mean_all()?)
}
