//! The CPU kernel of ROIAlign's pooling: the [`SampleTable`] applied to the features in one
//! pass per ROI, with a hand-written backward; no `(samples, C)` intermediate is stored.
//!
//! - The table is regrouped by output bin (a stable counting sort, so every bin keeps the
//!   table's order of its entries) and the features are transposed to `(N, H·W, C)`.
//! - Forward: one rayon task per ROI. It sums, bin by bin, `weight × features[pixel]` over
//!   the bin's entries into a `(ph·pw, C)` buffer (contiguous channel rows), then writes
//!   that ROI's `(C, ph, pw)` block of the output.
//! - Backward (the feature gradient): the output gradient is transposed to
//!   `(K, ph·pw, C)` and the entries regrouped by image (stable again). One task per
//!   (image, block of [`CHANNEL_BLOCK`] channels) owns that part of the gradient and adds
//!   `weight × grad[bin]` in the table's order, so each gradient element is written by one
//!   task in a fixed order: the results do not depend on the thread count.
//!
//! The sums run in the order of candle's `index_select` / `index_add` formulation
//! ([`pool_composed`](super::pool_composed)), entry by entry from zero, so the two agree to
//! the bit up to the grouping of the table (a table in bin order, as
//! [`SampleTable::build`] makes it, is not reordered at all).
//!
//! The two hot loops are compiled for the instruction-set path of [`d3g_model::isa`];
//! without reassociation or FMA contraction every path gives the same bits.

use std::sync::Arc;

use candle_core::{
    bail, CpuStorage, CustomOp1, DType, Layout, Result as CandleResult, Shape, Storage, Tensor,
    WithDType,
};
use d3g_model::isa::{self, Isa};
use rayon::prelude::*;

use super::SampleTable;
use crate::error::{RcnnError, Result};

/// Channels per backward task.
const CHANNEL_BLOCK: usize = 64;
/// Destination rows per task of [`transpose`].
const TILE: usize = 64;

/// Whether the kernel takes `input`: a CPU tensor of f32 or f64.
pub(super) fn runs(input: &Tensor) -> bool {
    input.device().is_cpu() && matches!(input.dtype(), DType::F32 | DType::F64)
}

/// The sizes of a call and the table grouped by output row.
#[derive(Debug)]
struct Plan {
    n: usize,
    c: usize,
    hw: usize,
    k: usize,
    output_size: (usize, usize),
    /// Entries of output row `r` (`(roi·ph + i)·pw + j`): `start[r]..start[r + 1]`.
    start: Vec<usize>,
    /// Flat pixel `(b·H + y)·W + x` of each entry, by row.
    pix: Vec<u32>,
    /// Weight of each entry, by row.
    weight: Vec<f64>,
}

/// One entry of the backward pass: pixel within its image, output row, weight.
#[derive(Debug, Clone, Copy)]
struct BwdEntry {
    pix: u32,
    row: u32,
    weight: f64,
}

impl Plan {
    /// Checks `table` against the sizes and groups it by output row.
    fn new(
        table: &SampleTable,
        (n, c, h, w): (usize, usize, usize, usize),
        k: usize,
        output_size: (usize, usize),
    ) -> Result<Self> {
        let len = table.index.len();
        if table.bin.len() != len || table.weight.len() != len {
            return Err(RcnnError::Param(format!(
                "sample table of {len} indices, {} bins, {} weights",
                table.bin.len(),
                table.weight.len()
            )));
        }
        let pixels = n * h * w;
        let rows = k * output_size.0 * output_size.1;
        if let Some(&p) = table.index.iter().find(|&&p| p as usize >= pixels) {
            return Err(RcnnError::Param(format!(
                "sample table pixel {p} on a map of {pixels} pixels"
            )));
        }
        if let Some(&r) = table.bin.iter().find(|&&r| r as usize >= rows) {
            return Err(RcnnError::Param(format!(
                "sample table bin {r} of {rows} output bins"
            )));
        }
        let mut start = vec![0usize; rows + 1];
        for &r in &table.bin {
            start[r as usize + 1] += 1;
        }
        for r in 0..rows {
            start[r + 1] += start[r];
        }
        let sorted = table.bin.windows(2).all(|p| p[0] <= p[1]);
        let (pix, weight) = if sorted {
            (table.index.clone(), table.weight.clone())
        } else {
            let mut next = start.clone();
            let mut pix = vec![0u32; len];
            let mut weight = vec![0f64; len];
            for ((&p, &r), &wt) in table.index.iter().zip(&table.bin).zip(&table.weight) {
                let at = &mut next[r as usize];
                pix[*at] = p;
                weight[*at] = wt;
                *at += 1;
            }
            (pix, weight)
        };
        Ok(Self {
            n,
            c,
            hw: h * w,
            k,
            output_size,
            start,
            pix,
            weight,
        })
    }

    fn bins(&self) -> usize {
        self.output_size.0 * self.output_size.1
    }

