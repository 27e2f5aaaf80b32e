//! Layer-norm row kernels shared by [`super::layer_norm`] and the graph head's
//! [`edge_stream`](crate::graph_head::fused::edge_stream): the statistics of one row, its
//! normalisation and its backward (`torch.nn.LayerNorm`, biased variance).
//!
//! Every reduction accumulates in f64 over [`LANES`] independent partial sums. f64 keeps an
//! f32 row's mean, variance and gradient sums exact to f32 precision; the independent lanes
//! let the compiler vectorise (a single running float sum cannot be reordered). Callers
//! compile these `#[inline(always)]` kernels into their [`crate::kernels::multiversion`]
//! loops, so the AVX2 and AVX-512 versions agree bit for bit with the baseline.

use candle_core::WithDType;

/// Independent partial sums per reduction.
const LANES: usize = 16;

/// `Σ_c x[c]`, in f64.
#[inline(always)]
pub(crate) fn sum<T: WithDType>(x: &[T]) -> f64 {
    let mut acc = [0f64; LANES];
    let xc = x.chunks_exact(LANES);
    let tail = xc.remainder().iter().fold(0f64, |s, v| s + v.to_f64());
    for x in xc {
        for l in 0..LANES {
            acc[l] += x[l].to_f64();
        }
    }
    acc.iter().fold(tail, |s, v| s + *v)
}

/// `Σ_c (x[c] - mean)²`, in f64.
#[inline(always)]
fn sq_dev<T: WithDType>(x: &[T], mean: f64) -> f64 {
    let mut acc = [0f64; LANES];
    let xc = x.chunks_exact(LANES);
    let tail = xc.remainder().iter().fold(0f64, |s, v| {
        let d = v.to_f64() - mean;
        s + d * d
    });
    for x in xc {
        for l in 0..LANES {
            let d = x[l].to_f64() - mean;
            acc[l] += d * d;
        }
    }
    acc.iter().fold(tail, |s, v| s + *v)
}

/// `Σ_c a[c] · b[c]`, in f64.
#[inline(always)]
fn dot<T: WithDType>(a: &[T], b: &[T]) -> f64 {
    let mut acc = [0f64; LANES];
    let (ac, bc) = (a.chunks_exact(LANES), b.chunks_exact(LANES));
    let tail = ac
        .remainder()
        .iter()
        .zip(bc.remainder())
        .fold(0f64, |s, (x, y)| s + x.to_f64() * y.to_f64());
    for (x, y) in ac.zip(bc) {
        for l in 0..LANES {
            acc[l] += x[l].to_f64() * y[l].to_f64();
        }
    }
    acc.iter().fold(tail, |s, v| s + *v)
}

/// The mean of one row and `1/√(var + eps)` of its biased variance, rounded to `T` once
/// both are known (the variance is taken about the unrounded mean).
#[inline(always)]
pub(super) fn row_stats<T: WithDType>(x: &[T], eps: f64) -> (T, T) {
    let inv_n = 1.0 / x.len() as f64;
    let mean = sum(x) * inv_n;
    let var = sq_dev(x, mean) * inv_n;
    (T::from_f64(mean), T::from_f64(1.0 / (var + eps).sqrt()))
}

/// Layer norm of one row into `y`; returns the row's [`row_stats`].
#[inline(always)]
pub(crate) fn ln_row<T: WithDType>(x: &[T], g: &[T], b: &[T], eps: f64, y: &mut [T]) -> (T, T) {
    let stats = row_stats(x, eps);
    ln_apply(x, stats, g, b, y);
    stats
}

/// `y = (x - mean) · rstd · g + b`.
#[inline(always)]
pub(crate) fn ln_apply<T: WithDType>(x: &[T], (mean, rstd): (T, T), g: &[T], b: &[T], y: &mut [T]) {
    let (x, g, b, y) = (&x[..y.len()], &g[..y.len()], &b[..y.len()], &mut *y);
    for c in 0..y.len() {
        y[c] = (x[c] - mean) * rstd * g[c] + b[c];
    }
}

/// Layer-norm backward of one row of width `dx.len()` from its [`row_stats`]: writes the
/// input gradient `dx` and adds the row's weight and bias gradients to `dg` and `db`. `xh`
/// is scratch of the row's width.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
pub(crate) fn ln_row_bwd<T: WithDType>(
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
    let inv_n = 1.0 / f as f64;
    let a = T::from_f64(sum(dx) * inv_n);
    let bs = T::from_f64(dot(dx, xh) * inv_n);
    for c in 0..f {
        dx[c] = rstd * (dx[c] - a - xh[c] * bs);
    }
}
