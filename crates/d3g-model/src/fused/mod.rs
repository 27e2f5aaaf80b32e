//! Fused CPU kernels of the model's linear layers and layer norms, with hand-written
//! backward passes; the graph head's edge-stream kernels ([`crate::graph_head::fused`])
//! build on the same helpers and row kernels.
//!
//! The graph head's edge stream works on `B·N·N` rows of `F` features (80 000 × 256 for
//! B = 8, N = 100), so every elementwise pass and every extra saved tensor counts; the
//! detector's linear layers and layer norms run through the same ops:
//!
//! - [`linear`]: `y = x·Wᵀ + b (+ residual)`, optionally followed by ReLU, as one `gemm`
//!   writing into a destination pre-filled with the bias (and residual). Its backward skips
//!   the input gradient when the input does not need one.
//! - [`layer_norm`]: the last-dimension layer norm; the backward recomputes the row
//!   statistics from the saved input instead of storing them.
//!
//! [`layer_norm`] and the two norms inside the graph head's edge stream share one set of
//! row kernels (the `rows` submodule).
//!
//! On other devices (and dtypes other than f32 / f64) `linear` and `layer_norm` fall back
//! to plain candle ops (same maths, autograd derived), so the model still runs with the
//! `cuda` feature.

mod linear;
mod norm;
pub(crate) mod rows;

pub use linear::{linear, linear_plain};
pub use norm::layer_norm;

use crate::kernels::gemm_parallelism;
use candle_core::{CpuStorage, Layout, Result, WithDType};

pub use crate::kernels::runs_fused;

/// Rows handed to one rayon task in the row-parallel kernels.
const ROW_CHUNK: usize = 256;

pub(crate) use crate::kernels::with_slices;

/// The contiguous slice of a CPU storage ([`crate::kernels::cpu_slice`]).
pub(crate) fn slice_of<'a, T: WithDType>(s: &'a CpuStorage, l: &Layout) -> Result<&'a [T]> {
    crate::kernels::cpu_slice(s, l, "fused graph kernel input")
}

/// Row-major `dst (m×n) (+)= lhs (m×k) · rhs (k×n)` with `dst` row stride `dst_rs`, at
/// candle's thread count (see [`crate::kernels::gemm_rm`]).
fn gemm_rm<T: WithDType>(
    mnk: (usize, usize, usize),
    dst: &mut [T],
    dst_rs: usize,
    read_dst: bool,
    lhs: (&[T], usize, usize),
    rhs: (&[T], usize, usize),
) {
    crate::kernels::gemm_rm(mnk, (dst, dst_rs), read_dst, lhs, rhs, gemm_parallelism());
}
