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
//! in a ResNet is fused in as well ([`Norm2d::forward`]'s `relu`), and in train mode so is
//! the shortcut sum that ends a residual block ([`Norm2d::forward_add_relu`]). Elsewhere
//! they fall back to plain (differentiable) tensor ops.

use std::cell::Cell;
use std::sync::{Arc, Mutex};

use candle_core::{
    bail, CpuStorage, CustomOp3, DType, Layout, Result, Shape, Tensor, Var, WithDType,
};
use candle_nn::{Init, VarBuilder};
use rayon::prelude::*;

use crate::kernels::{by_dtype, cpu_slice, runs_fused, with_slices};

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

    /// `x·scale + shift` (then ReLU when `relu`), per channel of `x` (B, C, H, W).
    ///
    /// The buffers are read at every call (a checkpoint may be loaded into the `VarMap` after
    /// construction) and detached: they get no gradient.
    pub fn forward(&self, x: &Tensor, relu: bool) -> Result<Tensor> {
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
    /// running statistics otherwise; then ReLU when `relu`.
    pub fn forward(&self, x: &Tensor, train: bool, relu: bool) -> Result<Tensor> {
        self.forward_with(x, None, train, relu)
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

    /// Normalises `x` (B, C, H, W), then ReLU when `relu`.
    pub fn forward(&self, x: &Tensor, train: bool, relu: bool) -> Result<Tensor> {
        match self {
            Self::Frozen(bn) => bn.forward(x, relu),
            Self::Train(bn) => bn.forward(x, train, relu),
        }
    }

    /// `ReLU(norm(x) + shortcut)`, the end of a residual block (one fused op for train-mode
    /// batch norm on the CPU: the sum and the ReLU as separate tensor ops were two more
    /// full-size nodes per block, each with its own gradient buffers).
    pub fn forward_add_relu(&self, x: &Tensor, shortcut: &Tensor, train: bool) -> Result<Tensor> {
        match self {
            Self::Frozen(bn) => add_relu(&bn.forward(x, false)?, shortcut, true),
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

/// Batch statistics of one forward pass (f64, per channel, biased variance).
struct Stats {
    mean: Vec<f64>,
    var: Vec<f64>,
}

/// (x, weight, bias) → normalised with batch statistics; stores them for `bwd` and the
/// running-stat update.
struct BatchNormTrainOp {
    relu: bool,
    stats: Arc<Mutex<Option<Stats>>>,
}

/// `(B, C, H·W)` of a 4-d layout.
fn bchw(l: &Layout, op: &str) -> Result<(usize, usize, usize)> {
    match l.dims() {
        &[b, c, h, w] => Ok((b, c, h * w)),
        d => bail!("{op}: expected a 4-d (B, C, H, W) tensor, got {d:?}"),
    }
}

/// Per-channel mean and biased variance (two passes, f64 accumulators).
fn channel_stats<T: WithDType>(x: &[T], (b, c, hw): (usize, usize, usize)) -> Stats {
    let m = (b * hw) as f64;
    let (mean, var) = (0..c)
        .into_par_iter()
        .map(|ch| {
            let planes = (0..b).map(|bi| &x[(bi * c + ch) * hw..(bi * c + ch + 1) * hw]);
            let sum: f64 = planes.clone().map(|p| plane_sums(p, Sums::Values).0).sum();
            let mean = sum / m;
            let ss: f64 = planes
                .map(|p| plane_sums(p, Sums::SquaredDeviations(mean)).0)
                .sum();
            (mean, ss / m)
        })
        .unzip();
    Stats { mean, var }
}

/// What [`plane_sums`] adds up over a plane `p`.
#[derive(Clone, Copy)]
enum Sums<'a, T> {
    /// `(Σ p, 0)`.
    Values,
    /// `(Σ (p − μ)², 0)`.
    SquaredDeviations(f64),
    /// `(Σ g', Σ g'·(x − center))` for the gradient `p`: `g'` is `p` through the ReLU that
    /// ended the op (zero where its output `y` is not positive), when there was one.
    Gradient {
        x: &'a [T],
        y: Option<&'a [T]>,
        center: f64,
    },
}

crate::kernels::multiversion!(
    /// The sums `what` over one plane `p`, in f64.
    fn plane_sums = plane_sums_body, (p: &[T], what: Sums<'_, T>) -> (f64, f64));

#[inline(always)]
fn plane_sums_body<T: WithDType>(p: &[T], what: Sums<'_, T>) -> (f64, f64) {
    match what {
        Sums::Values => lane_sums([p, p, p], |v, _, _| (v.to_f64(), 0.0)),
        Sums::SquaredDeviations(mu) => {
            lane_sums([p, p, p], |v, _, _| ((v.to_f64() - mu).powi(2), 0.0))
        }
        Sums::Gradient { x, y: None, center } => lane_sums([p, x, x], |g, x, _| {
            let g = g.to_f64();
            (g, g * (x.to_f64() - center))
        }),
        Sums::Gradient {
            x,
            y: Some(y),
            center,
        } => lane_sums([p, x, y], |g, x, y| {
            let g = through_relu(g, Some(y)).to_f64();
            (g, g * (x.to_f64() - center))
        }),
    }
}

/// `(Σ u_i, Σ v_i)` for `(u_i, v_i) = term(a_i, b_i, c_i)` over three equally long slices
/// (callers pass one slice twice where they need fewer), in f64 with eight accumulators
/// side by side: one chain of dependent adds made these reductions latency-bound (batch norm
/// was ~10 % of a training step). Fixed-width chunks let the compiler vectorise the terms.
#[inline(always)]
fn lane_sums<T: WithDType>(
    [a, b, c]: [&[T]; 3],
    term: impl Fn(T, T, T) -> (f64, f64),
) -> (f64, f64) {
    const LANES: usize = 8;
    let n = a.len().min(b.len()).min(c.len());
    let (a, b, c) = (&a[..n], &b[..n], &c[..n]);
    let (mut su, mut sv) = ([0f64; LANES], [0f64; LANES]);
    let chunks = a
        .chunks_exact(LANES)
        .zip(b.chunks_exact(LANES))
        .zip(c.chunks_exact(LANES));
    for ((a, b), c) in chunks {
        for j in 0..LANES {
            let (u, v) = term(a[j], b[j], c[j]);
            su[j] += u;
            sv[j] += v;
        }
    }
    let (mut u, mut v) = (su.iter().sum::<f64>(), sv.iter().sum::<f64>());
    for i in n - n % LANES..n {
        let (du, dv) = term(a[i], b[i], c[i]);
        u += du;
        v += dv;
    }
    (u, v)
}

/// The gradient at one position through the optional ReLU that ended the forward op: zero
/// where its output `y` is not positive.
#[inline(always)]
fn through_relu<T: WithDType>(g: T, y: Option<T>) -> T {
    match y {
        Some(y) if y <= T::zero() => T::zero(),
        _ => g,
    }
}

/// Per channel, `(Σ g', Σ g'·(x − center[c]))` over the batch and the plane, where `g'` is
/// the gradient `g` through the ReLU (`y` the op's output, when it ended in one).
fn channel_grad_sums<T: WithDType>(
    (g, x, y): (&[T], &[T], Option<&[T]>),
    (b, c, hw): (usize, usize, usize),
    center: impl Fn(usize) -> f64 + Sync,
) -> (Vec<f64>, Vec<f64>) {
    (0..c)
        .into_par_iter()
        .map(|ch| {
            let mu = center(ch);
            (0..b)
                .map(|bi| {
                    let r = (bi * c + ch) * hw..(bi * c + ch + 1) * hw;
                    let what = Sums::Gradient {
                        x: &x[r.clone()],
                        y: y.map(|y| &y[r.clone()]),
                        center: mu,
                    };
                    plane_sums(&g[r], what)
                })
                .fold((0.0, 0.0), |(a, b), (u, v)| (a + u, b + v))
        })
        .unzip()
}

/// Writes `y = x·a[c] + s[c] (+ shortcut)` (ReLU optional) plane by plane.
fn affine_planes<T: WithDType>(
    x: &[T],
    (a, s): (&[T], &[T]),
    shortcut: Option<&[T]>,
    (c, hw): (usize, usize),
    relu: bool,
) -> Vec<T> {
    let hw = hw.max(1);
    let mut y = vec![T::zero(); x.len()];
    y.par_chunks_mut(hw)
        .zip(x.par_chunks(hw))
        .enumerate()
        .for_each(|(p, (yo, xi))| {
            let (a, s) = (a[p % c], s[p % c]);
            let clip = |v: T| if relu && v < T::zero() { T::zero() } else { v };
            match shortcut.map(|r| &r[p * hw..(p + 1) * hw]) {
                Some(r) => yo
                    .iter_mut()
                    .zip(xi.iter().zip(r))
                    .for_each(|(o, (&v, &r))| *o = clip(v * a + s + r)),
                None => yo
                    .iter_mut()
                    .zip(xi)
                    .for_each(|(o, &v)| *o = clip(v * a + s)),
            }
        });
    y
}

impl BatchNormTrainOp {
    /// Normalises `x` with its batch statistics (recorded for `bwd` and the running-stat
    /// update), scales by `w`, shifts by `b`, adds `shortcut`, then the optional ReLU.
    fn forward<T: WithDType>(
        &self,
        x: &[T],
        (w, b): (&[T], &[T]),
        shortcut: Option<&[T]>,
        dims: (usize, usize, usize),
    ) -> Result<Vec<T>> {
        let (_, c, hw) = dims;
        if w.len() != c || b.len() != c {
            bail!(
                "batch norm: weight/bias have {}/{} entries for {c} channels",
                w.len(),
                b.len()
            );
        }
        let st = channel_stats(x, dims);
        let inv: Vec<f64> = st.var.iter().map(|v| 1.0 / (v + EPS).sqrt()).collect();
        let a: Vec<T> = (0..c)
            .map(|i| T::from_f64(w[i].to_f64() * inv[i]))
            .collect();
        let s: Vec<T> = (0..c)
            .map(|i| T::from_f64(b[i].to_f64() - st.mean[i] * w[i].to_f64() * inv[i]))
            .collect();
        let y = affine_planes(x, (&a, &s), shortcut, (c, hw), self.relu);
        *self
            .stats
            .lock()
            .map_err(|_| candle_core::Error::Msg("batch norm stats lock poisoned".into()))? =
            Some(st);
        Ok(y)
    }

    /// The gradients of [`Self::forward`]; the shortcut's (the output gradient through the
    /// ReLU) only when `shortcut_grad`.
    fn backward(
        &self,
        (x, w): (&Tensor, &Tensor),
        res: &Tensor,
        grad: &Tensor,
        shortcut_grad: bool,
    ) -> Result<BnGrads> {
        let guard = self
            .stats
            .lock()
            .map_err(|_| candle_core::Error::Msg("batch norm stats lock poisoned".into()))?;
        let Some(st) = guard.as_ref() else {
            bail!("batch norm backward before forward")
        };
        by_dtype!(dtype x.dtype(), "batch norm backward", |T| {
            bn_backward::<T>(x, w, res, grad, st, self.relu, shortcut_grad)
        })
    }
}

impl CustomOp3 for BatchNormTrainOp {
    fn name(&self) -> &'static str {
        "d3g-batch-norm-train"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let dims = bchw(l1, self.name())?;
        by_dtype!(s1, self.name(), |T| {
            let x = cpu_slice::<T>(s1, l1, "batch norm input")?;
            let w = cpu_slice::<T>(s2, l2, "batch norm weight")?;
            let b = cpu_slice::<T>(s3, l3, "batch norm bias")?;
            let y = self.forward(x, (w, b), None, dims)?;
            Ok((T::to_cpu_storage_owned(y), l1.shape().clone()))
        })
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _b: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let g = self.backward((x, w), res, grad, false)?;
        Ok((g.dx, Some(g.dgamma), Some(g.dbeta)))
    }
}

/// (x, [weight ‖ bias], shortcut) → `ReLU(bn(x) + shortcut)` (ReLU as the wrapped op's
/// `relu`): the batch norm that ends a residual block.
struct BatchNormAddOp(BatchNormTrainOp);

impl CustomOp3 for BatchNormAddOp {
    fn name(&self) -> &'static str {
        "d3g-batch-norm-add-train"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let dims = bchw(l1, self.name())?;
        if l3.dims() != l1.dims() {
            bail!(
                "{}: shortcut {:?} does not match the input {:?}",
                self.name(),
                l3.dims(),
                l1.dims()
            );
        }
        by_dtype!(s1, self.name(), |T| {
            let x = cpu_slice::<T>(s1, l1, "batch norm input")?;
            let wb = cpu_slice::<T>(s2, l2, "batch norm weight and bias")?;
            let r = cpu_slice::<T>(s3, l3, "batch norm shortcut")?;
            let (w, b) = wb.split_at(wb.len() / 2);
            let y = self.0.forward(x, (w, b), Some(r), dims)?;
            Ok((T::to_cpu_storage_owned(y), l1.shape().clone()))
        })
    }

    fn bwd(
        &self,
        x: &Tensor,
        wb: &Tensor,
        _shortcut: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let c = x.dim(1)?;
        let g = self
            .0
            .backward((x, &wb.narrow(0, 0, c)?), res, grad, true)?;
        let dwb = Tensor::cat(&[&g.dgamma, &g.dbeta], 0)?;
        Ok((g.dx, Some(dwb), g.dshortcut))
    }
}

/// Gradients of a train-mode batch norm.
struct BnGrads {
    dx: Option<Tensor>,
    dgamma: Tensor,
    dbeta: Tensor,
    /// The gradient of the added shortcut (the output gradient through the ReLU).
    dshortcut: Option<Tensor>,
}

fn bn_backward<T: WithDType>(
    x: &Tensor,
    w: &Tensor,
    res: &Tensor,
    grad: &Tensor,
    st: &Stats,
    relu: bool,
    shortcut_grad: bool,
) -> Result<BnGrads> {
    let (b, c, h, wd) = x.dims4()?;
    let dims = (b, c, h * wd);
    let m = (b * h * wd) as f64;
    let inv: Vec<f64> = st.var.iter().map(|v| 1.0 / (v + EPS).sqrt()).collect();
    let (x, w, res, grad) = (
        x.contiguous()?,
        w.contiguous()?,
        res.contiguous()?,
        grad.contiguous()?,
    );
    let dev = x.device();
    with_slices::<T, _>(&[&x, &w, &grad, &res], |s| {
        let (xs, ws, g) = (s[0], s[1], s[2]);
        let y = relu.then_some(s[3]);
        // Per channel: Σ g (= dβ) and Σ g·(x − μ), which times 1/σ is dγ.
        let (dbeta, mut dgamma) = channel_grad_sums((g, xs, y), dims, |ch| st.mean[ch]);
        dgamma.iter_mut().zip(&inv).for_each(|(d, i)| *d *= i);
        // dx = γ·inv/M · (M·g − dβ − x̂·dγ) = k1·g + k2·x + k3 per channel.
        let dx = if x.track_op() {
            let coef: Vec<(T, T, T)> = (0..c)
                .map(|ch| {
                    let k1 = ws[ch].to_f64() * inv[ch];
                    let k2 = -k1 * inv[ch] * dgamma[ch] / m;
                    let k3 = -k1 * dbeta[ch] / m - k2 * st.mean[ch];
                    (T::from_f64(k1), T::from_f64(k2), T::from_f64(k3))
                })
                .collect();
            let hw = dims.2.max(1);
            let mut dx = vec![T::zero(); xs.len()];
            dx.par_chunks_mut(hw).enumerate().for_each(|(p, o)| {
                let (k1, k2, k3) = coef[p % c];
                let r = p * hw..(p + 1) * hw;
                let (g, x, y) = (&g[r.clone()], &xs[r.clone()], y.map(|y| &y[r]));
                for (i, o) in o.iter_mut().enumerate() {
                    *o = k1 * through_relu(g[i], y.map(|y| y[i])) + k2 * x[i] + k3;
                }
            });
            Some(Tensor::from_vec(dx, x.shape(), dev)?)
        } else {
            None
        };
        let dshortcut = if shortcut_grad {
            let gs: Vec<T> = match y {
                Some(y) => g
                    .iter()
                    .zip(y)
                    .map(|(&g, &y)| through_relu(g, Some(y)))
                    .collect(),
                None => g.to_vec(),
            };
            Some(Tensor::from_vec(gs, x.shape(), dev)?)
        } else {
            None
        };
        Ok(BnGrads {
            dx,
            dgamma: per_channel::<T>(dgamma, dev)?,
            dbeta: per_channel::<T>(dbeta, dev)?,
            dshortcut,
        })
    })
}

/// A (C) tensor of dtype `T` from f64 values.
fn per_channel<T: WithDType>(v: Vec<f64>, dev: &candle_core::Device) -> Result<Tensor> {
    let n = v.len();
    Tensor::from_vec(v.into_iter().map(T::from_f64).collect::<Vec<T>>(), n, dev)
}

/// (x, scale, shift) → `x·scale[c] + shift[c]`, ReLU optional.
struct ChannelAffineOp {
    relu: bool,
}

impl CustomOp3 for ChannelAffineOp {
    fn name(&self) -> &'static str {
        "d3g-channel-affine"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (_, c, hw) = bchw(l1, self.name())?;
        by_dtype!(s1, self.name(), |T| {
            let x = cpu_slice::<T>(s1, l1, "channel affine input")?;
            let a = cpu_slice::<T>(s2, l2, "channel affine scale")?;
            let s = cpu_slice::<T>(s3, l3, "channel affine shift")?;
            if a.len() != c || s.len() != c {
                bail!(
                    "channel affine: scale/shift have {}/{} entries for {c} channels",
                    a.len(),
                    s.len()
                );
            }
            Ok((
                T::to_cpu_storage_owned(affine_planes(x, (a, s), None, (c, hw), self.relu)),
                l1.shape().clone(),
            ))
        })
    }

    fn bwd(
        &self,
        x: &Tensor,
        scale: &Tensor,
        shift: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        by_dtype!(dtype x.dtype(), "channel affine backward", |T| {
            affine_backward::<T>(x, scale, shift, res, grad, self.relu)
        })
    }
}

fn affine_backward<T: WithDType>(
    x: &Tensor,
    scale: &Tensor,
    shift: &Tensor,
    res: &Tensor,
    grad: &Tensor,
    relu: bool,
) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
    let (b, c, h, w) = x.dims4()?;
    let dims = (b, c, h * w);
    let dev = x.device();
    let (xc, a, res, grad) = (
        x.contiguous()?,
        scale.contiguous()?,
        res.contiguous()?,
        grad.contiguous()?,
    );
    with_slices::<T, _>(&[&xc, &a, &grad, &res], |s| {
        let (xs, a, g) = (s[0], s[1], s[2]);
        let y = relu.then_some(s[3]);
        let dx = if x.track_op() {
            let hw = dims.2.max(1);
            let mut dx = vec![T::zero(); g.len()];
            dx.par_chunks_mut(hw).enumerate().for_each(|(p, o)| {
                let r = p * hw..(p + 1) * hw;
                let (g, y, a) = (&g[r.clone()], y.map(|y| &y[r]), a[p % c]);
                for (i, o) in o.iter_mut().enumerate() {
                    *o = through_relu(g[i], y.map(|y| y[i])) * a;
                }
            });
            Some(Tensor::from_vec(dx, x.shape(), dev)?)
        } else {
            None
        };
        if !scale.track_op() && !shift.track_op() {
            return Ok((dx, None, None));
        }
        let (dshift, dscale) = channel_grad_sums((g, xs, y), dims, |_| 0.0);
        let dscale = match scale.track_op() {
            true => Some(per_channel::<T>(dscale, dev)?),
            false => None,
        };
        let dshift = match shift.track_op() {
            true => Some(per_channel::<T>(dshift, dev)?),
            false => None,
        };
        Ok((dx, dscale, dshift))
    })
}
