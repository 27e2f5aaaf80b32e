//! The R-CNN backbone as detectron2 builds it (`build_resnet_fpn_backbone`): a ResNet of
//! bottleneck blocks ([`ResNet`], `backbone.bottom_up.*`) and an FPN with a max-pool p6
//! ([`Fpn`], `backbone.fpn_*`), giving p2..p6 at strides 4, 8, 16, 32, 64.
//!
//! - [`config`]: [`RcnnBackboneConfig`] with the presets [`r50_fpn`](RcnnBackboneConfig::r50_fpn)
//!   (the paper's), [`small`](RcnnBackboneConfig::small) (from scratch on a CPU) and
//!   [`tiny`](RcnnBackboneConfig::tiny) (tests).
//! - [`resnet`]: the stem and the stages res2..res5, `stride_in_1x1`, frozen or trainable
//!   batch norm, `freeze_at`.
//! - [`fpn`]: the lateral and output convolutions, the top-down sum, p6.
//! - [`pixels`]: our ImageNet-normalised planes → detectron2's 0–255 minus its pixel mean.
//!
//! Names are detectron2's state-dict keys, so a converted detectron2 checkpoint
//! (`scripts/convert_detectron2_to_safetensors.py`) loads by name
//! ([`crate::weights::load_detectron2`]).

pub mod config;
pub mod fpn;
pub mod pixels;
pub mod resnet;

use candle_core::Tensor;
use candle_nn::VarBuilder;

pub use config::{NormKind, RcnnBackboneConfig};
pub use fpn::{upsample_nearest_2x, Fpn};
pub use pixels::{detectron2_pixel_affine, detectron2_pixels};
pub use resnet::ResNet;

use crate::error::{RcnnError, Result};

/// The stem weight under the model root: the one parameter whose shape depends on
/// [`RcnnBackboneConfig::input_channels`].
pub const STEM_WEIGHT_KEY: &str = "backbone.bottom_up.stem.conv1.weight";

/// Strides of p2..p6.
pub const FPN_STRIDES: [usize; 5] = [4, 8, 16, 32, 64];

/// The input sides must be multiples of this (detectron2's `size_divisibility` of an FPN).
pub const SIZE_DIVISIBILITY: usize = 32;

/// ResNet + FPN: image (B, C, H, W) → p2..p6.
#[derive(Clone, Debug)]
pub struct RcnnBackbone {
    bottom_up: ResNet,
    fpn: Fpn,
}

impl RcnnBackbone {
    /// Builds the backbone of `cfg` with `vb` at the model root: the ResNet under
    /// `backbone.bottom_up`, the FPN under `backbone`.
    pub fn new(cfg: &RcnnBackboneConfig, vb: VarBuilder) -> Result<Self> {
        cfg.validate()?;
        let vb = vb.pp("backbone");
        let bottom_up = ResNet::new(cfg, vb.pp("bottom_up"))?;
        let fpn = Fpn::new(cfg.out_channels, cfg.fpn_channels, vb)?;
        Ok(Self { bottom_up, fpn })
    }

    /// p2..p6 of `x` (B, `input_channels`, H, W) in detectron2's pixel space
    /// ([`detectron2_pixels`]); H and W must be multiples of [`SIZE_DIVISIBILITY`]. `train`
    /// selects batch statistics in trainable batch norms.
    pub fn forward(&self, x: &Tensor, train: bool) -> Result<Vec<Tensor>> {
        let (_, _, h, w) = x.dims4()?;
        if h == 0 || w == 0 || h % SIZE_DIVISIBILITY != 0 || w % SIZE_DIVISIBILITY != 0 {
            return Err(RcnnError::Shape(format!(
                "the R-CNN backbone takes sides that are positive multiples of \
                 {SIZE_DIVISIBILITY} (pad the batch), got {h}×{w}"
            )));
        }
        let features = self.bottom_up.forward(x, train)?;
        self.fpn.forward(&features)
    }

    /// res2..res5 of `x` (the ResNet alone).
    pub fn bottom_up(&self, x: &Tensor, train: bool) -> Result<Vec<Tensor>> {
        self.bottom_up.forward(x, train)
    }

    /// Channels of every output level.
    pub fn out_channels(&self) -> usize {
        self.fpn.channels()
    }

    /// Strides of p2..p6.
    pub fn strides(&self) -> [usize; 5] {
        FPN_STRIDES
    }
}
