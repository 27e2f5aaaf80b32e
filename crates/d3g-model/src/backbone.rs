//! The convolutional backbone: torchvision ResNets (DETR's `backbone.0.body`) and a small
//! CNN for training from scratch on the CPU.
//!
//! - ResNet-18/34/50 follow torchvision's layout and parameter names (`conv1`, `bn1`,
//!   `layer{1..4}.{i}.conv{1,2,3}` / `bn{1,2,3}` / `downsample.{0,1}`; ResNet-50 strides in
//!   its 3×3 conv, "ResNet v1.5"), so a DETR checkpoint's `backbone.0.body.*` keys load when
//!   the builder sits at `backbone.0.body`. Unlike DETR, `stride16: true` stops after
//!   `layer3` (output stride 16, no `layer4` parameters) for small inputs; DETR's
//!   `return_interm_layers` (segmentation) and dilated `layer4` (DC5) are not offered.
//!   With `frozen_bn` the batch norms are DETR's `FrozenBatchNorm2d`.
//! - `Small { channels }`: `stem.conv` (3×3, stride 2, 3→channels\[0\]) + `stem.bn` + ReLU,
//!   then one stage per entry of `channels`, each two ResNet basic blocks
//!   (`stages.{i}.{j}.conv1/bn1/conv2/bn2`, `stages.{i}.0.downsample.{0,1}` when the shape
//!   changes). Stages halve the resolution until the output stride is reached — 16 with
//!   `stride16`, else 8 — and keep it afterwards. With 32/48/96/160 channels it has 1.25 M
//!   parameters.
//!
//! Convolutions initialise as torchvision (`kaiming_normal_`, fan-out, ReLU gain), batch
//! norms to the identity. With `input_channels = 4` (RGB-D) the stem takes depth as a fourth
//! plane; [`zero_extra_input_planes`] is how training starts it.

use candle_core::{bail, Result, Tensor};
use candle_nn::{Init, VarBuilder};
use serde::{Deserialize, Serialize};

use crate::batch_norm::Norm2d;
use crate::conv::{Conv2d, Conv2dConfig};
use crate::pool::{max_pool2d, MaxPool2dConfig};
use crate::ModelError;

/// Which network the backbone is.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq, Eq)]
#[serde(deny_unknown_fields)]
pub enum BackboneKind {
    /// torchvision ResNet-18 (basic blocks 2-2-2-2).
    ResNet18,
    /// torchvision ResNet-34 (basic blocks 3-4-6-3).
    ResNet34,
    /// torchvision ResNet-50 (bottlenecks 3-4-6-3).
    ResNet50,
    /// A small CNN for training from scratch; one stage per channel count.
    Small {
        /// Output channels of the stem / first stage, then of each further stage.
        channels: Vec<usize>,
    },
}

/// Backbone hyper-parameters.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq, Eq)]
#[serde(deny_unknown_fields)]
pub struct BackboneConfig {
    /// The network.
    pub kind: BackboneKind,
    /// Output stride 16: ResNets stop after `layer3`; `Small` stops downsampling at 16
    /// (else 8).
    pub stride16: bool,
    /// DETR's `FrozenBatchNorm2d` instead of trainable batch norm.
    pub frozen_bn: bool,
    /// Planes of the input image: 3 (RGB) or 4 (RGB-D, depth as the fourth plane, see
    /// `d3g_data::depth`). Only the stem convolution's weight changes shape
    /// (`Cout × input_channels × k × k`); absent from older configurations, which are RGB.
    #[serde(default = "rgb_channels")]
    pub input_channels: usize,
    /// `Small` only: the output stride its stages downsample to (a power of two from 4 to
    /// 64), in place of `stride16`'s 16 or 8. A multi-scale detector reads the last stages
    /// at strides 8, 16 and 32 ([`Backbone::forward_stages`]). Absent: `stride16` decides.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub small_stride: Option<usize>,
}

fn rgb_channels() -> usize {
    3
}

