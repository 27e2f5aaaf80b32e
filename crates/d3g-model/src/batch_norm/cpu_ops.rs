//! The CPU custom ops of batch norm: train-mode batch norm (alone or ending a residual
//! block) and the per-channel affine map of the frozen and eval-mode variants, each with
//! its analytic backward. Reductions run in f64.

use std::sync::{Arc, Mutex};

use candle_core::{bail, CpuStorage, CustomOp3, Layout, Result, Shape, Tensor, WithDType};
use rayon::prelude::*;

use super::EPS;
use crate::kernels::{by_dtype, cpu_slice, with_slices};

/// Batch statistics of one forward pass (f64, per channel, biased variance).
pub(super) struct Stats {
    pub(super) mean: Vec<f64>,
    pub(super) var: Vec<f64>,
}

/// (x, weight, bias) → normalised with batch statistics; stores them for `bwd` and the
/// running-stat update.
pub(super) struct BatchNormTrainOp {
    pub(super) relu: bool,
    pub(super) stats: Arc<Mutex<Option<Stats>>>,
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
pub(super) struct BatchNormAddOp(pub(super) BatchNormTrainOp);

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
pub(super) struct ChannelAffineOp {
    pub(super) relu: bool,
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