    /// The entries grouped by image (in row order within an image) and each image's range.
    fn by_image(&self) -> (Vec<usize>, Vec<BwdEntry>) {
        let mut start = vec![0usize; self.n + 1];
        for &p in &self.pix {
            start[p as usize / self.hw + 1] += 1;
        }
        for b in 0..self.n {
            start[b + 1] += start[b];
        }
        let mut next = start.clone();
        let blank = BwdEntry {
            pix: 0,
            row: 0,
            weight: 0.0,
        };
        let mut entries = vec![blank; self.pix.len()];
        for r in 0..self.start.len() - 1 {
            for e in self.start[r]..self.start[r + 1] {
                let p = self.pix[e] as usize;
                let b = p / self.hw;
                entries[next[b]] = BwdEntry {
                    pix: (p % self.hw) as u32,
                    row: r as u32,
                    weight: self.weight[e],
                };
                next[b] += 1;
            }
        }
        (start, entries)
    }
}

/// Defines `fn $name<T: WithDType>(args) -> ret` running `$body` compiled for the path that
/// [`isa::active`] names (`$body` should be `#[inline(always)]`).
macro_rules! multiversion {
    ($(#[$meta:meta])* fn $name:ident = $body:ident, ($($arg:ident: $ty:ty),* $(,)?)) => {
        $(#[$meta])*
        fn $name<T: WithDType>($($arg: $ty),*) {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f,avx512vl,avx512dq,avx2,fma")]
                unsafe fn avx512<T: WithDType>($($arg: $ty),*) {
                    $body($($arg),*)
                }
                #[target_feature(enable = "avx2,fma")]
                unsafe fn avx2<T: WithDType>($($arg: $ty),*) {
                    $body($($arg),*)
                }
                match isa::active() {
                    // SAFETY: `active` names only paths whose features the CPU has.
                    Isa::Avx512 => return unsafe { avx512($($arg),*) },
                    // SAFETY: as above.
                    Isa::Avx2 => return unsafe { avx2($($arg),*) },
                    Isa::Baseline => {}
                }
            }
            $body($($arg),*)
        }
    };
}

multiversion!(
    /// ROI `roi`'s `(C, ph·pw)` output block `dst` from the `(N·H·W, C)` features `xt`.
    fn fwd_roi = fwd_roi_body,
    (plan: &Plan, xt: &[T], roi: usize, acc: &mut [T], dst: &mut [T]));

#[inline(always)]
fn fwd_roi_body<T: WithDType>(plan: &Plan, xt: &[T], roi: usize, acc: &mut [T], dst: &mut [T]) {
    let (c, bins) = (plan.c, plan.bins());
    acc.fill(T::zero());
    for (bin, a) in acc.chunks_exact_mut(c).enumerate() {
        let r = roi * bins + bin;
        for e in plan.start[r]..plan.start[r + 1] {
            let p = plan.pix[e] as usize;
            let wt = T::from_f64(plan.weight[e]);
            for (o, &v) in a.iter_mut().zip(&xt[p * c..(p + 1) * c]) {
                *o += v * wt;
            }
        }
    }
    for (ch, d) in dst.chunks_exact_mut(bins).enumerate() {
        for (bin, o) in d.iter_mut().enumerate() {
            *o = acc[bin * c + ch];
        }
    }
}

multiversion!(
    /// The gradient block `dst` (`cb` channels from `c0`, `(cb, hw)`; `sizes` is `(C, hw, c0)`)
    /// of one image from its `entries` and the `(K·ph·pw, C)` output gradient `gt`; `buf` holds `hw·cb`.
    fn bwd_block = bwd_block_body,
    (entries: &[BwdEntry], gt: &[T], sizes: (usize, usize, usize), buf: &mut [T], dst: &mut [T]));

#[inline(always)]
fn bwd_block_body<T: WithDType>(
    entries: &[BwdEntry],
    gt: &[T],
    sizes: (usize, usize, usize),
    buf: &mut [T],
    dst: &mut [T],
) {
    let (c, hw, c0) = sizes;
    let cb = dst.len() / hw;
    buf.fill(T::zero());
    for e in entries {
        let (p, r) = (e.pix as usize, e.row as usize);
        let wt = T::from_f64(e.weight);
        let src = &gt[r * c + c0..r * c + c0 + cb];
        for (o, &g) in buf[p * cb..(p + 1) * cb].iter_mut().zip(src) {
            *o += g * wt;
        }
    }
    for (ch, d) in dst.chunks_exact_mut(hw).enumerate() {
        for (p, o) in d.iter_mut().enumerate() {
            *o = buf[p * cb + ch];
        }
    }
}

/// The `batch` matrices `(rows, cols)` of `src` transposed: `(batch, cols, rows)`.
fn transpose<T: WithDType>(src: &[T], rows: usize, cols: usize) -> Vec<T> {
    let mut dst = vec![T::zero(); src.len()];
    let m = rows * cols;
    if m == 0 {
        return dst;
    }
    dst.par_chunks_mut(m)
        .zip(src.par_chunks(m))
        .for_each(|(d, s)| {
            d.par_chunks_mut(TILE * rows)
                .enumerate()
                .for_each(|(t, dt)| {
                    let (j0, nj) = (t * TILE, dt.len() / rows);
                    for i in 0..rows {
                        let row = &s[i * cols + j0..i * cols + j0 + nj];
                        for (jj, &v) in row.iter().enumerate() {
                            dt[jj * rows + i] = v;
                        }
                    }
                });
        });
    dst
}

/// The pooled `(K, C, ph, pw)` values from the `(N, C, H, W)` features `x`.
fn forward<T: WithDType>(plan: &Plan, x: &[T]) -> Vec<T> {
    let (c, bins) = (plan.c, plan.bins());
    let xt = transpose(x, c, plan.hw);
    let mut out = vec![T::zero(); plan.k * c * bins];
    out.par_chunks_mut(c * bins).enumerate().for_each_init(
        || vec![T::zero(); bins * c],
        |acc, (roi, dst)| fwd_roi(plan, &xt, roi, acc, dst),
    );
    out
}

/// The `(N, C, H, W)` feature gradient from the `(K, C, ph, pw)` output gradient `g`.
fn backward<T: WithDType>(plan: &Plan, g: &[T]) -> Vec<T> {
    let (c, hw) = (plan.c, plan.hw);
    let gt = transpose(g, c, plan.bins());
    let (start, entries) = plan.by_image();
    let mut gin = vec![T::zero(); plan.n * c * hw];
    gin.par_chunks_mut(c * hw).enumerate().for_each(|(b, img)| {
        let ents = &entries[start[b]..start[b + 1]];
        if ents.is_empty() {
            return;
        }
        img.par_chunks_mut(CHANNEL_BLOCK * hw)
            .enumerate()
            .for_each(|(blk, dst)| {
                let mut buf = vec![T::zero(); dst.len()];
                bwd_block(ents, &gt, (c, hw, blk * CHANNEL_BLOCK), &mut buf, dst);
            });
    });
    gin
}

/// The contiguous slice of `T` of a CPU storage.
fn slice<'a, T: WithDType>(s: &'a CpuStorage, l: &Layout) -> CandleResult<&'a [T]> {
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&s.as_slice::<T>()?[a..b]),
        None => bail!("roi_align kernel: expected a contiguous tensor"),
    }
}

