//! CPU kernels shared by the custom ops (convolution, fused graph-transformer ops): one
//! strided row-major `gemm` wrapper, the thread setting it runs with, and the AVX2 and
//! AVX-512 compilations of hot loops (chosen by [`crate::isa`]).

use candle_core::{bail, CpuStorage, DType, Layout, Result, Storage, Tensor, WithDType};
use gemm::Parallelism;

/// Whether the CPU kernels take `t`: on the CPU, in f32 or f64 (elsewhere the ops fall
/// back to plain candle ops).
pub fn runs_fused(t: &Tensor) -> bool {
    t.device().is_cpu() && matches!(t.dtype(), DType::F32 | DType::F64)
}

/// The contiguous slice of a CPU storage described by `l` (`what` names it in the error).
pub(crate) fn cpu_slice<'a, T: WithDType>(
    s: &'a CpuStorage,
    l: &Layout,
    what: &str,
) -> Result<&'a [T]> {
    let data = s.as_slice::<T>()?;
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&data[a..b]),
        None => bail!("{what}: expected a contiguous tensor"),
    }
}

/// Dispatches `$body` on the dtype of a CPU storage (or, as `by_dtype!(dtype d, ..)`, on a
/// `DType`: a backward pass's tensors), with `$t` the element type (f32 or f64); other dtypes
/// are an error naming `$op`.
macro_rules! by_dtype {
    (dtype $d:expr, $op:expr, |$t:ident| $body:expr) => {
        match $d {
            candle_core::DType::F32 => {
                type $t = f32;
                $body
            }
            candle_core::DType::F64 => {
                type $t = f64;
                $body
            }
            other => candle_core::bail!("{}: unsupported dtype {:?}", $op, other),
        }
    };
    ($s:expr, $op:expr, |$t:ident| $body:expr) => {
        match $s {
            candle_core::CpuStorage::F32(_) => {
                type $t = f32;
                $body
            }
            candle_core::CpuStorage::F64(_) => {
                type $t = f64;
                $body
            }
            other => candle_core::bail!(
                "{}: unsupported dtype {:?}",
                $op,
                candle_core::backend::BackendStorage::dtype(other)
            ),
        }
    };
}
pub(crate) use by_dtype;

/// Runs `f` on the contiguous CPU slices of `ts` (all of dtype `T`), for the backward
/// passes of custom ops (which receive tensors, not storages).
pub(crate) fn with_slices<T: WithDType, R>(
    ts: &[&Tensor],
    f: impl FnOnce(&[&[T]]) -> Result<R>,
) -> Result<R> {
    let guards: Vec<_> = ts.iter().map(|t| t.storage_and_layout()).collect();
    let mut slices = Vec::with_capacity(ts.len());
    for (storage, layout) in guards.iter() {
        let Storage::Cpu(cpu) = &**storage else {
            bail!("CPU kernels run on CPU tensors only")
        };
        let Some((start, end)) = layout.contiguous_offsets() else {
            bail!("CPU kernels need contiguous tensors")
        };
        slices.push(&cpu.as_slice::<T>()?[start..end]);
    }
    f(&slices)
}

/// The outputs `o` in `0..out` (as `lo..hi`) whose input position `o·s + off` lies inside
/// `0..len`: where a tap at offset `off` (kernel offset minus padding) of a window with
/// stride `s` reads the input rather than the padding.
pub(crate) fn valid_outputs(off: isize, s: usize, len: usize, out: usize) -> (usize, usize) {
    let s = s as isize;
    let lo = if off >= 0 { 0 } else { (-off + s - 1) / s };
    let hi = if off >= len as isize {
        0
    } else {
        (len as isize - 1 - off) / s + 1
    };
    let (lo, hi) = (
        lo.min(out as isize) as usize,
        hi.clamp(0, out as isize) as usize,
    );
    (lo, hi.max(lo))
}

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

/// Defines `fn $name<T: WithDType>(args) -> ret`, which runs `$body` compiled for the path
/// that [`crate::isa::active`] names: AVX-512, AVX2 + FMA, or as compiled (the default
/// x86-64 target has only SSE2, so the row loops would otherwise run four lanes wide).
/// `$body` should be `#[inline(always)]` so that each version inlines it. Rust compiles
/// floating-point code without reassociation or FMA contraction, so the versions agree bit
/// for bit; they differ in vector width only.
macro_rules! multiversion {
    ($(#[$meta:meta])* fn $name:ident = $body:ident, ($($arg:ident: $ty:ty),* $(,)?) -> $ret:ty) => {
        $(#[$meta])*
        fn $name<T: WithDType>($($arg: $ty),*) -> $ret {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f,avx512vl,avx512dq,avx2,fma")]
                unsafe fn avx512<T: WithDType>($($arg: $ty),*) -> $ret {
                    $body($($arg),*)
                }
                #[target_feature(enable = "avx2,fma")]
                unsafe fn avx2<T: WithDType>($($arg: $ty),*) -> $ret {
                    $body($($arg),*)
                }
                match $crate::isa::active() {
                    // SAFETY: `active` names only paths whose features the CPU has.
                    $crate::isa::Isa::Avx512 => return unsafe { avx512($($arg),*) },
                    // SAFETY: as above.
                    $crate::isa::Isa::Avx2 => return unsafe { avx2($($arg),*) },
                    $crate::isa::Isa::Baseline => {}
                }
            }
            $body($($arg),*)
        }
    };
}
pub(crate) use multiversion;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn valid_outputs_matches_brute_force() {
        for s in 1..4 {
            for len in 1..9 {
                for out in 1..9 {
                    for off in -5isize..9 {
                        let (lo, hi) = valid_outputs(off, s, len, out);
                        let ok: Vec<usize> = (0..out)
                            .filter(|&o| {
                                let i = (o * s) as isize + off;
                                i >= 0 && i < len as isize
                            })
                            .collect();
                        let got: Vec<usize> = (lo..hi).collect();
                        assert_eq!(got, ok, "off {off} s {s} len {len} out {out}");
                    }
                }
            }
        }
    }
}
