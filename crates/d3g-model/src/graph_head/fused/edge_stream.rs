//! The whole edge stream of one graph-transformer layer as one op, forward and backward.
//!
//! For every edge row `r = (b, i, j)` of `e` (`B·N·N` rows of `F`):
//!
//! ```text
//! p  = e·W_Eᵀ                          s  = scale · q_i ⊙ k_j ⊙ p   (the unsummed score)
//! u  = e + s·W_Oeᵀ + b_Oe              e1 = norm1_e(u)
//! f  = relu(e1·W_1ᵀ + b_1)             v  = e1 + f·W_2ᵀ + b_2        e2 = norm2_e(v)
//! ```
//!
//! and the per-head sums of `s`, which the node stream turns into attention. Rows are
//! processed in chunks of [`CHUNK`] by one worker per thread, so a chunk's intermediates
//! stay in the core's cache and each gemm runs single-threaded on its own rows; only what
//! the backward pass needs (`p, s, u, f, v`) is written out. Nothing of this passes through
//! candle's gradient store, which would zero-fill and add every one of these 80 000 × 256
//! tensors once more (the layer's `B = 8, N = 100` case).
//!
//! candle ops have one output; this op has two (`e2` and the head sums). Its output is the
//! small head-sum tensor, and `e2` is handed out by [`TakeEdges`], a unary op on that
//! output which moves the stored `e2` out in its forward and, in its backward, leaves the
//! gradient of `e2` where the edge op's backward picks it up. Being a consumer of the head
//! sums, `TakeEdges`'s backward always runs before the edge op's (reverse topological
//! order); if `e2` does not reach the loss, its gradient is zero.

use std::mem::MaybeUninit;
use std::ops::Range;
use std::sync::{Arc, Mutex, MutexGuard};

use candle_core::{
    bail, CpuStorage, CustomOp1, CustomOp3, Layout, Result, Shape, Tensor, WithDType,
};
use gemm::Parallelism;
use rayon::prelude::*;

use super::{slice_of, with_slices};
use crate::kernels::by_dtype;

/// Edge rows one worker computes at a time (its buffers stay in L2).
const CHUNK: usize = 512;

/// Saved layer-norm statistics per edge row.
const STATS: usize = 4;

/// The edge stream's parameters (PyTorch `nn.Linear` layout: weight `(out, in)`).
#[derive(Debug, Clone, Copy)]
pub struct EdgeStreamWeights<'a> {
    /// `attention.proj_e.weight` `(F, F)`.
    pub proj_e: &'a Tensor,
    /// `O_e.weight` `(F, F)` and `O_e.bias` `(F)`.
    pub o_e: (&'a Tensor, &'a Tensor),
    /// `norm1_e.weight` and `.bias`, or `None` for identity.
    pub norm1: Option<(&'a Tensor, &'a Tensor)>,
    /// `FFN_e_layer1.weight` `(H, F)` and `.bias` `(H)`.
    pub ffn1: (&'a Tensor, &'a Tensor),
    /// `FFN_e_layer2.weight` `(F, H)` and `.bias` `(F)`.
    pub ffn2: (&'a Tensor, &'a Tensor),
    /// `norm2_e.weight` and `.bias`, or `None` for identity.
    pub norm2: Option<(&'a Tensor, &'a Tensor)>,
}

/// Shapes and constants of one application.
#[derive(Debug, Clone, Copy)]
struct Dims {
    b: usize,
    n: usize,
    f: usize,
    hid: usize,
    heads: usize,
    layer_norm: bool,
    scale: f64,
    eps: f64,
}

impl Dims {
    fn rows(&self) -> usize {
        self.b * self.n * self.n
    }
}

/// Where each parameter sits in the flat parameter vector.
#[derive(Debug, Clone)]
struct ParamLayout {
    w_e: Range<usize>,
    w_o: Range<usize>,
    b_o: Range<usize>,
    g1: Range<usize>,
    be1: Range<usize>,
    w1: Range<usize>,
    b1: Range<usize>,
    w2: Range<usize>,
    b2: Range<usize>,
    g2: Range<usize>,
    be2: Range<usize>,
    len: usize,
}

impl ParamLayout {
    fn new(d: &Dims) -> Self {
        let (f, h) = (d.f, d.hid);
        let ln = if d.layer_norm { f } else { 0 };
        let mut at = 0;
        let mut next = |len: usize| {
            at += len;
            at - len..at
        };
        let w_e = next(f * f);
        let w_o = next(f * f);
        let b_o = next(f);
        let g1 = next(ln);
        let be1 = next(ln);
        let w1 = next(h * f);
        let b1 = next(h);
        let w2 = next(f * h);
        let b2 = next(f);
        let g2 = next(ln);
        let be2 = next(ln);
        Self {
            w_e,
            w_o,
            b_o,
            g1,
            be1,
            w1,
            b1,
            w2,
            b2,
            g2,
            be2,
            len: at,
        }
    }
}

