//! Batch normalisation for the backbones: DETR's frozen variant and a trainable one.
//!
//! - [`FrozenBatchNorm2d`] (DETR `backbone.py`): `weight`, `bias`, `running_mean`,
//!   `running_var` are fixed buffers (eps 1e-5); `y = x·scale + shift` with
//!   `scale = weight / √(running_var + eps)`, `shift = bias − running_mean·scale`. Gradients
//!   flow to the input only. DETR drops `num_batches_tracked`, and so do we.
//! - [`BatchNorm2d`] (`torch.nn.BatchNorm2d`, momentum 0.1, eps 1e-5): in train mode it
//!   normalises with the batch statistics (biased variance) and moves the running statistics
//!   towards them (unbiased variance, as PyTorch) through `Var::set`; in eval mode it uses
//!   the running statistics. Running statistics never receive gradients.
//!
//! On the CPU both are fused custom ops with an analytic backward (written as plain tensor
//! ops, batch norm took half of the backbone's time); the ReLU that follows most batch norms
//! in a ResNet is fused in as well ([`Norm2d::forward_relu`]), and in train mode so is
//! the shortcut sum that ends a residual block ([`Norm2d::forward_add_relu`]). Elsewhere
//! they fall back to plain (differentiable) tensor ops.
//! The custom ops and their kernels are in the submodule `cpu_ops`.

mod cpu_ops;

use std::cell::Cell;
use std::sync::{Arc, Mutex};

use candle_core::{bail, DType, Result, Tensor, Var};
use candle_nn::{Init, VarBuilder};

use crate::kernels::runs_fused;
use cpu_ops::{BatchNormAddOp, BatchNormTrainOp, ChannelAffineOp};

/// PyTorch's default epsilon.
pub const EPS: f64 = 1e-5;
/// PyTorch's default momentum for the running statistics.
pub const MOMENTUM: f64 = 0.1;

/// DETR's `FrozenBatchNorm2d`: fixed statistics and affine parameters.
#[derive(Clone, Debug)]
pub struct FrozenBatchNorm2d {
    weight: Tensor,
    bias: Tensor,
    running_mean: Tensor,
    running_var: Tensor,
}

impl FrozenBatchNorm2d {
    /// Loads `weight`, `bias`, `running_mean`, `running_var` (each `channels` long) under `vb`.
    pub fn new(channels: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            weight: vb.get_with_hints(channels, "weight", Init::Const(1.0))?,
            bias: vb.get_with_hints(channels, "bias", Init::Const(0.0))?,
            running_mean: vb.get_with_hints(channels, "running_mean", Init::Const(0.0))?,
            running_var: vb.get_with_hints(channels, "running_var", Init::Const(1.0))?,
        })
    }

    /// `x·scale + shift`, per channel of `x` (B, C, H, W).
    ///
    /// The buffers are read at every call (a checkpoint may be loaded into the `VarMap` after
    /// construction) and detached: they get no gradient.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.forward_with(x, false)
    }

    /// [`Self::forward`], then ReLU (one fused op on the CPU).
    pub fn forward_relu(&self, x: &Tensor) -> Result<Tensor> {
        self.forward_with(x, true)
    }

    fn forward_with(&self, x: &Tensor, relu: bool) -> Result<Tensor> {
        let scale = (self.weight.detach() / (self.running_var.detach() + EPS)?.sqrt()?)?;
        let shift = (self.bias.detach() - (self.running_mean.detach() * &scale)?)?;
        channel_affine(x, &scale, &shift, relu)
    }
}

thread_local! {
    static TRACK_RUNNING_STATS: Cell<bool> = const { Cell::new(true) };
}

/// Runs `f` with every train-mode [`BatchNorm2d`] on this thread normalising by its batch
/// statistics as usual but leaving the running statistics alone.
///
/// For data-parallel training: each replica normalises by its own share of the batch (as
/// unsynchronised multi-GPU batch norm), and only the first replica moves the running
/// statistics, so their value does not depend on which thread finishes first.
pub fn without_running_stats<R>(f: impl FnOnce() -> R) -> R {
    struct Restore(bool);
    impl Drop for Restore {
        fn drop(&mut self) {
            TRACK_RUNNING_STATS.with(|t| t.set(self.0));
        }
    }
    let _restore = Restore(TRACK_RUNNING_STATS.with(|t| t.replace(false)));
    f()
}

/// `torch.nn.BatchNorm2d` with affine parameters and running statistics.
#[derive(Clone, Debug)]
pub struct BatchNorm2d {
    weight: Tensor,
    bias: Tensor,
    running_mean: Var,
    running_var: Var,
}

