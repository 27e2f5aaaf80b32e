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
//!
//! [`forward`] holds the forward worker, [`backward`] the backward one; both normalise rows
//! with the layer-norm kernels of [`crate::fused::rows`].

mod backward;
mod forward;

use std::mem::MaybeUninit;
use std::ops::Range;
use std::sync::{Arc, Mutex, MutexGuard};

use candle_core::{
    bail, CpuStorage, CustomOp1, CustomOp3, Layout, Result, Shape, Tensor, WithDType,
};
use gemm::Parallelism;

use super::slice_of;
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
