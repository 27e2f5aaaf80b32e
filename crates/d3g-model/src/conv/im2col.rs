//! Column and patch matrices of a convolution: im2col (the forward's and the input
//! gradient's `(Cin·kh·kw, Ho·Wo)` matrix), its scatter-add col2im, and im2row (the kernel
//! gradient's `(Ho·Wo, kh·kw·Cin)` patch rows from a channels-last image).

use candle_core::WithDType;
use rayon::prelude::*;

use super::Geometry;
use crate::kernels::valid_outputs;

impl Geometry {
    /// Every kernel tap of one channel as `(row, dy, dx)`: its row among the channel's
    /// `kh·kw` rows of the column matrix and its dilated offset inside the window.
    fn taps(&self) -> impl Iterator<Item = (usize, usize, usize)> + '_ {
        let d = self.cfg.dilation;
        (0..self.kh)
            .flat_map(move |ki| (0..self.kw).map(move |kj| (ki * self.kw + kj, ki * d, kj * d)))
    }

    /// Fills the column matrix (K, N) of one image `x` (Cin, H, W), channels in parallel
    /// when `parallel`.
    pub(super) fn im2col<T: WithDType>(&self, x: &[T], col: &mut [T], parallel: bool) {
        let (hw, rows) = (self.h * self.w, self.kh * self.kw * self.n());
        if parallel {
            col.par_chunks_mut(rows)
                .zip(x.par_chunks(hw))
                .for_each(|(c, p)| im2col_plane(self, p, c));
        } else {
            col.chunks_mut(rows)
                .zip(x.chunks(hw))
                .for_each(|(c, p)| im2col_plane(self, p, c));
        }
    }

    /// The `kh·kw` rows of the column matrix that read one input channel `plane` (H, W).
    #[inline(always)]
    fn im2col_channel<T: WithDType>(&self, plane: &[T], col: &mut [T]) {
        let n = self.n();
        let (s, p) = (self.cfg.stride, self.cfg.padding as isize);
        for (row, oi, oj) in self.taps() {
            let dst = &mut col[row * n..(row + 1) * n];
            if s == 1 && self.wo == self.w && self.ho == self.h {
                self.shifted_plane(plane, oi as isize - p, oj as isize - p, dst);
                continue;
            }
            let off_x = oj as isize - p;
            let (lo, hi) = valid_outputs(off_x, s, self.w, self.wo);
            for oy in 0..self.ho {
                let line = &mut dst[oy * self.wo..(oy + 1) * self.wo];
                let iy = (oy * s) as isize + oi as isize - p;
                if iy < 0 || iy >= self.h as isize || lo == hi {
                    line.fill(T::zero());
                    continue;
                }
                let src = &plane[iy as usize * self.w..(iy as usize + 1) * self.w];
                line[..lo].fill(T::zero());
                line[hi..].fill(T::zero());
                let start = ((lo * s) as isize + off_x) as usize;
                if s == 1 {
                    line[lo..hi].copy_from_slice(&src[start..start + hi - lo]);
                } else {
                    copy_strided(&src[start..], s, &mut line[lo..hi]);
                }
            }
        }
    }

    /// One tap's row of the column matrix for a "same" stride-1 convolution (output and input
    /// planes equal in size): `dst[y·W + x] = plane[(y + dy)·W + x + dx]`, zero outside the
    /// plane. Row after row this is one shifted copy of the whole plane; only the columns
    /// that the shift carries across a row's end need zeroing afterwards (copied row by row,
    /// small maps spent most of im2col in per-row overhead).
    #[inline(always)]
    fn shifted_plane<T: WithDType>(&self, plane: &[T], dy: isize, dx: isize, dst: &mut [T]) {
        let (h, w) = (self.h as isize, self.w as isize);
        let hw = h * w;
        // Output rows whose source row lies inside the plane.
        let (y0, y1) = ((-dy).clamp(0, h), (h - dy).clamp(0, h));
        let (q0, q1) = (y0 * w, y1.max(y0) * w);
        let off = dy * w + dx;
        // The contiguous copy, clipped to the plane (what it leaves out is border). A shift
        // by more than the plane (a 3×3 tap on a 1-pixel side) copies nothing.
        let (a, b) = (q0.max(-off), q1.min(hw - off));
        if a >= b {
            dst.fill(T::zero());
            return;
        }
        dst[..a as usize].fill(T::zero());
        dst[a as usize..b as usize].copy_from_slice(&plane[(a + off) as usize..(b + off) as usize]);
        dst[b as usize..].fill(T::zero());
        // Columns whose source column `x + dx` lies outside the row.
        let (x0, x1) = ((-dx).clamp(0, w) as usize, (w - dx).clamp(0, w) as usize);
        let w = w as usize;
        for line in dst[q0 as usize..q1 as usize].chunks_exact_mut(w) {
            line[..x0].fill(T::zero());
            line[x1.max(x0)..].fill(T::zero());
        }
    }

    /// Fills the patch rows `(N, kh·kw·Cin)` of one image in channels-last layout `hwc`
    /// (H·W, Cin): row `oy·Wo + ox` holds the receptive field of that output, tap after tap
    /// (row-major in the window), each tap's `Cin` channels contiguous; zero in the padding.
    /// Output rows in parallel when `parallel`.
    pub(super) fn im2row<T: WithDType>(&self, hwc: &[T], rows: &mut [T], parallel: bool) {
        let (c, k) = (self.c_in, self.k());
        let (s, d, p) = (
            self.cfg.stride,
            self.cfg.dilation,
            self.cfg.padding as isize,
        );
        // With dilation 1 the taps of one kernel row are one contiguous run of the input row.
        let run = if d == 1 { self.kw } else { 1 };
        let line = |(oy, out): (usize, &mut [T])| {
            for (ox, row) in out.chunks_exact_mut(k).enumerate() {
                for ki in 0..self.kh {
                    let iy = (oy * s + ki * d) as isize - p;
                    let dst_row = &mut row[ki * self.kw * c..(ki + 1) * self.kw * c];
                    if iy < 0 || iy >= self.h as isize {
                        dst_row.fill(T::zero());
                        continue;
                    }
                    let src_row = &hwc[iy as usize * self.w * c..(iy as usize + 1) * self.w * c];
                    for kj in (0..self.kw).step_by(run) {
                        let dst = &mut dst_row[kj * c..(kj + run) * c];
                        // Input columns ix0 .. ix0 + run, clipped to the row.
                        let ix0 = (ox * s + kj * d) as isize - p;
                        let lo = (-ix0).clamp(0, run as isize) as usize;
                        let hi = (self.w as isize - ix0).clamp(lo as isize, run as isize) as usize;
                        dst[..lo * c].fill(T::zero());
                        dst[hi * c..].fill(T::zero());
                        if hi > lo {
                            let a = (ix0 + lo as isize) as usize * c;
                            dst[lo * c..hi * c].copy_from_slice(&src_row[a..a + (hi - lo) * c]);
                        }
                    }
                }
            }
        };
        let per_line = self.wo * k;
        if parallel {
            rows.par_chunks_mut(per_line).enumerate().for_each(line);
        } else {
            rows.chunks_mut(per_line).enumerate().for_each(line);
        }
    }

    /// Adds the column matrix (K, N) back into one image gradient `dx` (Cin, H, W),
    /// channels in parallel when `parallel`.
    pub(super) fn col2im<T: WithDType>(&self, col: &[T], dx: &mut [T], parallel: bool) {
        let (hw, rows) = (self.h * self.w, self.kh * self.kw * self.n());
        if parallel {
            dx.par_chunks_mut(hw)
                .zip(col.par_chunks(rows))
                .for_each(|(p, c)| self.col2im_channel(c, p));
        } else {
            dx.chunks_mut(hw)
                .zip(col.chunks(rows))
                .for_each(|(p, c)| self.col2im_channel(c, p));
        }
    }

    /// Scatter-adds one channel's `kh·kw` rows of the column matrix into `plane` (H, W).
    #[inline(always)]
    fn col2im_channel<T: WithDType>(&self, col: &[T], plane: &mut [T]) {
        let n = self.n();
        let (s, p) = (self.cfg.stride, self.cfg.padding as isize);
        for (row, oi, oj) in self.taps() {
            let src = &col[row * n..(row + 1) * n];
            let off_x = oj as isize - p;
            let (lo, hi) = valid_outputs(off_x, s, self.w, self.wo);
            if lo == hi {
                continue;
            }
            for oy in 0..self.ho {
                let iy = (oy * s) as isize + oi as isize - p;
                if iy < 0 || iy >= self.h as isize {
                    continue;
                }
                let line = &src[oy * self.wo..(oy + 1) * self.wo];
                let dst = &mut plane[iy as usize * self.w..(iy as usize + 1) * self.w];
                let start = ((lo * s) as isize + off_x) as usize;
                if s == 1 {
                    // Contiguous: a loop the compiler vectorises (`step_by` defeats it).
                    let dst = &mut dst[start..start + hi - lo];
                    dst.iter_mut()
                        .zip(&line[lo..hi])
                        .for_each(|(d, &v)| *d += v);
                } else {
                    add_strided(&line[lo..hi], s, &mut dst[start..]);
                }
            }
        }
    }
}

