//! Fused last-dimension layer norm whose backward recomputes the row statistics.

use candle_core::{bail, CpuStorage, CustomOp3, Layout, Result, Shape, Tensor, WithDType, D};
use rayon::prelude::*;

use super::{rows, slice_of, with_slices, ROW_CHUNK};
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

/// Row-wise layer norm of `x` (rows of `w.len()` values).
fn ln_rows_fwd<T: WithDType>(x: &[T], w: &[T], b: &[T], eps: f64) -> Vec<T> {
    let f = w.len();
    let mut y = vec![T::zero(); x.len()];
    y.par_chunks_mut(f * ROW_CHUNK)
        .zip(x.par_chunks(f * ROW_CHUNK))
        .for_each(|(yc, xc)| fwd_chunk(xc, w, b, eps, yc));
    y
}

crate::kernels::multiversion!(
    /// Layer norm of the rows of `x` into `y`.
    fn fwd_chunk = fwd_chunk_body, (x: &[T], w: &[T], b: &[T], eps: f64, y: &mut [T]) -> ());

#[inline(always)]
fn fwd_chunk_body<T: WithDType>(x: &[T], w: &[T], b: &[T], eps: f64, y: &mut [T]) {
    let f = w.len();
    for (xr, yr) in x.chunks_exact(f).zip(y.chunks_exact_mut(f)) {
        rows::ln_row(xr, w, b, eps, yr);
    }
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
    let zeros = || (vec![T::zero(); f], vec![T::zero(); f]);
    let (dw, db) = dx_chunks
        .into_par_iter()
        .zip(xs.par_chunks(chunk).zip(gs.par_chunks(chunk)))
        .map(|(dxc, (xc, gc))| {
            let (mut dw, mut db) = zeros();
            bwd_chunk(xc, ws, gc, eps, dxc, (&mut dw, &mut db));
            (dw, db)
        })
        .reduce(zeros, |(mut dw, mut db), (dw2, db2)| {
            dw.iter_mut().zip(&dw2).for_each(|(a, b)| *a += *b);
            db.iter_mut().zip(&db2).for_each(|(a, b)| *a += *b);
            (dw, db)
        });
    (
        want_x.then_some(dx),
        want_wb.then_some(dw),
        want_wb.then_some(db),
    )
}

crate::kernels::multiversion!(
    /// Layer-norm backward of the rows of `x` with output gradient `g`: the input gradient
    /// into `dx` when given (else into scratch), the weight and bias gradients added to `dwb`.
    fn bwd_chunk = bwd_chunk_body,
    (x: &[T], w: &[T], g: &[T], eps: f64, dx: Option<&mut [T]>, dwb: (&mut [T], &mut [T])) -> ());

#[inline(always)]
fn bwd_chunk_body<T: WithDType>(
    x: &[T],
    w: &[T],
    g: &[T],
    eps: f64,
    mut dx: Option<&mut [T]>,
    (dw, db): (&mut [T], &mut [T]),
) {
    let f = w.len();
    let mut xh = vec![T::zero(); f];
    let mut scratch = vec![T::zero(); if dx.is_some() { 0 } else { f }];
    for (r, (xr, gr)) in x.chunks_exact(f).zip(g.chunks_exact(f)).enumerate() {
        let stats = rows::row_stats(xr, eps);
        let dxr = match dx.as_deref_mut() {
            Some(d) => &mut d[r * f..(r + 1) * f],
            None => &mut scratch[..],
        };
        rows::ln_row_bwd(xr, stats, w, gr, &mut xh, dxr, dw, db);
    }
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
