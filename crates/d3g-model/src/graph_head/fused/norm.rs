//! Fused last-dimension layer norm whose backward recomputes the row statistics.

use candle_core::{bail, CpuStorage, CustomOp3, Layout, Result, Shape, Tensor, WithDType, D};
use rayon::prelude::*;

use super::{slice_of, with_slices, ROW_CHUNK};
use crate::kernels::by_dtype;

/// `torch.nn.LayerNorm` over the last dimension (biased variance), fused on the CPU.
pub fn layer_norm(x: &Tensor, w: &Tensor, b: &Tensor, eps: f64) -> Result<Tensor> {
    if x.elem_count() == 0 || !super::runs_fused(x) {
        return crate::ops::layer_norm(x, w, b, eps);
    }
    let f = x.dim(D::Minus1)?;
    if w.dims() != [f] || b.dims() != [f] {
        bail!(
            "layer_norm: weight {:?} / bias {:?} do not match width {f}",
            w.shape(),
            b.shape()
        )
    }
    let shape = x.shape().clone();
    let x2 = x.contiguous()?.reshape((x.elem_count() / f.max(1), f))?;
    x2.apply_op3(&w.contiguous()?, &b.contiguous()?, LnOp { eps })?
        .reshape(shape)
}

#[derive(Debug, Clone, Copy)]
struct LnOp {
    eps: f64,
}

/// Mean and reciprocal standard deviation of one row, accumulated in f64.
fn row_stats<T: WithDType>(row: &[T], eps: f64) -> (f64, f64) {
    let f = row.len() as f64;
    let mean = row.iter().map(|v| v.to_f64()).sum::<f64>() / f;
    let var = row.iter().map(|v| (v.to_f64() - mean).powi(2)).sum::<f64>() / f;
    (mean, 1.0 / (var + eps).sqrt())
}

/// Row-wise layer norm of `x` (rows of `w.len()` values).
fn ln_rows_fwd<T: WithDType>(x: &[T], w: &[T], b: &[T], eps: f64) -> Vec<T> {
    let f = w.len();
    let mut y = vec![T::zero(); x.len()];
    y.par_chunks_mut(f * ROW_CHUNK)
        .zip(x.par_chunks(f * ROW_CHUNK))
        .for_each(|(yc, xc)| {
            for (yr, xr) in yc.chunks_mut(f).zip(xc.chunks(f)) {
                let (mean, rstd) = row_stats(xr, eps);
                let (mean, rstd) = (T::from_f64(mean), T::from_f64(rstd));
                for c in 0..f {
                    yr[c] = (xr[c] - mean) * rstd * w[c] + b[c];
                }
            }
        });
    y
}

/// Row-wise layer-norm backward: `(dx, dw, db)` from the saved input `x` and the output
/// gradient `g`, each only when asked for.
#[allow(clippy::type_complexity)]
fn ln_rows_bwd<T: WithDType>(
    xs: &[T],
    ws: &[T],
    gs: &[T],
    eps: f64,
    want_x: bool,
    want_wb: bool,
) -> (Option<Vec<T>>, Option<Vec<T>>, Option<Vec<T>>) {
    let f = ws.len();
    let m = xs.len() / f.max(1);
    let mut dx = vec![T::zero(); if want_x { m * f } else { 0 }];
    let chunk = f * ROW_CHUNK;
    let dx_chunks: Vec<Option<&mut [T]>> = if want_x {
        dx.chunks_mut(chunk).map(Some).collect()
    } else {
        (0..m.div_ceil(ROW_CHUNK)).map(|_| None).collect()
    };
    let (dw, db) = dx_chunks
        .into_par_iter()
        .zip(xs.par_chunks(chunk).zip(gs.par_chunks(chunk)))
        .map(|(dxc, (xc, gc))| {
            let mut dw = vec![T::zero(); if want_wb { f } else { 0 }];
            let mut db = dw.clone();
            let mut xhat = vec![T::zero(); f];
            let mut dxc = dxc;
            for (r, (xr, gr)) in xc.chunks(f).zip(gc.chunks(f)).enumerate() {
                let (mean, rstd) = row_stats(xr, eps);
                let (mean_t, rstd_t) = (T::from_f64(mean), T::from_f64(rstd));
                let (mut a, mut bsum) = (0f64, 0f64);
                for c in 0..f {
                    xhat[c] = (xr[c] - mean_t) * rstd_t;
                    let gw = (gr[c] * ws[c]).to_f64();
                    a += gw;
                    bsum += gw * xhat[c].to_f64();
                }
                let (a, bsum) = (T::from_f64(a / f as f64), T::from_f64(bsum / f as f64));
                if let Some(d) = dxc.as_deref_mut() {
                    let dr = &mut d[r * f..(r + 1) * f];
                    for c in 0..f {
                        dr[c] = rstd_t * (gr[c] * ws[c] - a - xhat[c] * bsum);
                    }
                }
                if want_wb {
                    for c in 0..f {
                        dw[c] += gr[c] * xhat[c];
                        db[c] += gr[c];
                    }
                }
            }
            (dw, db)
        })
        .reduce(
            || {
                (
                    vec![T::zero(); if want_wb { f } else { 0 }],
                    vec![T::zero(); if want_wb { f } else { 0 }],
                )
            },
            |(mut dw, mut db), (dw2, db2)| {
                dw.iter_mut().zip(&dw2).for_each(|(a, b)| *a += *b);
                db.iter_mut().zip(&db2).for_each(|(a, b)| *a += *b);
                (dw, db)
            },
        );
    (
        want_x.then_some(dx),
        want_wb.then_some(dw),
        want_wb.then_some(db),
    )
}

impl LnOp {
    #[allow(clippy::type_complexity)]
    fn bwd_t<T: WithDType>(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        g: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (m, f) = x.dims2()?;
        let want_x = x.track_op();
        let want_wb = w.track_op() || b.track_op();
        let (dx, dw, db) = with_slices::<T, _>(&[x, w, g], |s| {
            Ok(ln_rows_bwd(s[0], s[1], s[2], self.eps, want_x, want_wb))
        })?;
        let dev = x.device();
        let dx = dx.map(|v| Tensor::from_vec(v, (m, f), dev)).transpose()?;
        let dw = dw.map(|v| Tensor::from_vec(v, f, dev)).transpose()?;
        let db = db.map(|v| Tensor::from_vec(v, f, dev)).transpose()?;
        Ok((dx, dw, db))
    }
}

impl CustomOp3 for LnOp {
    fn name(&self) -> &'static str {
        "graph-layer-norm"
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
        let out = by_dtype!(s1, "layer_norm", |T| {
            T::to_cpu_storage_owned(ln_rows_fwd::<T>(
                slice_of(s1, l1)?,
                slice_of(s2, l2)?,
                slice_of(s3, l3)?,
                self.eps,
            ))
        });
        Ok((out, l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        _res: &Tensor,
        g: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let g = g.contiguous()?;
        by_dtype!(dtype x.dtype(), "layer_norm", |T| self.bwd_t::<T>(x, w, b, &g))
    }
}
