//! detectron2's `StandardRPNHead`: a 3×3 convolution (padding 1, `C → C`) and ReLU shared by
//! all levels, then two 1×1 convolutions, `C → A` objectness logits and `C → 4A` anchor
//! deltas; and the flattening of their outputs into the anchor order of
//! [`crate::anchors`].
//!
//! Parameters, under the `VarBuilder` given to [`RpnHead::new`] (the model's
//! `proposal_generator.rpn_head`): `conv.{weight,bias}`, `objectness_logits.{weight,bias}`,
//! `anchor_deltas.{weight,bias}`; weights initialised from a normal of std 0.01 and biases at
//! 0, as detectron2.
//!
//! Flattening (detectron2's `RPN.forward`): objectness `(N, A, H, W) → (N, H, W, A) →
//! (N, H·W·A)`; deltas `(N, 4A, H, W) → (N, A, 4, H, W) → (N, H, W, A, 4) → (N, H·W·A, 4)`;
//! levels concatenated in order. Entry `(j · W + i) · A + a` of a level is location `(j, i)`,
//! cell anchor `a`, the index of its anchor.

use candle_core::{Module, Tensor};
use candle_nn::{Init, VarBuilder};
use d3g_model::conv::{Conv2d, Conv2dConfig};

use crate::error::{RcnnError, Result};

/// The RPN head; see the [module docs](self).
#[derive(Debug, Clone)]
pub struct RpnHead {
    conv: Conv2d,
    objectness_logits: Conv2d,
    anchor_deltas: Conv2d,
    in_channels: usize,
    num_anchors: usize,
}

fn conv(
    cin: usize,
    cout: usize,
    kernel: usize,
    padding: usize,
    vb: VarBuilder,
) -> candle_core::Result<Conv2d> {
    let init = Init::Randn {
        mean: 0.0,
        stdev: 0.01,
    };
    let weight = vb.get_with_hints((cout, cin, kernel, kernel), "weight", init)?;
    let bias = vb.get_with_hints(cout, "bias", Init::Const(0.0))?;
    let cfg = Conv2dConfig {
        padding,
        ..Default::default()
    };
    Conv2d::from_tensors(weight, Some(bias), cfg)
}

impl RpnHead {
    /// The head for `in_channels` channels and `num_anchors` anchors per location, its
    /// parameters under `vb` (see the [module docs](self)).
    ///
    /// # Errors
    /// [`RcnnError::Param`] for zero channels or anchors; [`RcnnError::Candle`] for missing or
    /// misshapen parameters.
    pub fn new(in_channels: usize, num_anchors: usize, vb: VarBuilder) -> Result<Self> {
        if in_channels == 0 || num_anchors == 0 {
            return Err(RcnnError::Param(format!(
                "RPN head needs positive channels and anchors, got {in_channels} and {num_anchors}"
            )));
        }
        Ok(Self {
            conv: conv(in_channels, in_channels, 3, 1, vb.pp("conv"))?,
            objectness_logits: conv(in_channels, num_anchors, 1, 0, vb.pp("objectness_logits"))?,
            anchor_deltas: conv(in_channels, 4 * num_anchors, 1, 0, vb.pp("anchor_deltas"))?,
            in_channels,
            num_anchors,
        })
    }

    /// The input channels `C`.
    pub fn in_channels(&self) -> usize {
        self.in_channels
    }

    /// The anchors per location `A`.
    pub fn num_anchors(&self) -> usize {
        self.num_anchors
    }

    /// The raw outputs of one level `x` `(N, C, H, W)`: objectness `(N, A, H, W)` and deltas
    /// `(N, 4A, H, W)`.
    ///
    /// # Errors
    /// [`RcnnError::Shape`] if `x` is not 4-D with `C` channels.
    pub fn forward_level(&self, x: &Tensor) -> Result<(Tensor, Tensor)> {
        match x.dims() {
            &[_, c, _, _] if c == self.in_channels => {}
            d => {
                return Err(RcnnError::Shape(format!(
                    "RPN head input {d:?}, expected (N, {}, H, W)",
                    self.in_channels
                )))
            }
        }
        let t = self.conv.forward(x)?.relu()?;
        Ok((
            self.objectness_logits.forward(&t)?,
            self.anchor_deltas.forward(&t)?,
        ))
    }

    /// Every level through the head, flattened and concatenated: objectness `(N, R)` and
    /// deltas `(N, R, 4)`, `R = Σ H·W·A`, in anchor order.
    ///
    /// # Errors
    /// [`RcnnError::Shape`] for no level, a level that is not `(N, C, H, W)` or levels of
    /// different batch sizes.
    pub fn forward(&self, features: &[Tensor]) -> Result<(Tensor, Tensor)> {
        let Some(first) = features.first() else {
            return Err(RcnnError::Shape("RPN head got no feature level".into()));
        };
        let n = first.dims().first().copied().unwrap_or(0);
        let mut logits = Vec::with_capacity(features.len());
        let mut deltas = Vec::with_capacity(features.len());
        for (l, x) in features.iter().enumerate() {
            if x.dims().first() != Some(&n) {
                return Err(RcnnError::Shape(format!(
                    "feature level {l} has shape {:?}, batch {n} expected",
                    x.dims()
                )));
            }
            let (o, d) = self.forward_level(x)?;
            logits.push(flatten_objectness(&o)?);
            deltas.push(flatten_deltas(&d)?);
        }
        Ok((Tensor::cat(&logits, 1)?, Tensor::cat(&deltas, 1)?))
    }
}

/// Objectness `(N, A, H, W)` flattened to `(N, H·W·A)` in anchor order.
///
/// # Errors
/// [`RcnnError::Shape`] if not 4-D.
pub fn flatten_objectness(o: &Tensor) -> Result<Tensor> {
    let (n, _, _, _) = o
        .dims4()
        .map_err(|_| RcnnError::Shape(format!("objectness {:?} is not (N, A, H, W)", o.dims())))?;
    Ok(o.permute((0, 2, 3, 1))?.contiguous()?.reshape((n, ()))?)
}

/// Deltas `(N, 4A, H, W)` flattened to `(N, H·W·A, 4)` in anchor order.
///
/// # Errors
/// [`RcnnError::Shape`] if not 4-D with a channel count divisible by 4.
pub fn flatten_deltas(d: &Tensor) -> Result<Tensor> {
    let shape_err = || RcnnError::Shape(format!("deltas {:?} are not (N, 4A, H, W)", d.dims()));
    let (n, c, h, w) = d.dims4().map_err(|_| shape_err())?;
    if c % 4 != 0 {
        return Err(shape_err());
    }
    Ok(d.reshape((n, c / 4, 4, h, w))?
        .permute((0, 3, 4, 1, 2))?
        .contiguous()?
        .reshape((n, (), 4))?)
}
