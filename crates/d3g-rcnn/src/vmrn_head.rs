//! VMRN's relation head (`VMN_Head` of the D3G code): per triu pair, the three pooled maps
//! `[subject i, object j, union]` (in [`vmrn_rois`](crate::vmrn_rois) order) stacked to
//! `3·in_channels` channels, a relation branch of three independent branches (grouped
//! convolutions, `groups = 3`, one group per box role), a global average pool and a 3-way
//! classifier.
//!
//! Layers, each convolution followed by BatchNorm2d and ReLU (paper widths in brackets):
//! 1×1 `c → w0` (256 → 256), 3×3 `w0 → w1` without padding (256 → 256, 7×7 → 5×5), 1×1
//! `w1 → w2` (256 → 512), 3×3 `w2 → w3` without padding (512 → 64, 5×5 → 3×3), per role;
//! the average pool gives `3·w3` features (192). Classifier: Linear `3·w3 → f0` (4096),
//! BatchNorm1d, ReLU, Linear `f0 → f1` (1024), BatchNorm1d, ReLU, Linear `f1 → 3`.
//!
//! Parameter names are the reference's state-dict names: `relation_branch.{0,3,6,9}.weight`
//! / `.bias` (the convolutions, with biases, weight `(3·out, in, k, k)`),
//! `relation_branch.{1,4,7,10}.{weight,bias,running_mean,running_var}` (BatchNorm2d over all
//! `3·out` channels), `relation_head.{0,3,6}.{weight,bias}` (Linear, weight `(out, in)`) and
//! `relation_head.{1,4}.{weight,bias,running_mean,running_var}` (BatchNorm1d). BatchNorm uses
//! PyTorch's eps 1e-5 and momentum 0.1; candle's train path is composed ops, so it is
//! differentiable, and it updates the running statistics held by the layer (not those of the
//! `VarBuilder`'s backing store).

use candle_core::{Module, ModuleT, Tensor};
use candle_nn::{BatchNorm, BatchNormConfig, Conv2d, Conv2dConfig, Linear, VarBuilder};

use crate::error::{RcnnError, Result};

/// The widths of the head.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VmrnHeadConfig {
    /// Channels of each pooled map (256); the input has `3 * in_channels`.
    pub in_channels: usize,
    /// Output channels per role of the four convolutions (256, 256, 512, 64).
    pub widths: [usize; 4],
    /// Widths of the two hidden classifier layers (4096, 1024).
    pub fc: [usize; 2],
}

impl VmrnHeadConfig {
    /// The paper's head: 256 channels per role, widths 256 / 256 / 512 / 64, FC 4096 / 1024.
    pub fn paper() -> Self {
        Self {
            in_channels: 256,
            widths: [256, 256, 512, 64],
            fc: [4096, 1024],
        }
    }

    /// A small head for tests: 8 channels per role, widths 8 / 8 / 16 / 4, FC 32 / 16.
    pub fn small() -> Self {
        Self {
            in_channels: 8,
            widths: [8, 8, 16, 4],
            fc: [32, 16],
        }
    }
}

impl Default for VmrnHeadConfig {
    fn default() -> Self {
        Self::paper()
    }
}

/// The number of relation classes: 0 none, 1 `A[i][j]`, 2 `A[j][i]`.
pub const VMRN_CLASSES: usize = 3;

/// The pooled map size the head expects (7×7).
pub const VMRN_POOLED: usize = 7;

/// VMRN's relation head; see the [module docs](self).
#[derive(Debug, Clone)]
pub struct VmrnHead {
    config: VmrnHeadConfig,
    convs: Vec<(Conv2d, BatchNorm)>,
    fc: Vec<(Linear, BatchNorm)>,
    out: Linear,
}

fn bn_config() -> BatchNormConfig {
    BatchNormConfig {
        eps: 1e-5,
        remove_mean: true,
        affine: true,
        momentum: 0.1,
    }
}

impl VmrnHead {
    /// Builds the head from `vb` under the reference's names (see the [module docs](self)).
    ///
    /// # Errors
    /// [`RcnnError::Param`] for a zero width; [`RcnnError::Candle`] for missing or misshapen
    /// parameters.
    pub fn new(config: VmrnHeadConfig, vb: VarBuilder) -> Result<Self> {
        if config.in_channels == 0 || config.widths.contains(&0) || config.fc.contains(&0) {
            return Err(RcnnError::Param(format!(
                "VMRN head widths must be positive: {config:?}"
            )));
        }
        let branch = vb.pp("relation_branch");
        let kernels = [1, 3, 1, 3];
        let mut convs = Vec::with_capacity(4);
        let mut cin = config.in_channels;
        for (step, (&w, &k)) in config.widths.iter().zip(&kernels).enumerate() {
            let cfg = Conv2dConfig {
                groups: 3,
                ..Default::default()
            };
            let conv = candle_nn::conv2d(3 * cin, 3 * w, k, cfg, branch.pp(3 * step))?;
            let bn = candle_nn::batch_norm(3 * w, bn_config(), branch.pp(3 * step + 1))?;
            convs.push((conv, bn));
            cin = w;
        }
        let head = vb.pp("relation_head");
        let mut fc = Vec::with_capacity(2);
        let mut fin = 3 * cin;
        for (step, &f) in config.fc.iter().enumerate() {
            let lin = candle_nn::linear(fin, f, head.pp(3 * step))?;
            let bn = candle_nn::batch_norm(f, bn_config(), head.pp(3 * step + 1))?;
            fc.push((lin, bn));
            fin = f;
        }
        let out = candle_nn::linear(fin, VMRN_CLASSES, head.pp(6))?;
        Ok(Self {
            config,
            convs,
            fc,
            out,
        })
    }

    /// The head's widths.
    pub fn config(&self) -> VmrnHeadConfig {
        self.config
    }

    /// The 3-way logits `(P, 3)` of `x`, the stacked maps `(P, 3·in_channels, 7, 7)`
    /// (`[subject, object, union]` per pair). `train` selects BatchNorm's batch statistics
    /// (and updates its running statistics) over its running statistics.
    ///
    /// # Errors
    /// [`RcnnError::Shape`] for a wrong input shape; [`RcnnError::Candle`].
    pub fn forward(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let c = 3 * self.config.in_channels;
        match x.dims() {
            &[_, ch, h, w] if ch == c && h == VMRN_POOLED && w == VMRN_POOLED => {}
            d => {
                return Err(RcnnError::Shape(format!(
                    "VMRN head input must be (P, {c}, 7, 7), got {d:?}"
                )))
            }
        }
        let mut h = x.clone();
        for (conv, bn) in &self.convs {
            h = bn.forward_t(&conv.forward(&h)?, train)?.relu()?;
        }
        let mut h = h.mean((2, 3))?;
        for (lin, bn) in &self.fc {
            h = bn.forward_t(&lin.forward(&h)?, train)?.relu()?;
        }
        Ok(self.out.forward(&h)?)
    }
}