impl BackboneConfig {
    /// Checks the configuration before anything is built.
    pub fn validate(&self) -> crate::Result<()> {
        if !matches!(self.input_channels, 3 | 4) {
            return Err(ModelError::Config {
                field: "backbone.input_channels".into(),
                reason: format!(
                    "{} (expected 3 for RGB or 4 for RGB-D)",
                    self.input_channels
                ),
            });
        }
        if let Some(stride) = self.small_stride {
            if !matches!(self.kind, BackboneKind::Small { .. }) {
                return Err(ModelError::Config {
                    field: "backbone.small_stride".into(),
                    reason:
                        "applies to the small CNN only (ResNets stride 32, or 16 with stride16)"
                            .into(),
                });
            }
            if !(stride.is_power_of_two() && (4..=64).contains(&stride)) {
                return Err(ModelError::Config {
                    field: "backbone.small_stride".into(),
                    reason: format!("must be a power of two from 4 to 64, got {stride}"),
                });
            }
        }
        if let BackboneKind::Small { channels } = &self.kind {
            if channels.is_empty() {
                return Err(ModelError::Config {
                    field: "backbone.kind.Small.channels".into(),
                    reason: "needs at least one stage".into(),
                });
            }
            if let Some(i) = channels.iter().position(|&c| c == 0) {
                return Err(ModelError::Config {
                    field: format!("backbone.kind.Small.channels[{i}]"),
                    reason: "a stage needs at least one channel".into(),
                });
            }
        }
        Ok(())
    }
}

/// torchvision's conv init: normal, std `√(2 / (Cout·k·k))`.
fn kaiming_fan_out(c_out: usize, k: usize) -> Init {
    Init::Randn {
        mean: 0.0,
        stdev: (2.0 / (c_out * k * k) as f64).sqrt(),
    }
}

/// A bias-free `k×k` convolution with torchvision's init.
fn conv(c_in: usize, c_out: usize, k: usize, stride: usize, vb: VarBuilder) -> Result<Conv2d> {
    let cfg = Conv2dConfig {
        stride,
        padding: k / 2,
        dilation: 1,
    };
    Conv2d::new(c_in, c_out, k, cfg, false, kaiming_fan_out(c_out, k), vb)
}

/// `downsample`: 1×1 strided conv (`.0`) and batch norm (`.1`).
#[derive(Clone, Debug)]
struct Downsample {
    conv: Conv2d,
    bn: Norm2d,
}

impl Downsample {
    /// The projection shortcut when the block changes resolution or width, else `None`.
    fn if_needed(
        c_in: usize,
        c_out: usize,
        stride: usize,
        frozen: bool,
        vb: VarBuilder,
    ) -> Result<Option<Self>> {
        if stride != 1 || c_in != c_out {
            Self::new(c_in, c_out, stride, frozen, vb).map(Some)
        } else {
            Ok(None)
        }
    }

    fn new(c_in: usize, c_out: usize, stride: usize, frozen: bool, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            conv: conv(c_in, c_out, 1, stride, vb.pp(0))?,
            bn: Norm2d::new(c_out, frozen, vb.pp(1))?,
        })
    }

    fn forward(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        self.bn.forward(&x.apply(&self.conv)?, train)
    }
}

/// A residual block: torchvision's `BasicBlock` (two 3×3) or `Bottleneck` (1×1, 3×3, 1×1).
#[derive(Clone, Debug)]
struct Block {
    /// (conv, bn) pairs, in order; ReLU after every one but the last.
    layers: Vec<(Conv2d, Norm2d)>,
    downsample: Option<Downsample>,
}

impl Block {
    fn basic(
        c_in: usize,
        c_out: usize,
        stride: usize,
        frozen: bool,
        vb: VarBuilder,
    ) -> Result<Self> {
        let layers = vec![
            (
                conv(c_in, c_out, 3, stride, vb.pp("conv1"))?,
                Norm2d::new(c_out, frozen, vb.pp("bn1"))?,
            ),
            (
                conv(c_out, c_out, 3, 1, vb.pp("conv2"))?,
                Norm2d::new(c_out, frozen, vb.pp("bn2"))?,
            ),
        ];
        let downsample = Downsample::if_needed(c_in, c_out, stride, frozen, vb.pp("downsample"))?;
        Ok(Self { layers, downsample })
    }