crate::kernels::multiversion!(
    /// [`Geometry::im2col_channel`], compiled for the path [`crate::isa`] names (one choice
    /// per channel: per copied row, the dispatch itself showed in profiles). col2im stays
    /// as compiled: its scatter-adds gained nothing measurable from wider vectors.
    fn im2col_plane = im2col_plane_body, (g: &Geometry, plane: &[T], col: &mut [T]) -> ());

#[inline(always)]
fn im2col_plane_body<T: WithDType>(g: &Geometry, plane: &[T], col: &mut [T]) {
    g.im2col_channel(plane, col)
}

/// `dst[j] = src[j·s]` for every `j < dst.len()` (`src` holds at least `(len − 1)·s + 1`);
/// stride 2 (every strided layer of a ResNet) as a constant, so that the loads vectorise.
#[inline(always)]
fn copy_strided<T: WithDType>(src: &[T], s: usize, dst: &mut [T]) {
    let Some(last) = dst.len().checked_sub(1) else {
        return;
    };
    let src = &src[..last * s + 1];
    if s == 2 {
        dst.iter_mut()
            .enumerate()
            .for_each(|(j, d)| *d = src[2 * j]);
    } else {
        dst.iter_mut()
            .enumerate()
            .for_each(|(j, d)| *d = src[s * j]);
    }
}

