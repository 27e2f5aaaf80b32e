//! 2-D max pooling with a backward pass (ResNet's 3×3 stride-2 padding-1 stem pool).
//!
//! candle 0.11 cannot backpropagate a 3×3 stride-2 max-pool, and has no padded max-pool at
//! all. [`max_pool2d`] is a `CustomOp1`: padding counts as −∞ (as `torch.nn.MaxPool2d`), and
//! the gradient of each output goes to the first maximum of its window in row-major order
//! (PyTorch's tie rule). On other devices (and for dtypes the kernel lacks), [`max_pool2d`]
//! runs [`max_pool2d_candle`], the same pool written with candle ops.

use candle_core::{
    bail, CpuStorage, CustomOp1, CustomOp2, Layout, Result, Shape, Tensor, WithDType,
};
use rayon::prelude::*;

use crate::kernels::{by_dtype, cpu_slice, runs_fused, valid_outputs};

/// Window size, stride and padding of a square max pool.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct MaxPool2dConfig {
    /// Window side.
    pub kernel: usize,
    /// Step between windows.
    pub stride: usize,
    /// −∞ padding on every side (at most half the window, as PyTorch).
    pub padding: usize,
}

impl MaxPool2dConfig {
    /// ResNet's stem pool: 3×3, stride 2, padding 1.
    pub fn resnet_stem() -> Self {
        Self {
            kernel: 3,
            stride: 2,
            padding: 1,
        }
    }

    /// Output side for an input side `n`.
    fn out_len(&self, n: usize) -> usize {
        (n + 2 * self.padding - self.kernel) / self.stride + 1
    }

    fn check(&self, h: usize, w: usize) -> Result<()> {
        if self.kernel == 0 || self.stride == 0 || 2 * self.padding > self.kernel {
            bail!("max pool: invalid config {self:?} (kernel, stride > 0, padding ≤ kernel / 2)");
        }
        if h + 2 * self.padding < self.kernel || w + 2 * self.padding < self.kernel {
            bail!("max pool: input {h}×{w} is smaller than the window {self:?}");
        }
        if u32::try_from(h * w).is_err() {
            bail!("max pool: a {h}×{w} plane has more pixels than a u32 index holds");
        }
        Ok(())
    }
}

/// Max pool of `x` (B, C, H, W) → (B, C, Ho, Wo), differentiable.
pub fn max_pool2d(x: &Tensor, cfg: MaxPool2dConfig) -> Result<Tensor> {
    let (_, _, h, w) = x.dims4()?;
    cfg.check(h, w)?;
    if !runs_fused(x) {
        return max_pool2d_candle(x, cfg);
    }
    x.contiguous()?.apply_op1(MaxPoolOp { cfg })
}

/// [`max_pool2d`] from candle ops, for devices without the CPU kernel: −∞ padding, the
/// k² taps of every window stacked on a last axis, `argmax` (the first maximum, in row-major
/// tap order) and `gather`, so the gradient takes the same route as the kernel's. A window
/// holding a NaN outputs NaN, as the kernel does, but sends no gradient back (the kernel sends
/// it to the first NaN). Memory: k² copies of the output.
pub fn max_pool2d_candle(x: &Tensor, cfg: MaxPool2dConfig) -> Result<Tensor> {
    let (b, c, h, w) = x.dims4()?;
    cfg.check(h, w)?;
    let (k, s, p) = (cfg.kernel, cfg.stride, cfg.padding);
    let (ho, wo) = (cfg.out_len(h), cfg.out_len(w));
    // Rows and columns to `s·(out − 1) + k` at least, and to `k − 1 + s·out`, so each tap's
    // strided subsample is a `narrow` + `reshape` (the extra ones are never taken).
    let (ht, wt) = (
        (h + 2 * p).max(k - 1 + s * ho),
        (w + 2 * p).max(k - 1 + s * wo),
    );
    let fill = |rows: usize, cols: usize| {
        Tensor::full(f32::NEG_INFINITY, (b, c, rows, cols), x.device())?.to_dtype(x.dtype())
    };
    let cat = |parts: Vec<Tensor>, dim: usize| {
        let parts: Vec<Tensor> = parts.into_iter().filter(|t| t.dims()[dim] != 0).collect();
        Tensor::cat(&parts, dim)
    };
    let xp = cat(vec![fill(h, p)?, x.clone(), fill(h, wt - w - p)?], 3)?;
    let xp = cat(vec![fill(p, wt)?, xp, fill(ht - h - p, wt)?], 2)?;
    let mut taps = Vec::with_capacity(k * k);
    for ky in 0..k {
        let rows = xp
            .narrow(2, ky, s * ho)?
            .reshape((b, c, ho, s, wt))?
            .narrow(3, 0, 1)?
            .squeeze(3)?;
        for kx in 0..k {
            let tap = rows.narrow(3, kx, s * wo)?.reshape((b, c, ho, wo, s))?;
            taps.push(tap.narrow(4, 0, 1)?);
        }
    }
    let taps = Tensor::cat(&taps, 4)?;
    let first_max = taps.detach().argmax_keepdim(4)?;
    let y = taps.gather(&first_max, 4)?.squeeze(4)?;
    let has_nan = taps.ne(&taps)?.max_keepdim(4)?.squeeze(4)?;
    let nan = Tensor::full(f32::NAN, (b, c, ho, wo), x.device())?.to_dtype(x.dtype())?;
    has_nan.where_cond(&nan, &y)
}