/// Borrowed parameter slices.
struct Params<'a, T> {
    w_e: &'a [T],
    w_o: &'a [T],
    b_o: &'a [T],
    g1: &'a [T],
    be1: &'a [T],
    w1: &'a [T],
    b1: &'a [T],
    w2: &'a [T],
    b2: &'a [T],
    g2: &'a [T],
    be2: &'a [T],
}

impl<'a, T> Params<'a, T> {
    fn new(flat: &'a [T], pl: &ParamLayout) -> Self {
        Self {
            w_e: &flat[pl.w_e.clone()],
            w_o: &flat[pl.w_o.clone()],
            b_o: &flat[pl.b_o.clone()],
            g1: &flat[pl.g1.clone()],
            be1: &flat[pl.be1.clone()],
            w1: &flat[pl.w1.clone()],
            b1: &flat[pl.b1.clone()],
            w2: &flat[pl.w2.clone()],
            b2: &flat[pl.b2.clone()],
            g2: &flat[pl.g2.clone()],
            be2: &flat[pl.be2.clone()],
        }
    }
}

/// Intermediates the backward pass reads (each `rows × width`).
#[derive(Debug)]
struct Saved {
    p: CpuStorage,
    s: CpuStorage,
    u: CpuStorage,
    f: CpuStorage,
    v: CpuStorage,
    /// Per row: mean and `1/√(var + eps)` of `norm1_e`, then of `norm2_e`.
    stats: CpuStorage,
}

/// What the edge op and its [`TakeEdges`] share.
#[derive(Default)]
struct State {
    /// `e2`, from the edge op's forward until `TakeEdges` takes it.
    edges: Option<CpuStorage>,
    /// Present when some input needs a gradient.
    saved: Option<Saved>,
    /// The gradient of `e2`, left by `TakeEdges::bwd`.
    edges_grad: Option<Tensor>,
}

impl std::fmt::Debug for State {
    fn fmt(&self, fm: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        fm.debug_struct("State")
            .field("edges", &self.edges.is_some())
            .field("saved", &self.saved.is_some())
            .field("edges_grad", &self.edges_grad.is_some())
            .finish()
    }
}

type Shared = Arc<Mutex<State>>;

fn lock(state: &Shared) -> Result<MutexGuard<'_, State>> {
    state
        .lock()
        .map_err(|_| candle_core::Error::Msg("edge stream state poisoned".into()))
}

/// Runs the edge stream of one layer: `e: (B, N, N, F)`, `q, k: (B, N, F)` (the layer's
/// `Q` and `K` projections of the nodes) → `(e2 (B, N, N, F), score head sums
/// (B, N, N, S))`. CPU, f32 or f64; callers fall back to plain ops elsewhere.
pub fn edge_stream(
    e: &Tensor,
    q: &Tensor,
    k: &Tensor,
    w: &EdgeStreamWeights,
    num_heads: usize,
    scale: f64,
    eps: f64,
) -> Result<(Tensor, Tensor)> {
    let (b, n, f) = q.dims3()?;
    let (hid, f1) = w.ffn1.0.dims2()?;
    if k.dims() != [b, n, f] || e.dims() != [b, n, n, f] || f1 != f {
        bail!(
            "edge_stream: e {:?}, q {:?}, k {:?}, FFN_e_layer1 {:?} disagree",
            e.shape(),
            q.shape(),
            k.shape(),
            w.ffn1.0.shape()
        )
    }
    if num_heads == 0 || f % num_heads != 0 {
        bail!("edge_stream: {f} features do not split into {num_heads} heads")
    }
    if w.norm1.is_some() != w.norm2.is_some() {
        bail!("edge_stream: both norms or neither")
    }
    let d = Dims {
        b,
        n,
        f,
        hid,
        heads: num_heads,
        layer_norm: w.norm1.is_some(),
        scale,
        eps,
    };
    let mut flat = vec![
        w.proj_e.flatten_all()?,
        w.o_e.0.flatten_all()?,
        w.o_e.1.flatten_all()?,
    ];
    if let Some((g, be)) = w.norm1 {
        flat.extend([g.flatten_all()?, be.flatten_all()?]);
    }
    flat.extend([
        w.ffn1.0.flatten_all()?,
        w.ffn1.1.flatten_all()?,
        w.ffn2.0.flatten_all()?,
        w.ffn2.1.flatten_all()?,
    ]);
    if let Some((g, be)) = w.norm2 {
        flat.extend([g.flatten_all()?, be.flatten_all()?]);
    }
    let params = Tensor::cat(&flat, 0)?;
    let layout = ParamLayout::new(&d);
    if params.elem_count() != layout.len {
        bail!(
            "edge_stream: parameters hold {} values, the shapes need {}",
            params.elem_count(),
            layout.len
        )
    }
    let qk = Tensor::cat(&[q, k], 2)?.contiguous()?;
    let e = e.contiguous()?;
    let save = e.track_op() || qk.track_op() || params.track_op();
    let state = Shared::default();
    let op = EdgeStreamOp {
        d,
        layout,
        save,
        state: state.clone(),
    };
    let sums = e.apply_op3(&qk, &params, op)?;
    let edges = sums.apply_op1(TakeEdges { d, state })?;
    Ok((
        edges.reshape((b, n, n, f))?,
        sums.reshape((b, n, n, num_heads))?,
    ))
}