/// `dst[j·s] += src[j]` for every `j < src.len()` (`dst` holds at least `(len − 1)·s + 1`).
#[inline(always)]
fn add_strided<T: WithDType>(src: &[T], s: usize, dst: &mut [T]) {
    let Some(last) = src.len().checked_sub(1) else {
        return;
    };
    let dst = &mut dst[..last * s + 1];
    if s == 2 {
        src.iter().enumerate().for_each(|(j, &v)| dst[2 * j] += v);
    } else {
        src.iter().enumerate().for_each(|(j, &v)| dst[s * j] += v);
    }
}

/// `hwc (H·W, C) = chw (C, H·W)ᵀ`, in blocks of 32 positions (a block's `32·C` outputs stay
/// in cache while every channel writes into them); blocks in parallel when `parallel`.
pub(super) fn channels_last<T: WithDType>(chw: &[T], c: usize, hwc: &mut [T], parallel: bool) {
    const BLOCK: usize = 32;
    let hw = chw.len() / c;
    let block = |(bi, out): (usize, &mut [T])| {
        let (p0, len) = (bi * BLOCK, out.len() / c);
        for ci in 0..c {
            let src = &chw[ci * hw + p0..ci * hw + p0 + len];
            for (pi, &v) in src.iter().enumerate() {
                out[pi * c + ci] = v;
            }
        }
    };
    if parallel {
        hwc.par_chunks_mut(BLOCK * c).enumerate().for_each(block);
    } else {
        hwc.chunks_mut(BLOCK * c).enumerate().for_each(block);
    }
}
