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
//! PyTorch's eps 1e-5 and momentum 0.1 (d3g-model's `BatchNorm2d`; BatchNorm1d runs as it on
//! `(P, F, 1, 1)`); in train mode it is differentiable and updates the running statistics, which
//! are the `VarMap`'s own variables when the head is built from one, so a checkpoint saves
//! them. The grouped convolutions run group by group through d3g-model's CPU convolution.

use candle_core::{Module, Tensor};
use candle_nn::{Init, Linear, VarBuilder};
use d3g_model::batch_norm::BatchNorm2d;
use d3g_model::conv::{Conv2d, Conv2dConfig};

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
    convs: Vec<(GroupedConv, BatchNorm2d)>,
    fc: Vec<(Linear, BatchNorm2d)>,
    out: Linear,
}

/// A `groups = 3` convolution (one group per box role) under one weight `(3·out, in, k, k)`
/// and bias, as PyTorch stores it: each group's slice of the input through its slice of the
/// kernel with d3g-model's CPU convolution, the outputs concatenated.
#[derive(Debug, Clone)]
struct GroupedConv {
    groups: Vec<Conv2d>,
}

impl GroupedConv {
    fn new(cin: usize, cout: usize, k: usize, vb: VarBuilder) -> Result<Self> {
        // PyTorch's default init (kaiming-uniform with a = √5, i.e. U(±1/√fan_in), and the
        // same bound for the bias), fan_in = cin·k² per group.
        let bound = 1.0 / ((cin * k * k) as f64).sqrt();
        let init = Init::Uniform {
            lo: -bound,
            up: bound,
        };
        let weight = vb.get_with_hints((3 * cout, cin, k, k), "weight", init)?;
        let bias = vb.get_with_hints(3 * cout, "bias", init)?;
        let groups = (0..3)
            .map(|g| {
                Conv2d::from_tensors(
                    weight.narrow(0, g * cout, cout)?,
                    Some(bias.narrow(0, g * cout, cout)?),
                    Conv2dConfig::default(),
                )
            })
            .collect::<candle_core::Result<Vec<_>>>()?;
        Ok(Self { groups })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let cin = x.dim(1)? / 3;
        let outs = self
            .groups
            .iter()
            .enumerate()
            .map(|(g, conv)| Ok(conv.forward(&x.narrow(1, g * cin, cin)?)?))
            .collect::<Result<Vec<_>>>()?;
        Ok(Tensor::cat(&outs, 1)?)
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
            let conv = GroupedConv::new(cin, w, k, branch.pp(3 * step))?;
            let bn = BatchNorm2d::new(3 * w, branch.pp(3 * step + 1))?;
            convs.push((conv, bn));
            cin = w;
        }
        let head = vb.pp("relation_head");
        let mut fc = Vec::with_capacity(2);
        let mut fin = 3 * cin;
        for (step, &f) in config.fc.iter().enumerate() {
            let lin = candle_nn::linear(fin, f, head.pp(3 * step))?;
            let bn = BatchNorm2d::new(f, head.pp(3 * step + 1))?;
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
            h = bn.forward_relu(&conv.forward(&h)?, train)?;
        }
        let mut h = h.mean((2, 3))?;
        for (lin, bn) in &self.fc {
            // BatchNorm1d over (P, F) as BatchNorm2d over (P, F, 1, 1).
            let y = lin.forward(&h)?.unsqueeze(2)?.unsqueeze(3)?;
            h = bn.forward_relu(&y, train)?.squeeze(3)?.squeeze(2)?;
        }
        Ok(self.out.forward(&h)?)
    }
}
