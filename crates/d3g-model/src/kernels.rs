//! CPU kernels shared by the custom ops (convolution, fused graph-transformer ops): one
//! strided row-major `gemm` wrapper and the thread setting it runs with.

use candle_core::WithDType;
use gemm::Parallelism;

/// `gemm` parallelism over the threads of the current rayon pool (the global pool has
/// `RAYON_NUM_THREADS`, a training replica's its own share): none for one thread.
///
/// Not `candle_core::utils::get_num_threads`, which re-reads the environment (and without
/// `RAYON_NUM_THREADS`, `/proc/cpuinfo`) on every call: ~4 % of a training step.
pub(crate) fn gemm_parallelism() -> Parallelism {
    match rayon::current_num_threads() {
        0 | 1 => Parallelism::None,
        n => Parallelism::Rayon(n),
    }
}

/// Row-major `dst (m×n) = [dst +] lhs (m×k) · rhs (k×n)`. `dst` has row stride `dst_rs`;
/// `lhs` and `rhs` are given with their (row, column) strides, so transposed views need no
/// copy. `read_dst` accumulates into `dst` instead of overwriting it.
///
/// Panics if a slice is too small for its extents: an internal invariant, since callers size
/// every buffer from checked shapes.
pub(crate) fn gemm_rm<T: WithDType>(
    (m, n, k): (usize, usize, usize),
    (dst, dst_rs): (&mut [T], usize),
    read_dst: bool,
    (lhs, lhs_rs, lhs_cs): (&[T], usize, usize),
    (rhs, rhs_rs, rhs_cs): (&[T], usize, usize),
    par: Parallelism,
) {
    let last = |rs: usize, cs: usize, r: usize, c: usize| (r - 1) * rs + (c - 1) * cs;
    if m == 0 || n == 0 {
        return;
    }
    assert!(
        dst.len() > last(dst_rs, 1, m, n),
        "gemm destination too small"
    );
    if k == 0 {
        if !read_dst {
            for r in 0..m {
                dst[r * dst_rs..r * dst_rs + n].fill(T::zero());
            }
        }
        return;
    }
    assert!(lhs.len() > last(lhs_rs, lhs_cs, m, k), "gemm lhs too small");
    assert!(rhs.len() > last(rhs_rs, rhs_cs, k, n), "gemm rhs too small");
    // SAFETY: the extents of all three operands were checked above; dst does not alias
    // lhs or rhs (distinct borrows).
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
            par,
        )
    }
}