    fn bottleneck(
        c_in: usize,
        width: usize,
        stride: usize,
        frozen: bool,
        vb: VarBuilder,
    ) -> Result<Self> {
        let c_out = width * 4;
        let layers = vec![
            (
                conv(c_in, width, 1, 1, vb.pp("conv1"))?,
                Norm2d::new(width, frozen, vb.pp("bn1"))?,
            ),
            (
                conv(width, width, 3, stride, vb.pp("conv2"))?,
                Norm2d::new(width, frozen, vb.pp("bn2"))?,
            ),
            (
                conv(width, c_out, 1, 1, vb.pp("conv3"))?,
                Norm2d::new(c_out, frozen, vb.pp("bn3"))?,
            ),
        ];
        let downsample = Downsample::if_needed(c_in, c_out, stride, frozen, vb.pp("downsample"))?;
        Ok(Self { layers, downsample })
    }

    fn forward(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let Some(((c_last, bn_last), inner)) = self.layers.split_last() else {
            bail!("a residual block needs at least one convolution")
        };
        let mut out = x.clone();
        for (c, bn) in inner {
            out = bn.forward_relu(&out.apply(c)?, train)?;
        }
        let identity = match &self.downsample {
            Some(d) => d.forward(x, train)?,
            None => x.clone(),
        };
        bn_last.forward_add_relu(&out.apply(c_last)?, &identity, train)
    }
}

/// The stem: a conv, its batch norm, ReLU, and (ResNets) the 3×3 stride-2 max pool.
#[derive(Clone, Debug)]
struct Stem {
    conv: Conv2d,
    bn: Norm2d,
    pool: bool,
}

impl Stem {
    fn forward(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let y = self.bn.forward_relu(&x.apply(&self.conv)?, train)?;
        if self.pool {
            max_pool2d(&y, MaxPool2dConfig::resnet_stem())
        } else {
            Ok(y)
        }
    }
}

impl BackboneConfig {
    /// The output stride the small CNN's stages downsample to: `small_stride`, else 16 with
    /// `stride16`, else 8.
    pub fn small_target_stride(&self) -> usize {
        match (self.small_stride, self.stride16) {
            (Some(s), _) => s,
            (None, true) => 16,
            (None, false) => 8,
        }
    }

    /// The stem convolution's weight, relative to the backbone's builder: the only
    /// parameter whose shape depends on `input_channels`.
    pub fn stem_weight_key(&self) -> &'static str {
        match self.kind {
            BackboneKind::Small { .. } => "stem.conv.weight",
            _ => "conv1.weight",
        }
    }
}

/// Zeroes the input planes past the RGB ones (`weight[:, 3..]`) of a stem convolution's
/// weight `(Cout, Cin, k, k)`: an RGB-D backbone then starts out computing exactly what its
/// RGB initialisation computes, and learns how much depth to mix in. In a PyTorch
/// cross-check on the synthetic data, a Kaiming-initialised depth plane slowed class
/// learning while a zero start localised better (`notes/detr-convergence-notes.md`).
pub fn zero_extra_input_planes(weight: &candle_core::Var) -> Result<()> {
    let (c_out, c_in, kh, kw) = weight.dims4()?;
    if c_in <= 3 {
        return Ok(());
    }
    let rgb = weight.as_tensor().narrow(1, 0, 3)?;
    let zeros = Tensor::zeros((c_out, c_in - 3, kh, kw), weight.dtype(), weight.device())?;
    weight.set(&Tensor::cat(&[&rgb, &zeros], 1)?)
}

/// A backbone: image (B, `input_channels`, H, W) → feature map (B, C, H/s, W/s).
#[derive(Clone, Debug)]
pub struct Backbone {
    stem: Stem,
    stages: Vec<Vec<Block>>,
    /// Output channels and stride of each stage, first to last.
    stage_shapes: Vec<(usize, usize)>,
    out_channels: usize,
    stride: usize,
}

