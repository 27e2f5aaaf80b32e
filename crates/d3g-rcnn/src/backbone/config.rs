//! The hyper-parameters of the R-CNN backbone ([`RcnnBackboneConfig`]) and its presets.

use serde::{Deserialize, Serialize};

use crate::error::{RcnnError, Result};

/// Which batch norm the ResNet's `*.norm` layers are.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq)]
#[serde(deny_unknown_fields)]
pub enum NormKind {
    /// detectron2's `FrozenBatchNorm2d` (`MODEL.RESNETS.NORM = "FrozenBN"`, eps 1e-5): fixed
    /// statistics and affine parameters that never get a gradient (pretrained weights).
    Frozen,
    /// A trainable `BatchNorm2d` (`"BN"`) with the same four tensors, batch statistics in
    /// train mode: for training from scratch.
    Batch,
}

/// The ResNet + FPN backbone of detectron2's R-CNNs (`build_resnet_fpn_backbone`).
///
/// Stage `i` of `res2..res5` (index 0..3) has `blocks[i]` bottleneck blocks of width
/// `bottleneck_channels[i]` and output `out_channels[i]`; res2 keeps the stem's stride 4,
/// res3–res5 halve the resolution in their first block.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq, Eq)]
#[serde(deny_unknown_fields)]
pub struct RcnnBackboneConfig {
    /// Planes of the input image: 3 (RGB) or 4 (RGB-D); only the stem weight's `Cin` changes.
    pub input_channels: usize,
    /// Output channels of the stem's 7×7 convolution (`MODEL.RESNETS.STEM_OUT_CHANNELS`).
    pub stem_channels: usize,
    /// Bottleneck blocks of res2..res5 (R50: 3, 4, 6, 3).
    pub blocks: [usize; 4],
    /// Width of the 3×3 convolution in each stage's blocks (R50: 64, 128, 256, 512).
    pub bottleneck_channels: [usize; 4],
    /// Output channels of each stage (R50: 256, 512, 1024, 2048).
    pub out_channels: [usize; 4],
    /// Whether a block's stride sits in its first 1×1 convolution (MSRA weights, detectron2's
    /// default) rather than in the 3×3 one (torchvision's "v1.5").
    pub stride_in_1x1: bool,
    /// Batch norm of the ResNet (the FPN has none).
    pub norm: NormKind,
    /// detectron2's `MODEL.BACKBONE.FREEZE_AT`: 0 freezes nothing, 1 the stem, `k ≥ 2` the
    /// stem and res2..res`k`. Frozen parts take no gradient, and their batch norms act as
    /// frozen ones (detectron2 converts them to `FrozenBatchNorm2d`).
    pub freeze_at: usize,
    /// Channels of every FPN level (`MODEL.FPN.OUT_CHANNELS`).
    pub fpn_channels: usize,
}

impl RcnnBackboneConfig {
    /// The paper's backbone, detectron2's `mask_rcnn_R_50_FPN`: ResNet-50 (MSRA layout,
    /// stride in the 1×1 convolution) with frozen batch norm, stem and res2 frozen, FPN 256.
    pub fn r50_fpn() -> Self {
        Self {
            input_channels: 3,
            stem_channels: 64,
            blocks: [3, 4, 6, 3],
            bottleneck_channels: [64, 128, 256, 512],
            out_channels: [256, 512, 1024, 2048],
            stride_in_1x1: true,
            norm: NormKind::Frozen,
            freeze_at: 2,
            fpn_channels: 256,
        }
    }

    /// A small backbone for training from scratch on a CPU: one block per stage, widths
    /// 16/32/64/128, outputs 64/128/256/512, trainable batch norm, nothing frozen, FPN 64.
    pub fn small() -> Self {
        Self {
            input_channels: 3,
            stem_channels: 16,
            blocks: [1, 1, 1, 1],
            bottleneck_channels: [16, 32, 64, 128],
            out_channels: [64, 128, 256, 512],
            stride_in_1x1: true,
            norm: NormKind::Batch,
            freeze_at: 0,
            fpn_channels: 64,
        }
    }

    /// The smallest backbone, for tests: stem 4, one block per stage, widths 2/2/3/3,
    /// outputs 4/6/8/10 (res2 keeps the stem's width and stride, so its block has an
    /// identity shortcut; the others project), trainable batch norm, FPN 4.
    pub fn tiny() -> Self {
        Self {
            input_channels: 3,
            stem_channels: 4,
            blocks: [1, 1, 1, 1],
            bottleneck_channels: [2, 2, 3, 3],
            out_channels: [4, 6, 8, 10],
            stride_in_1x1: true,
            norm: NormKind::Batch,
            freeze_at: 0,
            fpn_channels: 4,
        }
    }

    /// Checks every field before anything is built.
    pub fn validate(&self) -> Result<()> {
        let bad = |field: String, reason: String| Err(RcnnError::Config { field, reason });
        if !matches!(self.input_channels, 3 | 4) {
            return bad(
                "backbone.input_channels".into(),
                format!(
                    "{} (expected 3 for RGB or 4 for RGB-D)",
                    self.input_channels
                ),
            );
        }
        if self.stem_channels == 0 {
            return bad("backbone.stem_channels".into(), "must be at least 1".into());
        }
        for (name, values) in [
            ("blocks", &self.blocks),
            ("bottleneck_channels", &self.bottleneck_channels),
            ("out_channels", &self.out_channels),
        ] {
            if let Some(i) = values.iter().position(|&v| v == 0) {
                return bad(
                    format!("backbone.{name}[{i}]"),
                    format!("res{} needs at least 1, got 0", i + 2),
                );
            }
        }
        if self.freeze_at > 5 {
            return bad(
                "backbone.freeze_at".into(),
                format!(
                    "{} (0 freezes nothing, 1 the stem, 2..5 the stem and res2..res5)",
                    self.freeze_at
                ),
            );
        }
        if self.fpn_channels == 0 {
            return bad("backbone.fpn_channels".into(), "must be at least 1".into());
        }
        Ok(())
    }
}