#[derive(Debug, Clone)]
struct EdgeStreamOp {
    d: Dims,
    layout: ParamLayout,
    save: bool,
    state: Shared,
}

/// `len` uninitialised values, every one to be written before [`assume_init`].
fn uninit<T>(len: usize) -> Vec<MaybeUninit<T>> {
    let mut v = Vec::with_capacity(len);
    // SAFETY: `MaybeUninit` needs no initialisation.
    unsafe { v.set_len(len) };
    v
}

/// # Safety
/// Every element of `v` must have been written.
unsafe fn assume_init<T>(v: Vec<MaybeUninit<T>>) -> Vec<T> {
    let mut v = std::mem::ManuallyDrop::new(v);
    // SAFETY: same allocation, length and capacity; `MaybeUninit<T>` has `T`'s layout; the
    // caller guarantees every element is initialised.
    unsafe { Vec::from_raw_parts(v.as_mut_ptr().cast::<T>(), v.len(), v.capacity()) }
}

#[inline(always)]
fn write<T: Copy>(dst: &mut [MaybeUninit<T>], src: &[T]) {
    dst.iter_mut().zip(src).for_each(|(d, s)| {
        d.write(*s);
    });
}

/// Splits `buf` (rows of `width`) into the row ranges `parts`.
fn split_rows<'a, X>(
    mut buf: &'a mut [X],
    width: usize,
    parts: &[Range<usize>],
) -> Vec<&'a mut [X]> {
    let mut out = Vec::with_capacity(parts.len());
    for r in parts {
        let (head, tail) = std::mem::take(&mut buf).split_at_mut(r.len() * width);
        out.push(head);
        buf = tail;
    }
    out
}

/// One contiguous row range per thread.
fn partition(rows: usize) -> Vec<Range<usize>> {
    let threads = rayon::current_num_threads().max(1);
    let per = rows.div_ceil(threads).max(1);
    (0..threads)
        .map(|t| (t * per).min(rows)..((t + 1) * per).min(rows))
        .filter(|r| !r.is_empty())
        .collect()
}

/// Single-threaded row-major gemm on one worker's rows.
fn gemm<T: WithDType>(
    mnk: (usize, usize, usize),
    dst: &mut [T],
    dst_rs: usize,
    read_dst: bool,
    lhs: (&[T], usize, usize),
    rhs: (&[T], usize, usize),
) {
    crate::kernels::gemm_rm(mnk, (dst, dst_rs), read_dst, lhs, rhs, Parallelism::None);
}

/// Independent partial sums per reduction, so that the compiler can keep them in vector
/// lanes (a single running float sum cannot be reordered, hence not vectorised).
const LANES: usize = 16;

/// `Σ_c a[c] · b[c]`.
#[inline(always)]
fn dot<T: WithDType>(a: &[T], b: &[T]) -> T {
    let mut acc = [T::zero(); LANES];
    let (ac, bc) = (a.chunks_exact(LANES), b.chunks_exact(LANES));
    let tail = ac
        .remainder()
        .iter()
        .zip(bc.remainder())
        .fold(T::zero(), |s, (x, y)| s + *x * *y);
    for (x, y) in ac.zip(bc) {
        for l in 0..LANES {
            acc[l] += x[l] * y[l];
        }
    }
    acc.iter().fold(tail, |s, v| s + *v)
}

/// `Σ_c x[c]`.
#[inline(always)]
fn sum<T: WithDType>(x: &[T]) -> T {
    let mut acc = [T::zero(); LANES];
    let xc = x.chunks_exact(LANES);
    let tail = xc.remainder().iter().fold(T::zero(), |s, v| s + *v);
    for x in xc {
        for l in 0..LANES {
            acc[l] += x[l];
        }
    }
    acc.iter().fold(tail, |s, v| s + *v)
}

/// `Σ_c (x[c] - mean)²`.
#[inline(always)]
fn sq_dev<T: WithDType>(x: &[T], mean: T) -> T {
    let mut acc = [T::zero(); LANES];
    let xc = x.chunks_exact(LANES);
    let tail = xc
        .remainder()
        .iter()
        .fold(T::zero(), |s, v| s + (*v - mean) * (*v - mean));
    for x in xc {
        for l in 0..LANES {
            let d = x[l] - mean;
            acc[l] += d * d;
        }
    }
    acc.iter().fold(tail, |s, v| s + *v)
}

/// Layer norm of one row into `y`; returns the row's mean and `1/√(var + eps)` (biased
/// variance, as `torch.nn.LayerNorm`).
#[inline(always)]
fn ln_row<T: WithDType>(x: &[T], g: &[T], b: &[T], eps: f64, y: &mut [T]) -> (T, T) {
    let inv_n = T::from_f64(1.0 / x.len() as f64);
    let mean = sum(x) * inv_n;
    let var = sq_dev(x, mean) * inv_n;
    let rstd = T::from_f64(1.0 / (var.to_f64() + eps).sqrt());
    ln_apply(x, (mean, rstd), g, b, y);
    (mean, rstd)
}