impl BatchNorm2d {
    /// Loads `weight` (init 1), `bias` (0), `running_mean` (0), `running_var` (1) under `vb`.
    ///
    /// With a `VarMap`-backed builder the running statistics are the map's own variables, so
    /// their updates are saved with the checkpoint.
    pub fn new(channels: usize, vb: VarBuilder) -> Result<Self> {
        let weight = vb.get_with_hints(channels, "weight", Init::Const(1.0))?;
        let bias = vb.get_with_hints(channels, "bias", Init::Const(0.0))?;
        let mean = vb.get_with_hints(channels, "running_mean", Init::Const(0.0))?;
        let var = vb.get_with_hints(channels, "running_var", Init::Const(1.0))?;
        Ok(Self {
            weight,
            bias,
            running_mean: Var::from_tensor(&mean)?,
            running_var: Var::from_tensor(&var)?,
        })
    }

    /// The running mean (C).
    pub fn running_mean(&self) -> &Tensor {
        self.running_mean.as_tensor()
    }

    /// The running variance (C).
    pub fn running_var(&self) -> &Tensor {
        self.running_var.as_tensor()
    }

    /// Normalises `x` (B, C, H, W): batch statistics and a running-stat update when `train`,
    /// running statistics otherwise.
    pub fn forward(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        self.forward_with(x, None, train, false)
    }

    /// [`Self::forward`], then ReLU (one fused op on the CPU).
    pub fn forward_relu(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        self.forward_with(x, None, train, true)
    }

    /// `ReLU(bn(x) + shortcut)`, the end of a residual block.
    pub fn forward_add_relu(&self, x: &Tensor, shortcut: &Tensor, train: bool) -> Result<Tensor> {
        self.forward_with(x, Some(shortcut), train, true)
    }

    /// [`Self::forward`] with `shortcut` added before the ReLU. In train mode on the CPU the
    /// sum is part of the fused op; otherwise it is a separate tensor op.
    fn forward_with(
        &self,
        x: &Tensor,
        shortcut: Option<&Tensor>,
        train: bool,
        relu: bool,
    ) -> Result<Tensor> {
        if crate::dtype::is_half(x.dtype()) {
            // Half precision (a compute copy): statistics and normalisation in f32.
            let f32 = |t: &Tensor| t.to_dtype(DType::F32);
            let shortcut = shortcut.map(f32).transpose()?;
            let x32 = f32(x)?;
            let y = self.forward_with(&x32, shortcut.as_ref(), train, relu)?;
            return y.to_dtype(x.dtype());
        }
        if self.weight.dtype() != x.dtype() {
            let cast = Self {
                weight: self.weight.to_dtype(x.dtype())?,
                bias: self.bias.to_dtype(x.dtype())?,
                running_mean: self.running_mean.clone(),
                running_var: self.running_var.clone(),
            };
            return cast.forward_with(x, shortcut, train, relu);
        }
        if !train {
            let scale = (&self.weight / (self.running_var.as_tensor().detach() + EPS)?.sqrt()?)?;
            let shift = (&self.bias - (self.running_mean.as_tensor().detach() * &scale)?)?;
            return match shortcut {
                None => channel_affine(x, &scale, &shift, relu),
                Some(r) => add_relu(&channel_affine(x, &scale, &shift, false)?, r, relu),
            };
        }
        if let Some(r) = shortcut {
            if r.dims() != x.dims() {
                bail!(
                    "batch norm: shortcut {:?} does not match the input {:?}",
                    r.dims(),
                    x.dims()
                );
            }
        }
        let (b, c, h, w) = x.dims4()?;
        let count = b * h * w;
        if count < 2 {
            bail!(
                "batch norm in train mode needs more than one value per channel, got input {:?}",
                x.dims()
            );
        }
        let (y, mean, var) = if runs_fused(x) {
            let stats = Arc::new(Mutex::new(None));
            let op = BatchNormTrainOp {
                relu,
                stats: stats.clone(),
            };
            let x = x.contiguous()?;
            let y = match shortcut {
                None => x.apply_op3(&self.weight.contiguous()?, &self.bias.contiguous()?, op)?,
                Some(r) => {
                    let params = Tensor::cat(&[&self.weight, &self.bias], 0)?;
                    x.apply_op3(&params, &r.contiguous()?, BatchNormAddOp(op))?
                }
            };
            let guard = stats
                .lock()
                .map_err(|_| candle_core::Error::Msg("batch norm stats lock poisoned".into()))?;
            let Some(s) = guard.as_ref() else {
                bail!("batch norm forward did not record statistics")
            };
            let dev = x.device();
            let mean = Tensor::from_vec(s.mean.clone(), c, dev)?;
            let var = Tensor::from_vec(s.var.clone(), c, dev)?;
            (y, mean, var)
        } else {
            let mean = x.mean_keepdim(0)?.mean_keepdim(2)?.mean_keepdim(3)?;
            let centered = x.broadcast_sub(&mean)?;
            let var = centered
                .sqr()?
                .mean_keepdim(0)?
                .mean_keepdim(2)?
                .mean_keepdim(3)?;
            let normed = centered.broadcast_div(&(&var + EPS)?.sqrt()?)?;
            let shape = (1, c, 1, 1);
            let y = normed
                .broadcast_mul(&self.weight.reshape(shape)?)?
                .broadcast_add(&self.bias.reshape(shape)?)?;
            let y = match shortcut {
                Some(r) => add_relu(&y, r, relu)?,
                None if relu => y.relu()?,
                None => y,
            };
            let mean = mean.flatten_all()?.detach().to_dtype(DType::F64)?;
            let var = var.flatten_all()?.detach().to_dtype(DType::F64)?;
            (y, mean, var)
        };
        if !TRACK_RUNNING_STATS.with(Cell::get) {
            return Ok(y);
        }
        let dtype = self.running_mean.dtype();
        let unbiased = (var * (count as f64 / (count - 1) as f64))?;
        let rm = self.running_mean.as_tensor().to_dtype(DType::F64)?;
        let rv = self.running_var.as_tensor().to_dtype(DType::F64)?;
        let new_mean = ((rm * (1.0 - MOMENTUM))? + (mean * MOMENTUM)?)?;
        let new_var = ((rv * (1.0 - MOMENTUM))? + (unbiased * MOMENTUM)?)?;
        self.running_mean.set(&new_mean.to_dtype(dtype)?)?;
        self.running_var.set(&new_var.to_dtype(dtype)?)?;
        Ok(y)
    }
}

