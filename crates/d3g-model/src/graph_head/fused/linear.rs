//! Fused `x·Wᵀ + b (+ residual)` as one gemm, optionally followed by ReLU or by a layer
//! norm, with its backward. With the norm fused, the pre-norm sum is kept inside the op
//! (not as an autograd node), which saves one big tensor and its gradient accumulation.

use candle_core::backend::BackendStorage as _;
use candle_core::{
    bail, CpuStorage, CustomOp2, CustomOp3, DType, Layout, Result, Shape, Tensor, WithDType,
};
use rayon::prelude::*;
use std::sync::{Arc, Mutex};

use super::norm::{ln_rows_bwd, ln_rows_fwd};
use super::{gemm_rm, slice_of, with_slices, ROW_CHUNK};

/// `y = x·Wᵀ (+ b) (+ residual)`, then ReLU if asked; `x` is `(..., K)`, `w` is `(N, K)`.
///
/// `relu` and `residual` are exclusive (the graph layer never needs both).
pub fn linear(
    x: &Tensor,
    w: &Tensor,
    b: Option<&Tensor>,
    residual: Option<&Tensor>,
    relu: bool,
) -> Result<Tensor> {
    let (n, k) = w.dims2()?;
    let mut out_dims = x.dims().to_vec();
    if out_dims.last() != Some(&k) {
        bail!("linear: input {:?} does not end in {k}", x.shape())
    }
    *out_dims.last_mut().expect("rank >= 1") = n;
    if relu && residual.is_some() {
        bail!("linear: relu and residual cannot be fused together")
    }
    if !x.device().is_cpu() {
        return linear_plain(x, w, b, residual, relu);
    }
    let m = x.elem_count() / k.max(1);
    let x2 = x.contiguous()?.reshape((m, k))?;
    let (wb, bias) = match b {
        Some(b) => (Tensor::cat(&[w, &b.unsqueeze(1)?], 1)?, true),
        None => (w.contiguous()?, false),
    };
    let op = LinearOp {
        k,
        bias,
        relu,
        norm: None,
        saved: Arc::default(),
    };
    let y = match residual {
        Some(r) => {
            let r2 = r.contiguous()?.reshape((m, n))?;
            x2.apply_op3(&wb, &r2, op)?
        }
        None => x2.apply_op2(&wb, op)?,
    };
    y.reshape(out_dims)
}

/// The same maths in plain candle ops (reference for tests, fallback off the CPU).
pub fn linear_plain(
    x: &Tensor,
    w: &Tensor,
    b: Option<&Tensor>,
    residual: Option<&Tensor>,
    relu: bool,
) -> Result<Tensor> {
    let mut y = x.broadcast_matmul(&w.t()?)?;
    if let Some(b) = b {
        y = y.broadcast_add(b)?;
    }
    if let Some(r) = residual {
        y = (y + r)?;
    }
    if relu {
        y = y.relu()?;
    }
    Ok(y)
}

/// `LayerNorm(residual + x·Wᵀ + b)` with LayerNorm parameters `ln_w`, `ln_b` (eps `eps`),
/// as one op; the norm-free case is [`linear`] with a residual.
#[allow(clippy::too_many_arguments)]
pub fn linear_residual_norm(
    x: &Tensor,
    w: &Tensor,
    b: &Tensor,
    residual: &Tensor,
    ln_w: &Tensor,
    ln_b: &Tensor,
    eps: f64,
) -> Result<Tensor> {
    let (n, k) = w.dims2()?;
    if x.dim(candle_core::D::Minus1)? != k || residual.dims().last() != Some(&n) {
        bail!(
            "linear_residual_norm: x {:?}, w {:?}, residual {:?} disagree",
            x.shape(),
            w.shape(),
            residual.shape()
        )
    }
    if !x.device().is_cpu() {
        let y = linear_plain(x, w, Some(b), Some(residual), false)?;
        return crate::ops::layer_norm(&y, ln_w, ln_b, eps);
    }
    let m = x.elem_count() / k.max(1);
    let x2 = x.contiguous()?.reshape((m, k))?;
    let cols = [
        w.clone(),
        b.unsqueeze(1)?,
        ln_w.unsqueeze(1)?,
        ln_b.unsqueeze(1)?,
    ];
    let packed = Tensor::cat(&cols, 1)?;
    let op = LinearOp {
        k,
        bias: true,
        relu: false,
        norm: Some(eps),
        saved: Arc::default(),
    };
    let r2 = residual.contiguous()?.reshape((m, n))?;
    x2.apply_op3(&packed, &r2, op)?.reshape(residual.shape())
}