/// `y = (x - mean) · rstd · g + b`.
#[inline(always)]
fn ln_apply<T: WithDType>(x: &[T], (mean, rstd): (T, T), g: &[T], b: &[T], y: &mut [T]) {
    let (x, g, b, y) = (&x[..y.len()], &g[..y.len()], &b[..y.len()], &mut *y);
    for c in 0..y.len() {
        y[c] = (x[c] - mean) * rstd * g[c] + b[c];
    }
}

/// Layer-norm backward of one row from its saved statistics; accumulates the weight and
/// bias gradients. `xh` is scratch of the row's width.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn ln_row_bwd<T: WithDType>(
    x: &[T],
    (mean, rstd): (T, T),
    g: &[T],
    dy: &[T],
    xh: &mut [T],
    dx: &mut [T],
    dg: &mut [T],
    db: &mut [T],
) {
    let f = dx.len();
    let (x, g, dy, xh, dg, db) = (
        &x[..f],
        &g[..f],
        &dy[..f],
        &mut xh[..f],
        &mut dg[..f],
        &mut db[..f],
    );
    for c in 0..f {
        xh[c] = (x[c] - mean) * rstd;
        dg[c] += dy[c] * xh[c];
        db[c] += dy[c];
        dx[c] = dy[c] * g[c];
    }
    let inv_n = T::from_f64(1.0 / f as f64);
    let a = sum(dx) * inv_n;
    let bs = dot(dx, xh) * inv_n;
    for c in 0..f {
        dx[c] = rstd * (dx[c] - a - xh[c] * bs);
    }
}

/// `dst = residual + bias`, row by row (rows of `bias.len()`).
#[inline(always)]
fn residual_plus_bias<T: WithDType>(dst: &mut [T], residual: &[T], bias: &[T]) {
    let f = bias.len();
    for (d, r) in dst.chunks_exact_mut(f).zip(residual.chunks_exact(f)) {
        for c in 0..f {
            d[c] = r[c] + bias[c];
        }
    }
}

/// `y = norm(x)` row by row — layer norm with `(weight, bias)`, recording each row's mean
/// and `1/std` at `stats[row·STATS + at..]`, or the identity without layer norm.
#[inline(always)]
fn norm_rows<T: WithDType>(
    d: &Dims,
    x: &[T],
    (g, b): (&[T], &[T]),
    y: &mut [T],
    (stats, at): (&mut [T], usize),
) {
    if !d.layer_norm {
        y.copy_from_slice(x);
        return;
    }
    let f = d.f;
    let rows = x.chunks_exact(f).zip(y.chunks_exact_mut(f));
    for ((xr, yr), st) in rows.zip(stats.chunks_exact_mut(STATS)) {
        let (mean, rstd) = ln_row(xr, g, b, d.eps, yr);
        st[at] = mean;
        st[at + 1] = rstd;
    }
}

/// [`ln_row_bwd`] over the rows of `x`, whose statistics sit at `stats[row·STATS + at..]`;
/// `norm` is the weight and the accumulators of its weight and bias gradients.
#[inline(always)]
fn ln_rows_bwd<T: WithDType>(
    x: &[T],
    (stats, at): (&[T], usize),
    (g, (dg, db)): (&[T], (&mut [T], &mut [T])),
    dy: &[T],
    xh: &mut [T],
    dx: &mut [T],
) {
    let f = g.len();
    for (t, st) in stats.chunks_exact(STATS).enumerate() {
        let r = t * f..(t + 1) * f;
        let (mean, rstd) = (st[at], st[at + 1]);
        ln_row_bwd(
            &x[r.clone()],
            (mean, rstd),
            g,
            &dy[r.clone()],
            xh,
            &mut dx[r],
            dg,
            db,
        );
    }
}

#[inline(always)]
fn add_rows<T: WithDType>(acc: &mut [T], rows: &[T]) {
    for row in rows.chunks(acc.len()) {
        acc.iter_mut().zip(row).for_each(|(a, v)| *a += *v);
    }
}

/// The node rows `(b·N + i, b·N + j)` of edge row `r = (b, i, j)`.
#[inline(always)]
fn edge_nodes(d: &Dims, r: usize) -> (usize, usize) {
    let bi = r / d.n;
    (bi, (bi / d.n) * d.n + r % d.n)
}

/// `q_i` and `k_j` of edge row `r` (`qk` holds `[q | k]` rows).
#[inline(always)]
fn q_k<'a, T>(qk: &'a [T], d: &Dims, r: usize) -> (&'a [T], &'a [T]) {
    let ((bi, bj), f) = (edge_nodes(d, r), d.f);
    (
        &qk[bi * 2 * f..bi * 2 * f + f],
        &qk[bj * 2 * f + f..bj * 2 * f + 2 * f],
    )
}

