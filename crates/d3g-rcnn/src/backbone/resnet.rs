//! detectron2's ResNet (`detectron2.modeling.backbone.resnet`): `BasicStem` and
//! `BottleneckBlock` stages `res2..res5`, under detectron2's state-dict names.
//!
//! Relative to its builder (`backbone.bottom_up` in a detector):
//!
//! - `stem.conv1.weight` (7×7, stride 2, padding 3, no bias), `stem.conv1.norm.*`, ReLU,
//!   then a 3×3 stride-2 padding-1 max pool ([`d3g_model::pool::max_pool2d`], which has a
//!   backward);
//! - `res{s}.{k}.conv{1,2,3}.weight` + `.conv{1,2,3}.norm.*`: 1×1, 3×3 (padding 1), 1×1, ReLU
//!   after the first two and after the residual sum. The block's stride sits in `conv1`
//!   when `stride_in_1x1` (the MSRA weights), else in `conv2`;
//! - `res{s}.0.shortcut.weight` + `.shortcut.norm.*`: a strided 1×1 projection where the
//!   block changes the width (detectron2's rule) or the resolution (which detectron2 does
//!   not build: its identity shortcut would not match), else the identity.
//!
//! Every `norm` holds `weight`, `bias`, `running_mean`, `running_var`. Convolutions start
//! as detectron2's `c2_msra_fill` (normal, std `√(2 / (Cout·k·k))`: Kaiming, fan-out,
//! ReLU), norms as the identity (weight 1, bias 0, mean 0, variance 1).
//!
//! `freeze_at` (detectron2's `ResNet.freeze`): the stem (`≥ 1`) and res2..res`k` (`≥ k`) are
//! frozen. Their norms are frozen ones whatever [`NormKind`] says (detectron2 converts
//! them), and their output is detached, so none of their tensors gets a gradient.

use candle_core::Tensor;
use candle_nn::{Init, VarBuilder};
use d3g_model::batch_norm::Norm2d;
use d3g_model::conv::{Conv2d, Conv2dConfig};
use d3g_model::pool::{max_pool2d, MaxPool2dConfig};

use super::config::{NormKind, RcnnBackboneConfig};
use crate::error::Result;

/// `c2_msra_fill`: `kaiming_normal_(mode="fan_out", nonlinearity="relu")`, std `√(2 / (Cout·k·k))`.
fn msra_fill(c_out: usize, k: usize) -> Init {
    Init::Randn {
        mean: 0.0,
        stdev: (2.0 / (c_out * k * k) as f64).sqrt(),
    }
}

/// A detectron2 `Conv2d` with `norm` and no bias: `{name}.weight` + `{name}.norm.*`.
#[derive(Clone, Debug)]
struct ConvNorm {
    conv: Conv2d,
    norm: Norm2d,
}

impl ConvNorm {
    fn new(
        c_in: usize,
        c_out: usize,
        k: usize,
        stride: usize,
        padding: usize,
        frozen: bool,
        vb: VarBuilder,
    ) -> candle_core::Result<Self> {
        let cfg = Conv2dConfig {
            stride,
            padding,
            dilation: 1,
        };
        Ok(Self {
            conv: Conv2d::new(c_in, c_out, k, cfg, false, msra_fill(c_out, k), vb.clone())?,
            norm: Norm2d::new(c_out, frozen, vb.pp("norm"))?,
        })
    }
}

/// detectron2's `BottleneckBlock` (groups 1, dilation 1).
#[derive(Clone, Debug)]
struct Bottleneck {
    conv1: ConvNorm,
    conv2: ConvNorm,
    conv3: ConvNorm,
    shortcut: Option<ConvNorm>,
}

impl Bottleneck {
    fn new(
        c_in: usize,
        width: usize,
        c_out: usize,
        stride: usize,
        cfg: &RcnnBackboneConfig,
        frozen: bool,
        vb: VarBuilder,
    ) -> candle_core::Result<Self> {
        let (stride_1x1, stride_3x3) = if cfg.stride_in_1x1 {
            (stride, 1)
        } else {
            (1, stride)
        };
        let shortcut = if c_in != c_out || stride != 1 {
            Some(ConvNorm::new(
                c_in,
                c_out,
                1,
                stride,
                0,
                frozen,
                vb.pp("shortcut"),
            )?)
        } else {
            None
        };
        Ok(Self {
            conv1: ConvNorm::new(c_in, width, 1, stride_1x1, 0, frozen, vb.pp("conv1"))?,
            conv2: ConvNorm::new(width, width, 3, stride_3x3, 1, frozen, vb.pp("conv2"))?,
            conv3: ConvNorm::new(width, c_out, 1, 1, 0, frozen, vb.pp("conv3"))?,
            shortcut,
        })
    }