/// For every output of one plane, the flat index of its window's first maximum.
///
/// The taps are visited in row-major order, each for a whole output row at once
/// ([`PoolElem::update_maxima`]): outputs are independent of each other, so that loop runs
/// 16 outputs per AVX-512 instruction for f32 (8 per AVX2 instruction). One output at a time, the unpredictable "is
/// this tap the new maximum?" branch made the pool ~6 % of a training step.
fn argmax_plane<T: PoolElem>(
    x: &[T],
    (h, w): (usize, usize),
    cfg: MaxPool2dConfig,
    out: &mut [u32],
    best_v: &mut Vec<T>,
) {
    let (ho, wo) = (cfg.out_len(h), cfg.out_len(w));
    let (s, p) = (cfg.stride, cfg.padding);
    let first = |o: usize| (o * s).saturating_sub(p);
    best_v.resize(wo, T::zero());
    for (oy, out_row) in out[..ho * wo].chunks_exact_mut(wo).enumerate() {
        let y0 = first(oy);
        let y1 = (oy * s + cfg.kernel).saturating_sub(p).min(h);
        for (ox, (o, bv)) in out_row.iter_mut().zip(best_v.iter_mut()).enumerate() {
            let i = y0 * w + first(ox);
            *o = i as u32;
            *bv = x[i];
        }
        for iy in y0..y1 {
            let row = &x[iy * w..(iy + 1) * w];
            for kx in 0..cfg.kernel {
                // Outputs `lo..hi` whose tap `kx` lies inside the row (column `o·s + kx − p`).
                let (lo, hi) = valid_outputs(kx as isize - p as isize, s, w, wo);
                if lo == hi {
                    continue;
                }
                let start = lo * s + kx - p;
                // Sliced to exactly the taps read.
                let taps = &row[start..start + (hi - lo - 1) * s + 1];
                let base = (iy * w + start) as u32;
                T::update_maxima(taps, s, base, &mut out_row[lo..hi], &mut best_v[lo..hi]);
            }
        }
    }
}

/// The element types of the pool, each with its row update.
trait PoolElem: WithDType {
    /// For every output `j < idx.len()`, takes tap `taps[j·s]` (flat index `base + j·s`) as
    /// its window's maximum so far if it is larger than `best[j]`, or the first NaN.
    /// `taps` holds exactly `(idx.len() − 1)·s + 1` values and `best` as many as `idx`.
    fn update_maxima(taps: &[Self], s: usize, base: u32, idx: &mut [u32], best: &mut [Self]) {
        update_maxima_scalar(taps, s, base, idx, best)
    }
}

impl PoolElem for f64 {}

impl PoolElem for f32 {
    fn update_maxima(taps: &[f32], s: usize, base: u32, idx: &mut [u32], best: &mut [f32]) {
        #[cfg(target_arch = "x86_64")]
        {
            use crate::isa::{active, Isa};
            let n = idx.len();
            if n > 0 && best.len() == n && taps.len() > (n - 1) * s {
                match active() {
                    // SAFETY: `active` names only paths the CPU has, and the extents were
                    // checked just above.
                    Isa::Avx512 => {
                        return unsafe { update_maxima_avx512(taps, s, base, idx, best) }
                    }
                    // SAFETY: as above.
                    Isa::Avx2 => return unsafe { update_maxima_avx2(taps, s, base, idx, best) },
                    Isa::Baseline => {}
                }
            }
        }
        update_maxima_scalar(taps, s, base, idx, best)
    }
}