/// One worker's forward outputs (its row range of each).
struct FwdOut<'a, T> {
    rows: Range<usize>,
    e2: &'a mut [MaybeUninit<T>],
    sums: &'a mut [MaybeUninit<T>],
    saved: Option<[&'a mut [MaybeUninit<T>]; 6]>,
}

crate::kernels::multiversion!(fn forward_worker = forward_worker_body,
    (d: &Dims, pr: &Params<T>, e: &[T], qk: &[T], out: FwdOut<T>) -> ());

#[inline(always)]
fn forward_worker_body<T: WithDType>(d: &Dims, pr: &Params<T>, e: &[T], qk: &[T], out: FwdOut<T>) {
    let (f, h, z) = (d.f, d.hid, d.f / d.heads);
    let scale = T::from_f64(d.scale);
    let c = CHUNK.min(out.rows.len());
    let mut p = vec![T::zero(); c * f];
    let mut s = vec![T::zero(); c * f];
    let mut u = vec![T::zero(); c * f];
    let mut e1 = vec![T::zero(); c * f];
    let mut fh = vec![T::zero(); c * h];
    let mut v = vec![T::zero(); c * f];
    let mut e2 = vec![T::zero(); c * f];
    let mut sums = vec![T::zero(); c * d.heads];
    let mut stats = vec![T::zero(); c * STATS];
    let FwdOut {
        rows,
        e2: e2_out,
        sums: sums_out,
        mut saved,
    } = out;
    let mut start = rows.start;
    while start < rows.end {
        let end = (start + CHUNK).min(rows.end);
        let m = end - start;
        let (lo, hi) = (start - rows.start, end - rows.start);
        let ec = &e[start * f..end * f];
        let (p, s, u, e1, fh, v, e2, sums, stats) = (
            &mut p[..m * f],
            &mut s[..m * f],
            &mut u[..m * f],
            &mut e1[..m * f],
            &mut fh[..m * h],
            &mut v[..m * f],
            &mut e2[..m * f],
            &mut sums[..m * d.heads],
            &mut stats[..m * STATS],
        );
        gemm((m, f, f), p, f, false, (ec, f, 1), (pr.w_e, 1, f));
        for t in 0..m {
            let (qi, kj) = q_k(qk, d, start + t);
            let (pt, st) = (&p[t * f..(t + 1) * f], &mut s[t * f..(t + 1) * f]);
            let (qi, kj, pt) = (&qi[..f], &kj[..f], &pt[..f]);
            for c in 0..f {
                st[c] = scale * qi[c] * kj[c] * pt[c];
            }
            for (hd, out) in sums[t * d.heads..(t + 1) * d.heads].iter_mut().enumerate() {
                *out = sum(&st[hd * z..(hd + 1) * z]);
            }
        }
        residual_plus_bias(u, ec, pr.b_o);
        gemm((m, f, f), u, f, true, (s, f, 1), (pr.w_o, 1, f));
        norm_rows(d, u, (pr.g1, pr.be1), e1, (stats, 0));
        fh.chunks_mut(h).for_each(|row| row.copy_from_slice(pr.b1));
        gemm((m, h, f), fh, h, true, (e1, f, 1), (pr.w1, 1, f));
        fh.iter_mut().for_each(|x| {
            if *x < T::zero() {
                *x = T::zero()
            }
        });
        residual_plus_bias(v, e1, pr.b2);
        gemm((m, f, h), v, f, true, (fh, h, 1), (pr.w2, 1, h));
        norm_rows(d, v, (pr.g2, pr.be2), e2, (stats, 2));
        write(&mut e2_out[lo * f..hi * f], e2);
        write(&mut sums_out[lo * d.heads..hi * d.heads], sums);
        if let Some([sp, ss, su, sf, sv, sst]) = saved.as_mut() {
            write(&mut sst[lo * STATS..hi * STATS], stats);
            write(&mut sp[lo * f..hi * f], p);
            write(&mut ss[lo * f..hi * f], s);
            write(&mut su[lo * f..hi * f], u);
            write(&mut sf[lo * h..hi * h], fh);
            write(&mut sv[lo * f..hi * f], v);
        }
        start = end;
    }
}