    fn forward(&self, x: &Tensor, train: bool) -> candle_core::Result<Tensor> {
        let y = self
            .conv1
            .norm
            .forward_relu(&x.apply(&self.conv1.conv)?, train)?;
        let y = self
            .conv2
            .norm
            .forward_relu(&y.apply(&self.conv2.conv)?, train)?;
        let shortcut = match &self.shortcut {
            Some(s) => s.norm.forward(&x.apply(&s.conv)?, train)?,
            None => x.clone(),
        };
        self.conv3
            .norm
            .forward_add_relu(&y.apply(&self.conv3.conv)?, &shortcut, train)
    }
}

/// detectron2's ResNet with `OUT_FEATURES = [res2, res3, res4, res5]`.
#[derive(Clone, Debug)]
pub struct ResNet {
    stem: ConvNorm,
    stem_frozen: bool,
    /// The blocks of res2..res5, and whether the stage is frozen.
    stages: Vec<(Vec<Bottleneck>, bool)>,
    input_channels: usize,
    out_channels: [usize; 4],
}

impl ResNet {
    /// Builds the ResNet of `cfg` under `vb` (detector checkpoints: `backbone.bottom_up`).
    pub fn new(cfg: &RcnnBackboneConfig, vb: VarBuilder) -> Result<Self> {
        cfg.validate()?;
        let batch = cfg.norm == NormKind::Batch;
        let stem_frozen = cfg.freeze_at >= 1;
        let stem = ConvNorm::new(
            cfg.input_channels,
            cfg.stem_channels,
            7,
            2,
            3,
            !batch || stem_frozen,
            vb.pp("stem").pp("conv1"),
        )?;
        let mut c_in = cfg.stem_channels;
        let mut stages = Vec::with_capacity(4);
        for i in 0..4 {
            let stage = i + 2;
            let frozen = cfg.freeze_at >= stage;
            let vb = vb.pp(format!("res{stage}"));
            let mut blocks = Vec::with_capacity(cfg.blocks[i]);
            for k in 0..cfg.blocks[i] {
                let stride = if k == 0 && i > 0 { 2 } else { 1 };
                blocks.push(Bottleneck::new(
                    c_in,
                    cfg.bottleneck_channels[i],
                    cfg.out_channels[i],
                    stride,
                    cfg,
                    !batch || frozen,
                    vb.pp(k),
                )?);
                c_in = cfg.out_channels[i];
            }
            stages.push((blocks, frozen));
        }
        Ok(Self {
            stem,
            stem_frozen,
            stages,
            input_channels: cfg.input_channels,
            out_channels: cfg.out_channels,
        })
    }

    /// `res2..res5` of `x` (B, `input_channels`, H, W), at strides 4, 8, 16, 32 (each side
    /// rounded up). `train` selects batch statistics (and running-stat updates) in trainable
    /// norms.
    pub fn forward(&self, x: &Tensor, train: bool) -> Result<Vec<Tensor>> {
        let (_, c, _, _) = x.dims4()?;
        if c != self.input_channels {
            return Err(crate::RcnnError::Shape(format!(
                "the ResNet takes {} input planes, got {:?}",
                self.input_channels,
                x.dims()
            )));
        }
        let y = self
            .stem
            .norm
            .forward_relu(&x.apply(&self.stem.conv)?, train)?;
        let mut y = max_pool2d(&y, MaxPool2dConfig::resnet_stem())?;
        if self.stem_frozen {
            y = y.detach();
        }
        let mut outs = Vec::with_capacity(4);
        for (blocks, frozen) in &self.stages {
            for block in blocks {
                y = block.forward(&y, train)?;
            }
            if *frozen {
                y = y.detach();
            }
            outs.push(y.clone());
        }
        Ok(outs)
    }

    /// Channels of res2..res5.
    pub fn out_channels(&self) -> [usize; 4] {
        self.out_channels
    }
}
