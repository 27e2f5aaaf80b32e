//! detectron2's FPN (`detectron2.modeling.backbone.fpn.FPN`, fuse "sum", no norm) with the
//! `LastLevelMaxPool` top block, under detectron2's names.
//!
//! Relative to its builder (`backbone` in a detector): `fpn_lateral{2,3,4,5}.{weight,bias}`
//! (1×1, `C_i → F`) and `fpn_output{2,3,4,5}.{weight,bias}` (3×3, padding 1, `F → F`).
//! Top-down: `prev = lateral5(c5)`, `p5 = output5(prev)`; then for levels 4, 3, 2
//! `prev = lateral(c) + nearest_upsample_2x(prev)`, `p = output(prev)`. `p6` is
//! `max_pool2d(p5, kernel 1, stride 2)`, every other pixel of p5. Convolutions start as
//! detectron2's `c2_xavier_fill` (`kaiming_uniform_(a=1)`: `U(±√(3 / fan_in))`, bias 0).
//!
//! The ×2 nearest upsampling is [`upsample_nearest_2x`], a broadcast and a reshape, whose
//! gradient is candle's broadcast backward (the sum over each 2×2 block). candle's own
//! `upsample_nearest2d` has a backward too, but it *replaces* the gradient accumulated for
//! its input instead of adding to it, and `prev` also feeds the output convolution: the
//! lateral convolutions of the upper levels would then get a wrong gradient.

use candle_core::Tensor;
use candle_nn::{Init, VarBuilder};
use d3g_model::conv::{Conv2d, Conv2dConfig};
use d3g_model::pool::{max_pool2d, MaxPool2dConfig};

use crate::error::{RcnnError, Result};

/// A biased `k×k` convolution with `c2_xavier_fill`: weight `U(±√(3 / (Cin·k·k)))`, bias 0.
fn xavier_conv(c_in: usize, c_out: usize, k: usize, vb: VarBuilder) -> candle_core::Result<Conv2d> {
    let bound = (3.0 / (c_in * k * k) as f64).sqrt();
    let weight = vb.get_with_hints(
        (c_out, c_in, k, k),
        "weight",
        Init::Uniform {
            lo: -bound,
            up: bound,
        },
    )?;
    let bias = vb.get_with_hints(c_out, "bias", Init::Const(0.0))?;
    let cfg = Conv2dConfig {
        stride: 1,
        padding: k / 2,
        dilation: 1,
    };
    Conv2d::from_tensors(weight, Some(bias), cfg)
}

/// `x` (B, C, H, W) → (B, C, 2H, 2W), each value repeated over a 2×2 block:
/// `F.interpolate(x, scale_factor=2, mode="nearest")`. Differentiable (the gradient of an
/// input value is the sum over its block).
pub fn upsample_nearest_2x(x: &Tensor) -> Result<Tensor> {
    let (b, c, h, w) = x.dims4()?;
    Ok(x.reshape((b, c, h, 1, w, 1))?
        .broadcast_as((b, c, h, 2, w, 2))?
        .reshape((b, c, 2 * h, 2 * w))?)
}

/// The FPN over res2..res5, with p6 from p5.
#[derive(Clone, Debug)]
pub struct Fpn {
    /// `(lateral, output)` of levels 2..5.
    levels: Vec<(Conv2d, Conv2d)>,
    in_channels: [usize; 4],
    channels: usize,
}

impl Fpn {
    /// Builds the FPN over inputs of `in_channels` (res2..res5) with `channels` per level,
    /// under `vb` (detector checkpoints: `backbone`).
    pub fn new(in_channels: [usize; 4], channels: usize, vb: VarBuilder) -> Result<Self> {
        if channels == 0 || in_channels.contains(&0) {
            return Err(RcnnError::Param(format!(
                "FPN: channels {channels} and inputs {in_channels:?} must all be at least 1"
            )));
        }
        let levels = in_channels
            .iter()
            .enumerate()
            .map(|(i, &c)| {
                let level = i + 2;
                Ok((
                    xavier_conv(c, channels, 1, vb.pp(format!("fpn_lateral{level}")))?,
                    xavier_conv(channels, channels, 3, vb.pp(format!("fpn_output{level}")))?,
                ))
            })
            .collect::<candle_core::Result<Vec<_>>>()?;
        Ok(Self {
            levels,
            in_channels,
            channels,
        })
    }

    /// p2..p6 of `features` = [c2, c3, c4, c5] (each level half the previous one's size,
    /// exactly: the input sides must be multiples of 32).
    pub fn forward(&self, features: &[Tensor]) -> Result<Vec<Tensor>> {
        if features.len() != 4 {
            return Err(RcnnError::LengthMismatch {
                what: "FPN inputs",
                got: features.len(),
                expected: 4,
            });
        }
        for (i, (f, &c)) in features.iter().zip(&self.in_channels).enumerate() {
            let (_, fc, _, _) = f.dims4()?;
            if fc != c {
                return Err(RcnnError::Shape(format!(
                    "FPN input res{} has {fc} channels, expected {c} ({:?})",
                    i + 2,
                    f.dims()
                )));
            }
        }
        let (lat5, out5) = &self.levels[3];
        let mut prev = features[3].apply(lat5)?;
        let mut outs = vec![prev.apply(out5)?];
        for i in (0..3).rev() {
            let (lateral, output) = &self.levels[i];
            let lat = features[i].apply(lateral)?;
            let up = upsample_nearest_2x(&prev)?;
            if lat.dims() != up.dims() {
                return Err(RcnnError::Shape(format!(
                    "FPN level {}: the lateral map {:?} does not match the upsampled map {:?} \
                     (input sides must be multiples of 32)",
                    i + 2,
                    lat.dims(),
                    up.dims()
                )));
            }
            prev = (lat + up)?;
            outs.insert(0, prev.apply(output)?);
        }
        let p6 = max_pool2d(
            &outs[3],
            MaxPool2dConfig {
                kernel: 1,
                stride: 2,
                padding: 0,
            },
        )?;
        outs.push(p6);
        Ok(outs)
    }

    /// Channels of every output level.
    pub fn channels(&self) -> usize {
        self.channels
    }
}
