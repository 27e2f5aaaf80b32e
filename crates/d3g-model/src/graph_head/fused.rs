//! Fused CPU kernels for the dense graph transformer, with hand-written backward passes.
//!
//! The edge stream of a D3G layer works on `B·N·N` rows of `F` features (80 000 × 256 for
//! B = 8, N = 100), so every elementwise pass and every extra saved tensor counts. Three
//! custom ops cover the hot parts:
//!
//! - [`linear`]: `y = x·Wᵀ + b (+ residual)`, optionally followed by ReLU, as one `gemm`
//!   writing into a destination pre-filled with the bias (and residual). Its backward skips
//!   the input gradient when the input does not need one.
//! - [`pairwise_score`]: `out[b,i,j,c] = s · q[b,i,c] · k[b,j,c] · p[b,i,j,c]`, the unsummed
//!   attention score, computed by indexing `q` and `k` directly (no repeated copies).
//! - [`layer_norm`]: the last-dimension layer norm; the backward recomputes the row
//!   statistics from the saved input instead of storing them.
//!
//! On other devices each function falls back to plain candle ops (same maths, autograd
//! derived), so the model still runs with the `cuda` feature.

use candle_core::{
    bail, CpuStorage, CustomOp2, CustomOp3, DType, Layout, Result, Shape, Storage, Tensor,
    WithDType, D,
};
use candle_core::backend::BackendStorage as _;
use gemm::Parallelism;
use rayon::prelude::*;

/// Rows handed to one rayon task in the row-parallel kernels.
const ROW_CHUNK: usize = 256;

fn parallelism() -> Parallelism {
    match candle_core::utils::get_num_threads() {
        0 | 1 => Parallelism::None,
        n => Parallelism::Rayon(n),
    }
}

/// Runs `f` on the contiguous CPU slices of `ts` (all of dtype `T`).
fn with_slices<T: WithDType, R>(ts: &[&Tensor], f: impl FnOnce(&[&[T]]) -> Result<R>) -> Result<R> {
    let guards: Vec<_> = ts.iter().map(|t| t.storage_and_layout()).collect();
    let mut slices = Vec::with_capacity(ts.len());
    for (storage, layout) in guards.iter() {
        let Storage::Cpu(cpu) = &**storage else {
            bail!("fused graph kernels run on the CPU only")
        };
        let Some((start, end)) = layout.contiguous_offsets() else {
            bail!("fused graph kernels need contiguous tensors")
        };
        slices.push(&cpu.as_slice::<T>()?[start..end]);
    }
    f(&slices)
}

fn slice_of<'a, T: WithDType>(s: &'a CpuStorage, l: &Layout) -> Result<&'a [T]> {
    let Some((start, end)) = l.contiguous_offsets() else {
        bail!("fused graph kernels need contiguous tensors")
    };
    Ok(&s.as_slice::<T>()?[start..end])
}

/// Row-major `dst (m×n) (+)= lhs (m×k) · rhs (k×n)`; each operand is given with its row and
/// column strides, so transposed views need no copy.
fn gemm_rm<T: WithDType>(
    (m, n, k): (usize, usize, usize),
    dst: &mut [T],
    dst_rs: usize,
    read_dst: bool,
    (lhs, lhs_rs, lhs_cs): (&[T], usize, usize),
    (rhs, rhs_rs, rhs_cs): (&[T], usize, usize),
) {
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        if !read_dst {
            for r in 0..m {
                dst[r * dst_rs..r * dst_rs + n].fill(T::zero());
            }
        }
        return;
    }
    // SAFETY: every slice covers the strided extent gemm reads or writes: callers pass
    // row-major (or transposed row-major) views whose last element is in bounds.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            dst_rs as isize,
            read_dst,
            lhs.as_ptr(),
            lhs_cs as isize,
            lhs_rs as isize,
            rhs.as_ptr(),
            rhs_cs as isize,
            rhs_rs as isize,
            T::one(),
            T::one(),
            false,
            false,
            false,
            parallelism(),
        )
    }
}