fn update_maxima_scalar<T: WithDType>(
    taps: &[T],
    s: usize,
    base: u32,
    idx: &mut [u32],
    best: &mut [T],
) {
    for (j, (i, b)) in idx.iter_mut().zip(best.iter_mut()).enumerate() {
        let v = taps[j * s];
        // NaN propagates like PyTorch: the first NaN wins its window (`v != v` holds
        // exactly for NaN).
        #[allow(clippy::eq_op)]
        if v > *b || (v != v && *b == *b) {
            *i = base + (j * s) as u32;
            *b = v;
        }
    }
}

/// [`PoolElem::update_maxima`] for f32, 16 outputs at a time (strided taps gathered).
///
/// # Safety
/// The CPU must have AVX-512F, `idx` must not be empty, `best.len() == idx.len()`, and
/// `taps` must hold at least `(idx.len() − 1)·s + 1` values.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn update_maxima_avx512(
    taps: &[f32],
    s: usize,
    base: u32,
    idx: &mut [u32],
    best: &mut [f32],
) {
    use std::arch::x86_64::*;
    let len = idx.len();
    debug_assert!(best.len() == len && taps.len() > (len - 1) * s);
    let lanes = _mm512_set_epi32(15, 14, 13, 12, 11, 10, 9, 8, 7, 6, 5, 4, 3, 2, 1, 0);
    let stride = _mm512_set1_epi32(s as i32);
    let offsets = _mm512_mullo_epi32(lanes, stride);
    for j0 in (0..len).step_by(16) {
        let n = (len - j0).min(16);
        let m: __mmask16 = if n == 16 { 0xffff } else { (1u16 << n) - 1 };
        // SAFETY (all accesses): lanes beyond `n` are masked off; lane `l < n` reads
        // `taps[(j0 + l)·s]`, `best[j0 + l]` and `idx[j0 + l]`, all in bounds.
        let t = taps.as_ptr().add(j0 * s);
        let v = _mm512_mask_i32gather_ps::<4>(_mm512_setzero_ps(), m, offsets, t);
        let b = _mm512_maskz_loadu_ps(m, best.as_ptr().add(j0));
        let i = _mm512_maskz_loadu_epi32(m, idx.as_ptr().add(j0) as *const i32);
        let larger = _mm512_mask_cmp_ps_mask::<_CMP_GT_OQ>(m, v, b);
        let nan_first = _mm512_mask_cmp_ps_mask::<_CMP_UNORD_Q>(m, v, v)
            & _mm512_mask_cmp_ps_mask::<_CMP_ORD_Q>(m, b, b);
        let take = larger | nan_first;
        let here = _mm512_add_epi32(_mm512_set1_epi32((base as usize + j0 * s) as i32), offsets);
        _mm512_mask_storeu_ps(
            best.as_mut_ptr().add(j0),
            take,
            _mm512_mask_mov_ps(b, take, v),
        );
        _mm512_mask_storeu_epi32(
            idx.as_mut_ptr().add(j0) as *mut i32,
            take,
            _mm512_mask_mov_epi32(i, take, here),
        );
    }
}

/// [`PoolElem::update_maxima`] for f32, 8 outputs at a time (strided taps gathered).
///
/// # Safety
/// The CPU must have AVX2, `idx` must not be empty, `best.len() == idx.len()`, and `taps`
/// must hold at least `(idx.len() − 1)·s + 1` values.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn update_maxima_avx2(taps: &[f32], s: usize, base: u32, idx: &mut [u32], best: &mut [f32]) {
    use std::arch::x86_64::*;
    let len = idx.len();
    debug_assert!(best.len() == len && taps.len() > (len - 1) * s);
    let lanes = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
    let offsets = _mm256_mullo_epi32(lanes, _mm256_set1_epi32(s as i32));
    for j0 in (0..len).step_by(8) {
        let n = (len - j0).min(8);
        // All ones in lanes `l < n`.
        let m = _mm256_cmpgt_epi32(_mm256_set1_epi32(n as i32), lanes);
        // SAFETY (all accesses): lanes beyond `n` are masked off; lane `l < n` reads
        // `taps[(j0 + l)·s]`, `best[j0 + l]` and `idx[j0 + l]`, all in bounds.
        let t = taps.as_ptr().add(j0 * s);
        let v =
            _mm256_mask_i32gather_ps::<4>(_mm256_setzero_ps(), t, offsets, _mm256_castsi256_ps(m));
        let b = _mm256_maskload_ps(best.as_ptr().add(j0), m);
        let larger = _mm256_cmp_ps::<_CMP_GT_OQ>(v, b);
        let nan_first = _mm256_and_ps(
            _mm256_cmp_ps::<_CMP_UNORD_Q>(v, v),
            _mm256_cmp_ps::<_CMP_ORD_Q>(b, b),
        );
        let take = _mm256_castps_si256(_mm256_and_ps(
            _mm256_or_ps(larger, nan_first),
            _mm256_castsi256_ps(m),
        ));
        let here = _mm256_add_epi32(_mm256_set1_epi32((base as usize + j0 * s) as i32), offsets);
        _mm256_maskstore_ps(best.as_mut_ptr().add(j0), take, v);
        _mm256_maskstore_epi32(idx.as_mut_ptr().add(j0) as *mut i32, take, here);
    }
}