impl EdgeStreamOp {
    fn fwd<T: WithDType>(&self, e: &[T], qk: &[T], params: &[T]) -> Result<Vec<T>> {
        let d = &self.d;
        let (m, f, h) = (d.rows(), d.f, d.hid);
        let parts = partition(m);
        let mut e2 = uninit::<T>(m * f);
        let mut sums = uninit::<T>(m * d.heads);
        let mut saved: Option<[Vec<MaybeUninit<T>>; 6]> = self.save.then(|| {
            [
                uninit(m * f),
                uninit(m * f),
                uninit(m * f),
                uninit(m * h),
                uninit(m * f),
                uninit(m * STATS),
            ]
        });
        {
            let pr = Params::new(params, &self.layout);
            let e2p = split_rows(&mut e2, f, &parts);
            let sump = split_rows(&mut sums, d.heads, &parts);
            // Per part, its rows of each saved buffer (widths in the order of `saved`).
            let widths = [f, f, f, h, f, STATS];
            let mut savedp: Vec<Option<[&mut [MaybeUninit<T>]; 6]>> = match saved.as_mut() {
                Some(bufs) => {
                    let mut by_buf: Vec<_> = bufs
                        .iter_mut()
                        .zip(widths)
                        .map(|(buf, w)| split_rows(buf, w, &parts).into_iter())
                        .collect();
                    (0..parts.len())
                        .map(|_| {
                            Some(std::array::from_fn(|i| {
                                by_buf[i].next().expect("one slice per part")
                            }))
                        })
                        .collect()
                }
                None => (0..parts.len()).map(|_| None).collect(),
            };
            let outs: Vec<FwdOut<T>> = parts
                .iter()
                .cloned()
                .zip(e2p)
                .zip(sump)
                .zip(savedp.drain(..))
                .map(|(((rows, e2), sums), saved)| FwdOut {
                    rows,
                    e2,
                    sums,
                    saved,
                })
                .collect();
            outs.into_par_iter()
                .for_each(|o| forward_worker(d, &pr, e, qk, o));
        }
        // SAFETY: the parts cover every row, and each worker wrote all of its rows of
        // every output.
        let (e2, sums) = unsafe { (assume_init(e2), assume_init(sums)) };
        let mut st = lock(&self.state)?;
        st.edges = Some(T::to_cpu_storage_owned(e2));
        st.saved = saved.map(|[p, s, u, f, v, stats]| {
            // SAFETY: as above.
            unsafe {
                Saved {
                    p: T::to_cpu_storage_owned(assume_init(p)),
                    s: T::to_cpu_storage_owned(assume_init(s)),
                    u: T::to_cpu_storage_owned(assume_init(u)),
                    f: T::to_cpu_storage_owned(assume_init(f)),
                    v: T::to_cpu_storage_owned(assume_init(v)),
                    stats: T::to_cpu_storage_owned(assume_init(stats)),
                }
            }
        });
        Ok(sums)
    }

    #[allow(clippy::type_complexity)]
    fn bwd_t<T: WithDType>(
        &self,
        e: &Tensor,
        qk: &Tensor,
        params: &Tensor,
        sums_grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let d = self.d;
        let (m, f) = (d.rows(), d.f);
        let (want_e, want_qk, want_p) = (e.track_op(), qk.track_op(), params.track_op());
        let st = lock(&self.state)?;
        let Some(saved) = st.saved.as_ref() else {
            bail!("edge_stream: backward without saved intermediates")
        };
        let edges_grad = st.edges_grad.as_ref().map(|g| g.contiguous()).transpose()?;
        let sums_grad = sums_grad.contiguous()?;
        let mut tensors = vec![e, qk, params, &sums_grad];
        if let Some(g) = edges_grad.as_ref() {
            tensors.push(g);
        }
        let parts = partition(m);
        let (de, acc) = with_slices::<T, _>(&tensors, |sl| {
            let (es, qks, ps, gs) = (sl[0], sl[1], sl[2], sl[3]);
            let g2 = sl.get(4).copied();
            let sv = Saved::slices::<T>(saved)?;
            let pr = Params::new(ps, &self.layout);
            let mut de = want_e.then(|| uninit::<T>(m * f));
            let de_parts: Vec<Option<&mut [MaybeUninit<T>]>> = match de.as_mut() {
                Some(v) => split_rows(v, f, &parts).into_iter().map(Some).collect(),
                None => parts.iter().map(|_| None).collect(),
            };
            let acc = parts
                .iter()
                .cloned()
                .zip(de_parts)
                .collect::<Vec<_>>()
                .into_par_iter()
                .map(|(rows, de)| {
                    let inp = BwdIn {
                        e: es,
                        qk: qks,
                        sums_grad: gs,
                        edges_grad: g2,
                        saved: &sv,
                    };
                    backward_worker(&d, &self.layout, &pr, &inp, rows, de)
                })
                .reduce_with(|mut a, b| {
                    a.add(&b);
                    a
                });
            // SAFETY: every worker wrote all its rows of `de`.
            let de = de.map(|v| unsafe { assume_init(v) });
            Ok((de, acc))
        })?;
        drop(st);
        let acc = acc.unwrap_or_else(|| Acc::new(&d, &self.layout));
        let dev = e.device();
        let de = de.map(|v| Tensor::from_vec(v, (m, f), dev)).transpose()?;
        let dqk = want_qk
            .then(|| Tensor::from_vec(acc.qk, qk.shape(), dev))
            .transpose()?;
        let dp = want_p
            .then(|| Tensor::from_vec(acc.params, self.layout.len, dev))
            .transpose()?;
        let de = de.map(|t| t.reshape(e.shape())).transpose()?;
        Ok((de, dqk, dp))
    }
}

impl Saved {
    fn slices<T: WithDType>(&self) -> Result<[&[T]; 6]> {
        Ok([
            self.stats.as_slice::<T>()?,
            self.p.as_slice::<T>()?,
            self.s.as_slice::<T>()?,
            self.u.as_slice::<T>()?,
            self.f.as_slice::<T>()?,
            self.v.as_slice::<T>()?,
        ])
    }
}