/// Packed parameters `[W | b (| ln_w | ln_b)]` of shape `(N, ldw)`; the pre-norm sum is kept
/// in `saved` between forward and backward when `norm` is set.
#[derive(Debug, Clone)]
struct LinearOp {
    k: usize,
    bias: bool,
    relu: bool,
    norm: Option<f64>,
    saved: Arc<Mutex<Option<CpuStorage>>>,
}

impl LinearOp {
    fn ldw(&self) -> usize {
        self.k + usize::from(self.bias) + 2 * usize::from(self.norm.is_some())
    }

    fn fwd<T: WithDType>(&self, x: &[T], wb: &[T], res: Option<&[T]>) -> Vec<T> {
        let (k, ldw) = (self.k, self.ldw());
        let n = wb.len() / ldw;
        let m = x.len() / k.max(1);
        let mut y = match res {
            Some(r) => r.to_vec(),
            None => vec![T::zero(); m * n],
        };
        if self.bias {
            let bias: Vec<T> = (0..n).map(|o| wb[o * ldw + k]).collect();
            y.par_chunks_mut(n * ROW_CHUNK).for_each(|rows| {
                for row in rows.chunks_mut(n) {
                    row.iter_mut().zip(&bias).for_each(|(v, b)| *v += *b);
                }
            });
        }
        let read_dst = res.is_some() || self.bias;
        gemm_rm((m, n, k), &mut y, n, read_dst, (x, k, 1), (wb, 1, ldw));
        if self.relu {
            y.par_chunks_mut(n * ROW_CHUNK).for_each(|c| {
                c.iter_mut().for_each(|v| {
                    if *v < T::zero() {
                        *v = T::zero()
                    }
                })
            });
        }
        if let Some(eps) = self.norm {
            let (lw, lb) = self.norm_params(wb);
            let out = ln_rows_fwd(&y, &lw, &lb, eps);
            if let Ok(mut saved) = self.saved.lock() {
                *saved = Some(T::to_cpu_storage_owned(y));
            }
            return out;
        }
        y
    }

    /// LayerNorm weight and bias, the last two packed columns.
    fn norm_params<T: WithDType>(&self, wb: &[T]) -> (Vec<T>, Vec<T>) {
        let ldw = self.ldw();
        let n = wb.len() / ldw;
        let lw = (0..n).map(|o| wb[o * ldw + self.k + 1]).collect();
        let lb = (0..n).map(|o| wb[o * ldw + self.k + 2]).collect();
        (lw, lb)
    }

    fn cpu_fwd_any(
        &self,
        (s1, l1): (&CpuStorage, &Layout),
        (s2, l2): (&CpuStorage, &Layout),
        res: Option<(&CpuStorage, &Layout)>,
    ) -> Result<(CpuStorage, Shape)> {
        let (m, _) = l1.shape().dims2()?;
        let (n, _) = l2.shape().dims2()?;
        let out = match s1.dtype() {
            DType::F32 => {
                let r = res.map(|(s, l)| slice_of::<f32>(s, l)).transpose()?;
                CpuStorage::F32(self.fwd(slice_of(s1, l1)?, slice_of(s2, l2)?, r))
            }
            DType::F64 => {
                let r = res.map(|(s, l)| slice_of::<f64>(s, l)).transpose()?;
                CpuStorage::F64(self.fwd(slice_of(s1, l1)?, slice_of(s2, l2)?, r))
            }
            dt => bail!("linear: unsupported dtype {dt:?}"),
        };
        Ok((out, Shape::from((m, n))))
    }

    /// Gradients of x, of the packed parameters and of the residual (the gradient of the
    /// pre-norm sum).
    #[allow(clippy::type_complexity)]
    fn bwd_any(
        &self,
        x: &Tensor,
        wb: &Tensor,
        y: &Tensor,
        g: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Tensor)> {
        let g = g.contiguous()?;
        match x.dtype() {
            DType::F32 => self.bwd_t::<f32>(x, wb, y, &g),
            DType::F64 => self.bwd_t::<f64>(x, wb, y, &g),
            dt => bail!("linear: unsupported dtype {dt:?}"),
        }
    }