struct MaxPoolOp {
    cfg: MaxPool2dConfig,
}

fn dims(l: &Layout, op: &str) -> Result<(usize, usize, usize)> {
    match l.dims() {
        &[b, c, h, w] => Ok((b * c, h, w)),
        d => bail!("{op}: expected a 4-d (B, C, H, W) tensor, got {d:?}"),
    }
}

impl CustomOp1 for MaxPoolOp {
    fn name(&self) -> &'static str {
        "d3g-max-pool2d"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let (planes, h, w) = dims(l, self.name())?;
        self.cfg.check(h, w)?;
        let (ho, wo) = (self.cfg.out_len(h), self.cfg.out_len(w));
        let cfg = self.cfg;
        by_dtype!(s, self.name(), |T| {
            let x = cpu_slice::<T>(s, l, "max pool input")?;
            let mut y = vec![T::default(); planes * ho * wo];
            y.par_chunks_mut((ho * wo).max(1))
                .enumerate()
                .for_each_init(
                    || (vec![0u32; ho * wo], Vec::new()),
                    |(idx, best), (p, yo)| {
                        let plane = &x[p * h * w..(p + 1) * h * w];
                        argmax_plane(plane, (h, w), cfg, idx, best);
                        yo.iter_mut()
                            .zip(idx.iter())
                            .for_each(|(o, &i)| *o = plane[i as usize]);
                    },
                );
            let d = l.dims();
            Ok((
                T::to_cpu_storage_owned(y),
                Shape::from((d[0], d[1], ho, wo)),
            ))
        })
    }

    fn bwd(&self, x: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(x.apply_op2_no_bwd(
            &grad.contiguous()?,
            &MaxPoolGradOp { cfg: self.cfg },
        )?))
    }
}

/// (input, output gradient) → input gradient.
struct MaxPoolGradOp {
    cfg: MaxPool2dConfig,
}

impl CustomOp2 for MaxPoolGradOp {
    fn name(&self) -> &'static str {
        "d3g-max-pool2d-grad"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (planes, h, w) = dims(l1, self.name())?;
        let (ho, wo) = (self.cfg.out_len(h), self.cfg.out_len(w));
        let d = l1.dims();
        if l2.dims() != [d[0], d[1], ho, wo] {
            bail!(
                "max pool backward: gradient {:?} does not match output {:?}",
                l2.dims(),
                [d[0], d[1], ho, wo]
            );
        }
        let cfg = self.cfg;
        by_dtype!(s1, self.name(), |T| {
            let x = cpu_slice::<T>(s1, l1, "max pool input")?;
            let g = cpu_slice::<T>(s2, l2, "max pool gradient")?;
            let mut dx = vec![T::default(); planes * h * w];
            dx.par_chunks_mut((h * w).max(1)).enumerate().for_each_init(
                || (vec![0u32; ho * wo], Vec::new()),
                |(idx, best), (p, dxp)| {
                    argmax_plane(&x[p * h * w..(p + 1) * h * w], (h, w), cfg, idx, best);
                    for (&i, &gv) in idx.iter().zip(&g[p * ho * wo..(p + 1) * ho * wo]) {
                        dxp[i as usize] += gv;
                    }
                },
            );
            Ok((T::to_cpu_storage_owned(dx), l1.shape().clone()))
        })
    }
}
