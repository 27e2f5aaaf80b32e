//! Fused CPU kernels for the dense graph transformer, with hand-written backward passes
//! (the detector's linear layers and layer norms use the first and third as well).
//!
//! The edge stream of a D3G layer works on `B·N·N` rows of `F` features (80 000 × 256 for
//! B = 8, N = 100), so every elementwise pass and every extra saved tensor counts. Four
//! custom ops cover the hot parts:
//!
//! - [`linear`]: `y = x·Wᵀ + b (+ residual)`, optionally followed by ReLU, as one `gemm`
//!   writing into a destination pre-filled with the bias (and residual). Its backward skips
//!   the input gradient when the input does not need one.
//! - [`pairwise_score`]: `out[b,i,j,c] = s · q[b,i,c] · k[b,j,c] · p[b,i,j,c]`, the unsummed
//!   attention score, computed by indexing `q` and `k` directly (no repeated copies).
//! - [`layer_norm`]: the last-dimension layer norm; the backward recomputes the row
//!   statistics from the saved input instead of storing them.
//! - [`edge_stream`]: the whole edge stream of a layer (`proj_e`, score, `O_e`, norms, FFN)
//!   in one op, row chunk by row chunk, so that none of its big intermediates goes
//!   through candle's gradient store. The layer uses it whenever dropout is inactive.
//!
//! [`layer_norm`] and the two norms inside [`edge_stream`] share one set of row kernels
//! (the `rows` submodule).
//!
//! On other devices (and dtypes other than f32 / f64) `linear`, `pairwise_score` and
//! `layer_norm` fall back to plain candle ops (same maths, autograd derived), and the layer
//! does not call `edge_stream`, so the model still runs with the `cuda` feature.

mod edge_stream;
mod linear;
mod norm;
mod pairwise;
mod rows;

pub use edge_stream::{edge_stream, EdgeStreamWeights};
pub use linear::{linear, linear_plain};
pub use norm::layer_norm;
pub use pairwise::{pairwise_score, pairwise_score_plain};

use crate::kernels::gemm_parallelism;
use candle_core::{CpuStorage, Layout, Result, WithDType};

pub use crate::kernels::runs_fused;

/// Rows handed to one rayon task in the row-parallel kernels.
pub(super) const ROW_CHUNK: usize = 256;

pub(super) use crate::kernels::with_slices;

/// The contiguous slice of a CPU storage ([`crate::kernels::cpu_slice`]).
pub(super) fn slice_of<'a, T: WithDType>(s: &'a CpuStorage, l: &Layout) -> Result<&'a [T]> {
    crate::kernels::cpu_slice(s, l, "fused graph kernel input")
}

/// Row-major `dst (m×n) (+)= lhs (m×k) · rhs (k×n)` with `dst` row stride `dst_rs`, at
/// candle's thread count (see [`crate::kernels::gemm_rm`]).
pub(super) fn gemm_rm<T: WithDType>(
    mnk: (usize, usize, usize),
    dst: &mut [T],
    dst_rs: usize,
    read_dst: bool,
    lhs: (&[T], usize, usize),
    rhs: (&[T], usize, usize),
) {
    crate::kernels::gemm_rm(mnk, (dst, dst_rs), read_dst, lhs, rhs, gemm_parallelism());
}