/// One worker's gradient sums: the flat parameter vector and `[dq | dk]` rows.
struct Acc<T> {
    params: Vec<T>,
    qk: Vec<T>,
}

impl<T: WithDType> Acc<T> {
    fn new(d: &Dims, pl: &ParamLayout) -> Self {
        Self {
            params: vec![T::zero(); pl.len],
            qk: vec![T::zero(); d.b * d.n * 2 * d.f],
        }
    }

    fn add(&mut self, o: &Self) {
        self.params
            .iter_mut()
            .zip(&o.params)
            .for_each(|(a, b)| *a += *b);
        self.qk.iter_mut().zip(&o.qk).for_each(|(a, b)| *a += *b);
    }
}

struct BwdIn<'a, T> {
    e: &'a [T],
    qk: &'a [T],
    sums_grad: &'a [T],
    edges_grad: Option<&'a [T]>,
    saved: &'a [&'a [T]; 6],
}

crate::kernels::multiversion!(fn backward_worker = backward_worker_body,
    (d: &Dims, pl: &ParamLayout, pr: &Params<T>, inp: &BwdIn<T>, rows: Range<usize>,
     de_out: Option<&mut [MaybeUninit<T>]>) -> Acc<T>);

#[inline(always)]
fn backward_worker_body<T: WithDType>(
    d: &Dims,
    pl: &ParamLayout,
    pr: &Params<T>,
    inp: &BwdIn<T>,
    rows: Range<usize>,
    mut de_out: Option<&mut [MaybeUninit<T>]>,
) -> Acc<T> {
    let (f, h, z, heads) = (d.f, d.hid, d.f / d.heads, d.heads);
    let scale = T::from_f64(d.scale);
    let [sst, sp, ss, su, sf, sv] = *inp.saved;
    let mut xh = vec![T::zero(); f];
    let mut acc = Acc::new(d, pl);
    let c = CHUNK.min(rows.len());
    let mut dv = vec![T::zero(); c * f];
    let mut dz = vec![T::zero(); c * h];
    let mut e1 = vec![T::zero(); c * f];
    let mut de1 = vec![T::zero(); c * f];
    let mut du = vec![T::zero(); c * f];
    let mut ds = vec![T::zero(); c * f];
    let mut dp = vec![T::zero(); c * f];
    let mut de = vec![T::zero(); c * f];
    // The parameter gradients, split out of the flat accumulator.
    let ParamLayout {
        w_e,
        w_o,
        b_o,
        g1,
        be1,
        w1,
        b1,
        w2,
        b2,
        g2,
        be2,
        ..
    } = pl.clone();
    let mut start = rows.start;
    while start < rows.end {
        let end = (start + CHUNK).min(rows.end);
        let m = end - start;
        let (dv, dz, e1, de1, du, ds, dp, de) = (
            &mut dv[..m * f],
            &mut dz[..m * h],
            &mut e1[..m * f],
            &mut de1[..m * f],
            &mut du[..m * f],
            &mut ds[..m * f],
            &mut dp[..m * f],
            &mut de[..m * f],
        );
        let rf = start * f..end * f;
        let (ec, pc, sc, uc, vc) = (
            &inp.e[rf.clone()],
            &sp[rf.clone()],
            &ss[rf.clone()],
            &su[rf.clone()],
            &sv[rf.clone()],
        );
        let fc = &sf[start * h..end * h];
        let stc = &sst[start * STATS..end * STATS];
        let ap = &mut acc.params;
        // norm2_e
        match inp.edges_grad {
            Some(g) => {
                let gc = &g[rf.clone()];
                if d.layer_norm {
                    let norm = (pr.g2, two_mut(ap, g2.clone(), be2.clone()));
                    ln_rows_bwd(vc, (stc, 2), norm, gc, &mut xh, dv);
                } else {
                    dv.copy_from_slice(gc);
                }
            }
            None => dv.fill(T::zero()),
        }
        // FFN_e_layer2: v = e1 + f·W2ᵀ + b2
        gemm(
            (f, h, m),
            &mut ap[w2.clone()],
            h,
            true,
            (dv, 1, f),
            (fc, h, 1),
        );
        add_rows(&mut ap[b2.clone()], dv);
        gemm((m, h, f), dz, h, false, (dv, f, 1), (pr.w2, h, 1));
        dz.iter_mut().zip(fc).for_each(|(g, y)| {
            if *y <= T::zero() {
                *g = T::zero()
            }
        });
        // FFN_e_layer1: f = relu(e1·W1ᵀ + b1), from e1 = norm1_e(u) recomputed
        let e1: &[T] = if d.layer_norm {
            for ((ur, er), st) in uc
                .chunks_exact(f)
                .zip(e1.chunks_exact_mut(f))
                .zip(stc.chunks_exact(STATS))
            {
                ln_apply(ur, (st[0], st[1]), pr.g1, pr.be1, er);
            }
            e1
        } else {
            uc
        };
        gemm(
            (h, f, m),
            &mut ap[w1.clone()],
            f,
            true,
            (dz, 1, h),
            (e1, f, 1),
        );
        add_rows(&mut ap[b1.clone()], dz);
        de1.copy_from_slice(dv);
        gemm((m, f, h), de1, f, true, (dz, h, 1), (pr.w1, f, 1));
        // norm1_e
        if d.layer_norm {
            let norm = (pr.g1, two_mut(ap, g1.clone(), be1.clone()));
            ln_rows_bwd(uc, (stc, 0), norm, de1, &mut xh, du);
        } else {
            du.copy_from_slice(de1);
        }
        // O_e: u = e + s·W_Oeᵀ + b_Oe; the head sums' gradient joins the score's
        gemm(
            (f, f, m),
            &mut ap[w_o.clone()],
            f,
            true,
            (du, 1, f),
            (sc, f, 1),
        );
        add_rows(&mut ap[b_o.clone()], du);
        for t in 0..m {
            let gs = &inp.sums_grad[(start + t) * heads..(start + t + 1) * heads];
            let dst = &mut ds[t * f..(t + 1) * f];
            for (hd, g) in gs.iter().enumerate() {
                dst[hd * z..(hd + 1) * z].fill(*g);
            }
        }
        gemm((m, f, f), ds, f, true, (du, f, 1), (pr.w_o, f, 1));
        // score: s = scale · q_i ⊙ k_j ⊙ p
        for t in 0..m {
            let r = start + t;
            let (qi, kj) = q_k(inp.qk, d, r);
            let (bi, bj) = edge_nodes(d, r);
            let (dst, pt) = (&ds[t * f..(t + 1) * f], &pc[t * f..(t + 1) * f]);
            let dpt = &mut dp[t * f..(t + 1) * f];
            let (qi, kj) = (&qi[..f], &kj[..f]);
            for c in 0..f {
                dpt[c] = scale * dst[c] * qi[c] * kj[c];
            }
            let dq = &mut acc.qk[bi * 2 * f..bi * 2 * f + f];
            for c in 0..f {
                dq[c] += scale * dst[c] * kj[c] * pt[c];
            }
            let dk = &mut acc.qk[bj * 2 * f + f..bj * 2 * f + 2 * f];
            for c in 0..f {
                dk[c] += scale * dst[c] * qi[c] * pt[c];
            }
        }
        let ap = &mut acc.params;
        // proj_e: p = e·W_Eᵀ
        gemm(
            (f, f, m),
            &mut ap[w_e.clone()],
            f,
            true,
            (dp, 1, f),
            (ec, f, 1),
        );
        if let Some(out) = de_out.as_deref_mut() {
            de.copy_from_slice(du);
            gemm((m, f, f), de, f, true, (dp, f, 1), (pr.w_e, f, 1));
            let lo = start - rows.start;
            write(&mut out[lo * f..(lo + m) * f], de);
        }
        start = end;
    }
    acc
}

