//! Fused CPU kernels of the dense graph transformer's edge stream, with hand-written
//! backward passes (the layer's linear layers and layer norms use [`crate::fused`]).
//!
//! The edge stream of a D3G layer works on `B·N·N` rows of `F` features (80 000 × 256 for
//! B = 8, N = 100), so every elementwise pass and every extra saved tensor counts. Two
//! custom ops cover the hot parts besides the general linear and layer-norm kernels:
//!
//! - [`pairwise_score`]: `out[b,i,j,c] = s · q[b,i,c] · k[b,j,c] · p[b,i,j,c]`, the unsummed
//!   attention score, computed by indexing `q` and `k` directly (no repeated copies).
//! - [`edge_stream`]: the whole edge stream of a layer (`proj_e`, score, `O_e`, norms, FFN)
//!   in one op, row chunk by row chunk, so that none of its big intermediates goes
//!   through candle's gradient store. The layer uses it whenever dropout is inactive.
//!
//! The two norms inside [`edge_stream`] use the row kernels of [`crate::fused`]'s layer
//! norm.
//!
//! On other devices (and dtypes other than f32 / f64) `pairwise_score` falls back to plain
//! candle ops (same maths, autograd derived), and the layer does not call `edge_stream`, so
//! the model still runs with the `cuda` feature.

mod edge_stream;
mod pairwise;

pub use edge_stream::{edge_stream, EdgeStreamWeights};
pub use pairwise::{pairwise_score, pairwise_score_plain};

use crate::fused::{runs_fused, slice_of, with_slices};