/// The op on the `(N, C, H, W)` features (contiguous, f32 or f64) → `(K, C, ph, pw)`.
#[derive(Debug, Clone)]
struct PoolOp(Arc<Plan>);

impl PoolOp {
    fn bwd_t<T: WithDType>(&self, arg: &Tensor, grad: &Tensor) -> CandleResult<Tensor> {
        let (storage, layout) = grad.storage_and_layout();
        let Storage::Cpu(cpu) = &*storage else {
            bail!("roi_align kernel: the gradient is not on the CPU")
        };
        let gin = backward(&self.0, slice::<T>(cpu, layout)?);
        drop(storage);
        Tensor::from_vec(gin, arg.shape(), arg.device())
    }
}

impl CustomOp1 for PoolOp {
    fn name(&self) -> &'static str {
        "roi-align-pool"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> CandleResult<(CpuStorage, Shape)> {
        let out = match s {
            CpuStorage::F32(_) => f32::to_cpu_storage_owned(forward(&self.0, slice(s, l)?)),
            CpuStorage::F64(_) => f64::to_cpu_storage_owned(forward(&self.0, slice(s, l)?)),
            _ => bail!("roi_align kernel: f32 or f64 features only"),
        };
        let (ph, pw) = self.0.output_size;
        Ok((out, Shape::from((self.0.k, self.0.c, ph, pw))))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad: &Tensor) -> CandleResult<Option<Tensor>> {
        let grad = grad.contiguous()?;
        let g = match arg.dtype() {
            DType::F32 => self.bwd_t::<f32>(arg, &grad)?,
            DType::F64 => self.bwd_t::<f64>(arg, &grad)?,
            d => bail!("roi_align kernel: unsupported dtype {d:?}"),
        };
        Ok(Some(g))
    }
}

/// [`pool`](super::pool) by the kernel: `input` `(N, C, H, W)` on the CPU in f32 or f64.
pub(super) fn pool(
    input: &Tensor,
    table: &SampleTable,
    k: usize,
    output_size: (usize, usize),
) -> Result<Tensor> {
    let (n, c, h, w) = input.dims4()?;
    let plan = Plan::new(table, (n, c, h, w), k, output_size)?;
    if table.index.is_empty() || c == 0 {
        let (ph, pw) = output_size;
        return Ok(Tensor::zeros(
            (k, c, ph, pw),
            input.dtype(),
            input.device(),
        )?);
    }
    Ok(input.contiguous()?.apply_op1(PoolOp(Arc::new(plan)))?)
}