/// Two disjoint ranges of `v` (`a` before `b`), mutably.
fn two_mut<T>(v: &mut [T], a: Range<usize>, b: Range<usize>) -> (&mut [T], &mut [T]) {
    let (lo, hi) = v.split_at_mut(b.start);
    (&mut lo[a], &mut hi[..b.len()])
}

impl CustomOp3 for EdgeStreamOp {
    fn name(&self) -> &'static str {
        "graph-edge-stream"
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
        let shape = Shape::from((self.d.rows(), self.d.heads));
        by_dtype!(s1, self.name(), |T| {
            let sums = self.fwd::<T>(slice_of(s1, l1)?, slice_of(s2, l2)?, slice_of(s3, l3)?)?;
            Ok((T::to_cpu_storage_owned(sums), shape))
        })
    }

    fn bwd(
        &self,
        e: &Tensor,
        qk: &Tensor,
        params: &Tensor,
        _sums: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        by_dtype!(dtype e.dtype(), "edge_stream", |T| {
            self.bwd_t::<T>(e, qk, params, grad)
        })
    }
}

/// Hands out the edge op's `e2` (see the module docs).
#[derive(Debug, Clone)]
struct TakeEdges {
    d: Dims,
    state: Shared,
}

impl CustomOp1 for TakeEdges {
    fn name(&self) -> &'static str {
        "graph-edge-stream-edges"
    }

    fn cpu_fwd(&self, _s: &CpuStorage, _l: &Layout) -> Result<(CpuStorage, Shape)> {
        let Some(edges) = lock(&self.state)?.edges.take() else {
            bail!("edge_stream: the edges were already taken")
        };
        Ok((edges, Shape::from((self.d.rows(), self.d.f))))
    }

    fn bwd(&self, sums: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        lock(&self.state)?.edges_grad = Some(grad.clone());
        // The head sums get their real gradient from the attention; this keeps the entry
        // that candle's gradient store expects, at the size of the (small) sums.
        Ok(Some(sums.zeros_like()?))
    }
}