/// Either batch norm, chosen by `frozen` at construction.
#[derive(Clone, Debug)]
pub enum Norm2d {
    /// Fixed statistics (pretrained ResNets).
    Frozen(FrozenBatchNorm2d),
    /// Trainable, with running statistics (training from scratch).
    Train(BatchNorm2d),
}

impl Norm2d {
    /// A [`FrozenBatchNorm2d`] when `frozen`, else a [`BatchNorm2d`], under `vb`.
    pub fn new(channels: usize, frozen: bool, vb: VarBuilder) -> Result<Self> {
        Ok(if frozen {
            Self::Frozen(FrozenBatchNorm2d::new(channels, vb)?)
        } else {
            Self::Train(BatchNorm2d::new(channels, vb)?)
        })
    }

    /// Normalises `x` (B, C, H, W); `train` matters to the trainable norm only.
    pub fn forward(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        match self {
            Self::Frozen(bn) => bn.forward(x),
            Self::Train(bn) => bn.forward(x, train),
        }
    }

    /// [`Self::forward`], then ReLU (one fused op on the CPU).
    pub fn forward_relu(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        match self {
            Self::Frozen(bn) => bn.forward_relu(x),
            Self::Train(bn) => bn.forward_relu(x, train),
        }
    }

    /// `ReLU(norm(x) + shortcut)`, the end of a residual block (one fused op for train-mode
    /// batch norm on the CPU: the sum and the ReLU as separate tensor ops were two more
    /// full-size nodes per block, each with its own gradient buffers).
    pub fn forward_add_relu(&self, x: &Tensor, shortcut: &Tensor, train: bool) -> Result<Tensor> {
        match self {
            Self::Frozen(bn) => add_relu(&bn.forward(x)?, shortcut, true),
            Self::Train(bn) => bn.forward_add_relu(x, shortcut, train),
        }
    }
}

/// `y + shortcut`, then ReLU when `relu`, as tensor ops.
fn add_relu(y: &Tensor, shortcut: &Tensor, relu: bool) -> Result<Tensor> {
    let sum = (y + shortcut)?;
    if relu {
        sum.relu()
    } else {
        Ok(sum)
    }
}

/// `y = x·scale[c] + shift[c]` (then ReLU) for `x` (B, C, H, W); differentiable in all three.
pub fn channel_affine(x: &Tensor, scale: &Tensor, shift: &Tensor, relu: bool) -> Result<Tensor> {
    let c = x.dim(1)?;
    if scale.dims() != [c] || shift.dims() != [c] {
        bail!(
            "channel affine: scale {:?} / shift {:?} must have {c} entries",
            scale.dims(),
            shift.dims()
        );
    }
    if runs_fused(x) && x.rank() == 4 {
        let op = ChannelAffineOp { relu };
        return x
            .contiguous()?
            .apply_op3(&scale.contiguous()?, &shift.contiguous()?, op);
    }
    let shape = (1, c, 1, 1);
    let y = x
        .broadcast_mul(&scale.reshape(shape)?)?
        .broadcast_add(&shift.reshape(shape)?)?;
    if relu {
        y.relu()
    } else {
        Ok(y)
    }
}
