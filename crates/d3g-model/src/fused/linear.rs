//! Fused `x·Wᵀ + b (+ residual)` (optionally ReLU) as one gemm, with its backward.

use candle_core::{
    bail, CpuStorage, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor, WithDType,
};
use rayon::prelude::*;

use super::{gemm_rm, slice_of, with_slices, ROW_CHUNK};
use crate::kernels::by_dtype;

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
    if x.elem_count() == 0 || n == 0 || k == 0 || !super::runs_fused(x) {
        return linear_plain(x, w, b, residual, relu);
    }
    let m = x.elem_count() / k.max(1);
    let x2 = x.contiguous()?.reshape((m, k))?;
    let (wb, bias) = match b {
        Some(b) => (Tensor::cat(&[w, &b.unsqueeze(1)?], 1)?, true),
        None => (w.contiguous()?, false),
    };
    let op = LinearOp { k, bias, relu };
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
    // A permuted `x` (the edge stream's) has batch strides that neither candle's CPU
    // matmul nor cuBLAS takes.
    let mut y = x.contiguous()?.broadcast_matmul(&w.t()?)?;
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

/// Packed parameters `[W | b]` of shape `(N, ldw)`.
#[derive(Debug, Clone, Copy)]
struct LinearOp {
    k: usize,
    bias: bool,
    relu: bool,
}

impl LinearOp {
    fn ldw(&self) -> usize {
        self.k + usize::from(self.bias)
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
        y
    }

    fn cpu_fwd_any(
        &self,
        (s1, l1): (&CpuStorage, &Layout),
        (s2, l2): (&CpuStorage, &Layout),
        res: Option<(&CpuStorage, &Layout)>,
    ) -> Result<(CpuStorage, Shape)> {
        let (m, _) = l1.shape().dims2()?;
        let (n, _) = l2.shape().dims2()?;
        let out = by_dtype!(s1, "linear", |T| {
            let r = res.map(|(s, l)| slice_of::<T>(s, l)).transpose()?;
            T::to_cpu_storage_owned(self.fwd(slice_of(s1, l1)?, slice_of(s2, l2)?, r))
        });
        Ok((out, Shape::from((m, n))))
    }

    /// Gradients of x and of the packed `[W | b]`.
    fn bwd_any(
        &self,
        x: &Tensor,
        wb: &Tensor,
        y: &Tensor,
        g: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let g = g.contiguous()?;
        by_dtype!(dtype x.dtype(), "linear", |T| self.bwd_t::<T>(x, wb, y, &g))
    }

    fn bwd_t<T: WithDType>(
        &self,
        x: &Tensor,
        wb: &Tensor,
        y: &Tensor,
        g: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (k, ldw) = (self.k, self.ldw());
        let (m, n) = g.dims2()?;
        let (want_x, want_w) = (x.track_op(), wb.track_op());
        let (dx, dwb) = with_slices::<T, _>(&[x, wb, y, g], |s| {
            let (xs, wbs, ys, gs) = (s[0], s[1], s[2], s[3]);
            let masked: Vec<T>;
            let gz: &[T] = if self.relu {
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
                dwb
            });
            Ok((dx, dwb))
        })?;
        let dev = x.device();
        let dx = dx.map(|v| Tensor::from_vec(v, (m, k), dev)).transpose()?;
        let dwb = dwb
            .map(|v| Tensor::from_vec(v, (n, ldw), dev))
            .transpose()?;
        Ok((dx, dwb))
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
        self.bwd_any(x, wb, y, g)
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
        let (dx, dwb) = self.bwd_any(x, wb, y, g)?;
        Ok((dx, dwb, r.track_op().then(|| g.clone())))
    }
}