    #[allow(clippy::type_complexity)]
    fn bwd_t<T: WithDType>(
        &self,
        x: &Tensor,
        wb: &Tensor,
        y: &Tensor,
        g: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Tensor)> {
        let (k, ldw) = (self.k, self.ldw());
        let (m, n) = g.dims2()?;
        let (want_x, want_w) = (x.track_op(), wb.track_op());
        let saved = self
            .saved
            .lock()
            .map_err(|_| candle_core::Error::Msg("linear: poisoned saved sum".into()))?;
        let (dx, dwb, g_sum) = with_slices::<T, _>(&[x, wb, y, g], |s| {
            let (xs, wbs, ys, gs) = (s[0], s[1], s[2], s[3]);
            let mut masked: Vec<T> = Vec::new();
            let mut norm_grads = None;
            let gz: &[T] = if let Some(eps) = self.norm {
                let Some(pre) = saved.as_ref() else {
                    bail!("linear: backward without a saved forward sum")
                };
                let (lw, _) = self.norm_params(wbs);
                let (d_sum, dlw, dlb) =
                    ln_rows_bwd(pre.as_slice::<T>()?, &lw, gs, eps, true, want_w);
                norm_grads = dlw.zip(dlb);
                masked = d_sum.unwrap_or_default();
                &masked
            } else if self.relu {
                let mut v = gs.to_vec();
                v.par_chunks_mut(n * ROW_CHUNK)
                    .zip(ys.par_chunks(n * ROW_CHUNK))
                    .for_each(|(gc, yc)| {
                        gc.iter_mut().zip(yc).for_each(|(g, y)| {
                            if *y <= T::zero() {
                                *g = T::zero()
                            }
                        })
                    });
                masked = v;
                &masked
            } else {
                gs
            };
            let dx = want_x.then(|| {
                let mut dx = vec![T::zero(); m * k];
                gemm_rm((m, k, n), &mut dx, k, false, (gz, n, 1), (wbs, ldw, 1));
                dx
            });
            let dwb = want_w.then(|| {
                let mut dwb = vec![T::zero(); n * ldw];
                gemm_rm((n, k, m), &mut dwb, ldw, false, (gz, 1, n), (xs, k, 1));
                if self.bias {
                    let db = gz
                        .par_chunks(n * ROW_CHUNK)
                        .map(|c| {
                            let mut acc = vec![T::zero(); n];
                            for row in c.chunks(n) {
                                acc.iter_mut().zip(row).for_each(|(a, v)| *a += *v);
                            }
                            acc
                        })
                        .reduce(
                            || vec![T::zero(); n],
                            |mut a, b| {
                                a.iter_mut().zip(&b).for_each(|(a, b)| *a += *b);
                                a
                            },
                        );
                    for (o, v) in db.into_iter().enumerate() {
                        dwb[o * ldw + k] = v;
                    }
                }
                if let Some((dlw, dlb)) = &norm_grads {
                    for o in 0..n {
                        dwb[o * ldw + k + 1] = dlw[o];
                        dwb[o * ldw + k + 2] = dlb[o];
                    }
                }
                dwb
            });
            let g_sum = self.norm.is_some().then_some(masked);
            Ok((dx, dwb, g_sum))
        })?;
        let dev = x.device();
        let dx = dx.map(|v| Tensor::from_vec(v, (m, k), dev)).transpose()?;
        let dwb = dwb
            .map(|v| Tensor::from_vec(v, (n, ldw), dev))
            .transpose()?;
        let g_sum = match g_sum {
            Some(v) => Tensor::from_vec(v, (m, n), dev)?,
            None => g.clone(),
        };
        Ok((dx, dwb, g_sum))
    }
}

impl CustomOp2 for LinearOp {
    fn name(&self) -> &'static str {
        "graph-linear"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        self.cpu_fwd_any((s1, l1), (s2, l2), None)
    }

    fn bwd(
        &self,
        x: &Tensor,
        wb: &Tensor,
        y: &Tensor,
        g: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (dx, dwb, _) = self.bwd_any(x, wb, y, g)?;
        Ok((dx, dwb))
    }
}

impl CustomOp3 for LinearOp {
    fn name(&self) -> &'static str {
        "graph-linear-residual"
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
        self.cpu_fwd_any((s1, l1), (s2, l2), Some((s3, l3)))
    }

    fn bwd(
        &self,
        x: &Tensor,
        wb: &Tensor,
        r: &Tensor,
        y: &Tensor,
        g: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (dx, dwb, g_sum) = self.bwd_any(x, wb, y, g)?;
        Ok((dx, dwb, r.track_op().then_some(g_sum)))
    }
}