impl Backbone {
    /// Builds the backbone under `vb` (for DETR checkpoints: `backbone.0.body`).
    pub fn new(cfg: &BackboneConfig, vb: VarBuilder) -> Result<Self> {
        cfg.validate().map_err(candle_core::Error::wrap)?;
        let frozen = cfg.frozen_bn;
        match &cfg.kind {
            BackboneKind::ResNet18 => Self::resnet(&[2, 2, 2, 2], false, cfg, vb),
            BackboneKind::ResNet34 => Self::resnet(&[3, 4, 6, 3], false, cfg, vb),
            BackboneKind::ResNet50 => Self::resnet(&[3, 4, 6, 3], true, cfg, vb),
            BackboneKind::Small { channels } => {
                let target = cfg.small_target_stride();
                let svb = vb.pp("stem");
                let stem = Stem {
                    conv: conv(cfg.input_channels, channels[0], 3, 2, svb.pp("conv"))?,
                    bn: Norm2d::new(channels[0], frozen, svb.pp("bn"))?,
                    pool: false,
                };
                let (mut stride, mut c_in) = (2, channels[0]);
                let mut stages = Vec::with_capacity(channels.len());
                let mut stage_shapes = Vec::with_capacity(channels.len());
                for (i, &c) in channels.iter().enumerate() {
                    let s = if stride < target { 2 } else { 1 };
                    stride *= s;
                    let vb = vb.pp("stages").pp(i);
                    stages.push(vec![
                        Block::basic(c_in, c, s, frozen, vb.pp(0))?,
                        Block::basic(c, c, 1, frozen, vb.pp(1))?,
                    ]);
                    stage_shapes.push((c, stride));
                    c_in = c;
                }
                Ok(Self {
                    stem,
                    stages,
                    stage_shapes,
                    out_channels: c_in,
                    stride,
                })
            }
        }
    }

    fn resnet(
        depths: &[usize; 4],
        bottleneck: bool,
        cfg: &BackboneConfig,
        vb: VarBuilder,
    ) -> Result<Self> {
        let frozen = cfg.frozen_bn;
        let stem = Stem {
            conv: Conv2d::new(
                cfg.input_channels,
                64,
                7,
                Conv2dConfig {
                    stride: 2,
                    padding: 3,
                    dilation: 1,
                },
                false,
                kaiming_fan_out(64, 7),
                vb.pp("conv1"),
            )?,
            bn: Norm2d::new(64, frozen, vb.pp("bn1"))?,
            pool: true,
        };
        let n_layers = if cfg.stride16 { 3 } else { 4 };
        let expansion = if bottleneck { 4 } else { 1 };
        let (mut c_in, mut stride) = (64, 4);
        let mut stages = Vec::with_capacity(n_layers);
        let mut stage_shapes = Vec::with_capacity(n_layers);
        for (i, &depth) in depths.iter().take(n_layers).enumerate() {
            let width = 64 << i;
            let s = if i == 0 { 1 } else { 2 };
            stride *= s;
            let vb = vb.pp(format!("layer{}", i + 1));
            let mut blocks = Vec::with_capacity(depth);
            for j in 0..depth {
                let s = if j == 0 { s } else { 1 };
                blocks.push(if bottleneck {
                    Block::bottleneck(c_in, width, s, frozen, vb.pp(j))?
                } else {
                    Block::basic(c_in, width, s, frozen, vb.pp(j))?
                });
                c_in = width * expansion;
            }
            stages.push(blocks);
            stage_shapes.push((c_in, stride));
        }
        Ok(Self {
            stem,
            stages,
            stage_shapes,
            out_channels: c_in,
            stride,
        })
    }

    /// Feature map of `x` (B, `input_channels`, H, W): (B, [`out_channels`](Self::out_channels),
    /// ⌈H/s⌉, ⌈W/s⌉) with s = [`stride`](Self::stride). `train` selects batch statistics
    /// (and running-stat updates) in trainable batch norms.
    pub fn forward(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let mut y = self.stem.forward(x, train)?;
        for block in self.stages.iter().flatten() {
            y = block.forward(&y, train)?;
        }
        Ok(y)
    }

    /// The output of every stage, first to last (a ResNet's `layer1..layer4`, the small
    /// CNN's `stages.*`): what a multi-scale detector reads (Deformable DETR takes the last
    /// three, `return_interm_layers`). The last one is [`Backbone::forward`]'s.
    pub fn forward_stages(&self, x: &Tensor, train: bool) -> Result<Vec<Tensor>> {
        let mut y = self.stem.forward(x, train)?;
        let mut outs = Vec::with_capacity(self.stages.len());
        for stage in &self.stages {
            for block in stage {
                y = block.forward(&y, train)?;
            }
            outs.push(y.clone());
        }
        Ok(outs)
    }

    /// `(channels, stride)` of each stage's output, first to last.
    pub fn stage_shapes(&self) -> &[(usize, usize)] {
        &self.stage_shapes
    }

    /// Channels of the output feature map.
    pub fn out_channels(&self) -> usize {
        self.out_channels
    }

    /// Output stride: input pixels per feature-map cell.
    pub fn stride(&self) -> usize {
        self.stride
    }
}