// ---------------------------------------------------------------------------------------
// Linear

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

    /// Gradients of x and of the packed `[W | b]`.
    fn bwd_any(&self, x: &Tensor, wb: &Tensor, y: &Tensor, g: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let g = g.contiguous()?;
        match x.dtype() {
            DType::F32 => self.bwd_t::<f32>(x, wb, y, &g),
            DType::F64 => self.bwd_t::<f64>(x, wb, y, &g),
            dt => bail!("linear: unsupported dtype {dt:?}"),
        }
    }

    fn bwd_t<T: WithDType>(&self, x: &Tensor, wb: &Tensor, y: &Tensor, g: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (k, ldw) = (self.k, self.ldw());
        let (m, n) = g.dims2()?;
        let (want_x, want_w) = (x.track_op(), wb.track_op());
        let (dx, dwb) = with_slices::<T, _>(&[x, wb, y, g], |s| {
            let (xs, wbs, ys, gs) = (s[0], s[1], s[2], s[3]);
            let masked;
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
        let dwb = dwb.map(|v| Tensor::from_vec(v, (n, ldw), dev)).transpose()?;
        Ok((dx, dwb))
    }
}

impl CustomOp2 for LinearOp {
    fn name(&self) -> &'static str {
        "graph-linear"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        self.cpu_fwd_any((s1, l1), (s2, l2), None)
    }

    fn bwd(&self, x: &Tensor, wb: &Tensor, y: &Tensor, g: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>)> {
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

// ---------------------------------------------------------------------------------------
// Pairwise score

/// `out[b,i,j,c] = scale · q[b,i,c] · k[b,j,c] · p[b,i,j,c]` for `q, k: (B, N, F)` and
/// `p: (B, N, N, F)`: the reference's `Q_h[:, :, :, None] * K_h[:, :, None] / √z * proj_e`.
pub fn pairwise_score(q: &Tensor, k: &Tensor, p: &Tensor, scale: f64) -> Result<Tensor> {
    let (b, n, f) = q.dims3()?;
    if k.dims() != [b, n, f] || p.dims() != [b, n, n, f] {
        bail!("pairwise_score: q {:?}, k {:?}, p {:?} disagree", q.shape(), k.shape(), p.shape())
    }
    if !q.device().is_cpu() {
        return pairwise_score_plain(q, k, p, scale);
    }
    let op = PairOp { b, n, f, scale };
    q.contiguous()?.apply_op3(&k.contiguous()?, &p.contiguous()?, op)
}

/// The same maths in plain candle broadcasting ops.
pub fn pairwise_score_plain(q: &Tensor, k: &Tensor, p: &Tensor, scale: f64) -> Result<Tensor> {
    let qk = q.unsqueeze(2)?.broadcast_mul(&k.unsqueeze(1)?)?;
    (qk * scale)?.mul(p)
}

#[derive(Debug, Clone, Copy)]
struct PairOp {
    b: usize,
    n: usize,
    f: usize,
    scale: f64,
}

impl PairOp {
    fn fwd<T: WithDType>(&self, q: &[T], k: &[T], p: &[T]) -> Vec<T> {
        let (n, f) = (self.n, self.f);
        let s = T::from_f64(self.scale);
        let mut out = vec![T::zero(); p.len()];
        out.par_chunks_mut(n * f).enumerate().for_each(|(bi, row)| {
            let bb = bi / n;
            let qi = &q[bi * f..(bi + 1) * f];
            let prow = &p[bi * n * f..(bi + 1) * n * f];
            for j in 0..n {
                let kj = &k[(bb * n + j) * f..(bb * n + j + 1) * f];
                let pij = &prow[j * f..(j + 1) * f];
                let o = &mut row[j * f..(j + 1) * f];
                for c in 0..f {
                    o[c] = s * qi[c] * kj[c] * pij[c];
                }
            }
        });
        out
    }

    #[allow(clippy::type_complexity)]
    fn bwd_t<T: WithDType>(
        &self,
        q: &Tensor,
        k: &Tensor,
        p: &Tensor,
        g: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (b, n, f) = (self.b, self.n, self.f);
        let s = T::from_f64(self.scale);
        let (want_q, want_k, want_p) = (q.track_op(), k.track_op(), p.track_op());
        let (dq, dk, dp) = with_slices::<T, _>(&[q, k, p, g], |sl| {
            let (qs, ks, ps, gs) = (sl[0], sl[1], sl[2], sl[3]);
            let mut dq = want_q.then(|| vec![T::zero(); b * n * f]);
            let mut dp = want_p.then(|| vec![T::zero(); b * n * n * f]);
            if want_q || want_p {
                let dq_rows: Vec<Option<&mut [T]>> = match dq.as_mut() {
                    Some(v) => v.chunks_mut(f).map(Some).collect(),
                    None => (0..b * n).map(|_| None).collect(),
                };
                let dp_rows: Vec<Option<&mut [T]>> = match dp.as_mut() {
                    Some(v) => v.chunks_mut(n * f).map(Some).collect(),
                    None => (0..b * n).map(|_| None).collect(),
                };
                dq_rows.into_par_iter().zip(dp_rows).enumerate().for_each(|(bi, (dqi, dprow))| {
                    let bb = bi / n;
                    let qi = &qs[bi * f..(bi + 1) * f];
                    let prow = &ps[bi * n * f..(bi + 1) * n * f];
                    let grow = &gs[bi * n * f..(bi + 1) * n * f];
                    let mut acc = vec![T::zero(); f];
                    let mut dprow = dprow;
                    for j in 0..n {
                        let kj = &ks[(bb * n + j) * f..(bb * n + j + 1) * f];
                        let pij = &prow[j * f..(j + 1) * f];
                        let gij = &grow[j * f..(j + 1) * f];
                        if let Some(dp) = dprow.as_deref_mut() {
                            let dpij = &mut dp[j * f..(j + 1) * f];
                            for c in 0..f {
                                dpij[c] = s * gij[c] * qi[c] * kj[c];
                            }
                        }
                        for c in 0..f {
                            acc[c] += gij[c] * kj[c] * pij[c];
                        }
                    }
                    if let Some(dqi) = dqi {
                        for c in 0..f {
                            dqi[c] = s * acc[c];
                        }
                    }
                });
            }
            let dk = want_k.then(|| {
                let mut dk = vec![T::zero(); b * n * f];
                dk.par_chunks_mut(f).enumerate().for_each(|(bj, dkj)| {
                    let (bb, j) = (bj / n, bj % n);
                    for i in 0..n {
                        let qi = &qs[(bb * n + i) * f..(bb * n + i + 1) * f];
                        let at = ((bb * n + i) * n + j) * f;
                        let (pij, gij) = (&ps[at..at + f], &gs[at..at + f]);
                        for c in 0..f {
                            dkj[c] += gij[c] * qi[c] * pij[c];
                        }
                    }
                    dkj.iter_mut().for_each(|v| *v *= s);
                });
                dk
            });
            Ok((dq, dk, dp))
        })?;
        let dev = q.device();
        let dq = dq.map(|v| Tensor::from_vec(v, (b, n, f), dev)).transpose()?;
        let dk = dk.map(|v| Tensor::from_vec(v, (b, n, f), dev)).transpose()?;
        let dp = dp.map(|v| Tensor::from_vec(v, (b, n, n, f), dev)).transpose()?;
        Ok((dq, dk, dp))
    }
}

impl CustomOp3 for PairOp {
    fn name(&self) -> &'static str {
        "graph-pairwise-score"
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
        let out = match s1.dtype() {
            DType::F32 => CpuStorage::F32(self.fwd::<f32>(slice_of(s1, l1)?, slice_of(s2, l2)?, slice_of(s3, l3)?)),
            DType::F64 => CpuStorage::F64(self.fwd::<f64>(slice_of(s1, l1)?, slice_of(s2, l2)?, slice_of(s3, l3)?)),
            dt => bail!("pairwise_score: unsupported dtype {dt:?}"),
        };
        Ok((out, Shape::from((self.b, self.n, self.n, self.f))))
    }

    fn bwd(
        &self,
        q: &Tensor,
        k: &Tensor,
        p: &Tensor,
        _res: &Tensor,
        g: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let g = g.contiguous()?;
        match q.dtype() {
            DType::F32 => self.bwd_t::<f32>(q, k, p, &g),
            DType::F64 => self.bwd_t::<f64>(q, k, p, &g),
            dt => bail!("pairwise_score: unsupported dtype {dt:?}"),
        }
    }
}

// ---------------------------------------------------------------------------------------
// Layer norm

/// `torch.nn.LayerNorm` over the last dimension (biased variance), fused on the CPU.
pub fn layer_norm(x: &Tensor, w: &Tensor, b: &Tensor, eps: f64) -> Result<Tensor> {
    if !x.device().is_cpu() {
        return crate::ops::layer_norm(x, w, b, eps);
    }
    let f = x.dim(D::Minus1)?;
    if w.dims() != [f] || b.dims() != [f] {
        bail!("layer_norm: weight {:?} / bias {:?} do not match width {f}", w.shape(), b.shape())
    }
    let shape = x.shape().clone();
    let x2 = x.contiguous()?.reshape((x.elem_count() / f.max(1), f))?;
    x2.apply_op3(&w.contiguous()?, &b.contiguous()?, LnOp { eps })?.reshape(shape)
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

impl LnOp {
    fn fwd<T: WithDType>(&self, x: &[T], w: &[T], b: &[T]) -> Vec<T> {
        let f = w.len();
        let mut y = vec![T::zero(); x.len()];
        y.par_chunks_mut(f * ROW_CHUNK)
            .zip(x.par_chunks(f * ROW_CHUNK))
            .for_each(|(yc, xc)| {
                for (yr, xr) in yc.chunks_mut(f).zip(xc.chunks(f)) {
                    let (mean, rstd) = row_stats(xr, self.eps);
                    let (mean, rstd) = (T::from_f64(mean), T::from_f64(rstd));
                    for c in 0..f {
                        yr[c] = (xr[c] - mean) * rstd * w[c] + b[c];
                    }
                }
            });
        y
    }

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
            let (xs, ws, gs) = (s[0], s[1], s[2]);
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
                        let (mean, rstd) = row_stats(xr, self.eps);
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
                    || (vec![T::zero(); if want_wb { f } else { 0 }], vec![T::zero(); if want_wb { f } else { 0 }]),
                    |(mut dw, mut db), (dw2, db2)| {
                        dw.iter_mut().zip(&dw2).for_each(|(a, b)| *a += *b);
                        db.iter_mut().zip(&db2).for_each(|(a, b)| *a += *b);
                        (dw, db)
                    },
                );
            Ok((want_x.then_some(dx), want_wb.then_some(dw), want_wb.then_some(db)))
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
        let out = match s1.dtype() {
            DType::F32 => CpuStorage::F32(self.fwd::<f32>(slice_of(s1, l1)?, slice_of(s2, l2)?, slice_of(s3, l3)?)),
            DType::F64 => CpuStorage::F64(self.fwd::<f64>(slice_of(s1, l1)?, slice_of(s2, l2)?, slice_of(s3, l3)?)),
            dt => bail!("layer_norm: unsupported dtype {dt:?}"),
        };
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
        match x.dtype() {
            DType::F32 => self.bwd_t::<f32>(x, w, b, &g),
            DType::F64 => self.bwd_t::<f64>(x, w, b, &g),
            dt => bail!("layer_norm: unsupported dtype {dt:?}"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    fn max_diff(a: &Tensor, b: &Tensor) -> f64 {
        (a - b).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f64>().unwrap()
    }

    fn randn(shape: &[usize], seed: u64) -> Tensor {
        // Deterministic pseudo-random values without a RNG dependency in the library.
        let n: usize = shape.iter().product();
        let mut s = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        let v: Vec<f64> = (0..n)
            .map(|_| {
                s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                ((s >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0
            })
            .collect();
        Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
    }

    /// Each fused op and its gradients equal the plain-candle formulation (f64).
    #[test]
    fn fused_ops_match_plain_candle_with_gradients() -> Result<()> {
        let x = Var::from_tensor(&randn(&[2, 3, 5], 1))?;
        let w = Var::from_tensor(&randn(&[4, 5], 2))?;
        let b = Var::from_tensor(&randn(&[4], 3))?;
        let r = Var::from_tensor(&randn(&[2, 3, 4], 4))?;
        let m = randn(&[2, 3, 4], 5);
        for (res, relu) in [(None, false), (None, true), (Some(r.as_tensor()), false)] {
            for bias in [None, Some(b.as_tensor())] {
                let fused = linear(&x, &w, bias, res, relu)?;
                let plain = linear_plain(&x, &w, bias, res, relu)?;
                assert!(max_diff(&fused, &plain) < 1e-12);
                let gf = (fused * &m)?.sum_all()?.backward()?;
                let gp = (plain * &m)?.sum_all()?.backward()?;
                for v in [x.as_tensor(), w.as_tensor(), b.as_tensor(), r.as_tensor()] {
                    match (gf.get(v), gp.get(v)) {
                        (Some(a), Some(c)) => assert!(max_diff(a, c) < 1e-12),
                        (None, None) => {}
                        (a, c) => panic!("gradient presence differs: {} vs {}", a.is_some(), c.is_some()),
                    }
                }
            }
        }
        let q = Var::from_tensor(&randn(&[2, 3, 4], 6))?;
        let k = Var::from_tensor(&randn(&[2, 3, 4], 7))?;
        let p = Var::from_tensor(&randn(&[2, 3, 3, 4], 8))?;
        let mp = randn(&[2, 3, 3, 4], 9);
        let fused = pairwise_score(&q, &k, &p, 0.5)?;
        let plain = pairwise_score_plain(&q, &k, &p, 0.5)?;
        assert!(max_diff(&fused, &plain) < 1e-12);
        let gf = (fused * &mp)?.sum_all()?.backward()?;
        let gp = (plain * &mp)?.sum_all()?.backward()?;
        for v in [&q, &k, &p] {
            assert!(max_diff(gf.get(v).unwrap(), gp.get(v).unwrap()) < 1e-12);
        }
        let lw = Var::from_tensor(&randn(&[5], 10))?;
        let lb = Var::from_tensor(&randn(&[5], 11))?;
        let ml = randn(&[2, 3, 5], 12);
        let fused = layer_norm(&x, &lw, &lb, 1e-5)?;
        let plain = crate::ops::layer_norm(&x, &lw, &lb, 1e-5)?;
        assert!(max_diff(&fused, &plain) < 1e-12);
        let gf = (fused * &ml)?.sum_all()?.backward()?;
        let gp = (plain * &ml)?.sum_all()?.backward()?;
        for v in [&x, &lw, &lb] {
            assert!(max_diff(gf.get(v).unwrap(), gp.get(v).unwrap()) < 1e-11);
        }
        Ok(())
    }

    /// Inputs that need no gradient get none (the expensive input gradient is skipped).
    #[test]
    fn untracked_inputs_get_no_gradient() -> Result<()> {
        let x = randn(&[6, 5], 1);
        let w = Var::from_tensor(&randn(&[4, 5], 2))?;
        let y = linear(&x, &w, None, None, false)?;
        let g = y.sum_all()?.backward()?;
        assert!(g.get(&x).is_none());
        assert!(g.get(&w).is_some());
        Ok(())
    }
}
