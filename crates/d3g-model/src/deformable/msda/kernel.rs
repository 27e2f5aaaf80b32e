//! The CPU kernel of the MSDA core: bilinear sampling and accumulation in one pass over the
//! samples, with a hand-written backward; no gathered table is stored.
//!
//! - Forward: rayon tasks own disjoint runs of output rows `(b, q)`; each row `(M·Dh)` sums
//!   its heads' samples in the fixed order level, point, corner.
//! - Backward: one task per `(b, m, l)`. It owns the value rows of head `m` on level `l` of
//!   image `b` (every value-gradient contribution lands in exactly one task, added in the
//!   order query, point, corner) and the location and weight gradients of its samples,
//!   each written once. The results therefore do not depend on the thread count, and no
//!   add races with another.
//!
//! The loops are plain Rust compiled per instruction-set path ([`crate::isa`]); without
//! reassociation or FMA contraction every path gives the same bits.

use candle_core::{CpuStorage, CustomOp3, Layout, Result, Shape, Tensor, WithDType};
use rayon::prelude::*;

use super::{CoreDims, Levels};
use crate::kernels::{by_dtype, cpu_slice, multiversion, with_slices};

/// Output rows `(b, q)` per forward task.
const ROWS_PER_TASK: usize = 16;

/// The geometry a kernel call needs: sizes and levels.
#[derive(Debug, Clone)]
pub(super) struct Geometry {
    dims: CoreDims,
    /// `(H_l, W_l, start_l)` per level.
    levels: Vec<(usize, usize, usize)>,
}

impl Geometry {
    pub(super) fn new(dims: CoreDims, levels: &Levels) -> Self {
        let levels = levels
            .shapes()
            .iter()
            .zip(levels.starts())
            .map(|(&(h, w), &s)| (h, w, s))
            .collect();
        Self { dims, levels }
    }
}

/// One bilinear sample: the level positions of its four corners (`(x0, y0)`, `(x0+1, y0)`,
/// `(x0, y0+1)`, `(x0+1, y0+1)`; `None` outside the level) and the fractions `fx`, `fy`.
/// `None` as a whole for a non-finite location.
struct Sample<T> {
    pos: [Option<usize>; 4],
    fx: T,
    fy: T,
}

impl<T: WithDType> Sample<T> {
    /// Where `(lx, ly)` (normalised, x first) falls on a level of `h × w`:
    /// `x = lx·w − 0.5`, `y = ly·h − 0.5`, in `T`'s precision.
    #[inline(always)]
    fn at(lx: T, ly: T, h: usize, w: usize) -> Option<Self> {
        let half = T::from_f64(0.5);
        let x = lx * T::from_f64(w as f64) - half;
        let y = ly * T::from_f64(h as f64) - half;
        let (xf, yf) = (x.to_f64(), y.to_f64());
        if !(xf.is_finite() && yf.is_finite()) {
            return None;
        }
        // Floors of a T are Ts, so these round trips are exact.
        let (x0f, y0f) = (xf.floor(), yf.floor());
        let (fx, fy) = (x - T::from_f64(x0f), y - T::from_f64(y0f));
        // Saturating casts: far-away samples stay far away.
        let (x0, y0) = (x0f as i64, y0f as i64);
        let (w, h) = (w as i64, h as i64);
        let mut pos = [None; 4];
        for (c, slot) in pos.iter_mut().enumerate() {
            let (cx, cy) = (
                x0.saturating_add((c & 1) as i64),
                y0.saturating_add((c >> 1) as i64),
            );
            if (0..w).contains(&cx) && (0..h).contains(&cy) {
                *slot = Some((cy * w + cx) as usize);
            }
        }
        Some(Self { pos, fx, fy })
    }

    /// The bilinear weights of the four corners.
    #[inline(always)]
    fn weights(&self) -> [T; 4] {
        let (gx, gy) = (T::one() - self.fx, T::one() - self.fy);
        [gx * gy, self.fx * gy, gx * self.fy, self.fx * self.fy]
    }
}

/// The op: `value (B, S, M, Dh)`, `loc (B, Lq, M, L, P, 2)`, `attw (B, Lq, M, L, P)`, all
/// contiguous and of one dtype, → `(B, Lq, M·Dh)`.
#[derive(Debug, Clone)]
pub(super) struct MsdaOp(pub(super) Geometry);

multiversion!(
    /// Output rows `first..` of the core (as many as `out` holds rows of `M·Dh`).
    fn fwd_rows = fwd_rows_body,
    (geo: &Geometry, value: &[T], loc: &[T], attw: &[T], first: usize, out: &mut [T]) -> ());

#[inline(always)]
fn fwd_rows_body<T: WithDType>(
    geo: &Geometry,
    value: &[T],
    loc: &[T],
    attw: &[T],
    first: usize,
    out: &mut [T],
) {
    let CoreDims {
        s, m, dh, lq, l, p, ..
    } = geo.dims;
    let nan = T::from_f64(f64::NAN);
    for (r, row) in out.chunks_exact_mut(m * dh).enumerate() {
        let bq = first + r;
        let b = bq / lq;
        for (mi, acc) in row.chunks_exact_mut(dh).enumerate() {
            for (li, &(h, w, start)) in geo.levels.iter().enumerate() {
                let base = b * s + start;
                for pi in 0..p {
                    let i = ((bq * m + mi) * l + li) * p + pi;
                    let a = attw[i];
                    let Some(smp) = Sample::at(loc[2 * i], loc[2 * i + 1], h, w) else {
                        acc.iter_mut().for_each(|o| *o += nan);
                        continue;
                    };
                    for (pos, wc) in smp.pos.iter().zip(smp.weights()) {
                        let Some(pos) = *pos else { continue };
                        let coef = wc * a;
                        let at = ((base + pos) * m + mi) * dh;
                        for (o, &v) in acc.iter_mut().zip(&value[at..at + dh]) {
                            *o += coef * v;
                        }
                    }
                }
            }
        }
    }
}

/// What one backward task `(b, m, l)` computes: the value gradient of its level's rows
/// (`H_l·W_l·Dh`, empty unless asked for) and the location (`Lq·P·2`) and weight (`Lq·P`)
/// gradients of its samples.
struct TaskGrads<T> {
    value: Vec<T>,
    loc: Vec<T>,
    attw: Vec<T>,
}

multiversion!(
    /// The backward task `(b, mi, li)` ([`TaskGrads`]).
    fn bwd_task = bwd_task_body,
    (geo: &Geometry, value: &[T], loc: &[T], attw: &[T], grad: &[T], task: (usize, usize, usize), want_value: bool) -> TaskGrads<T>);

#[inline(always)]
fn bwd_task_body<T: WithDType>(
    geo: &Geometry,
    value: &[T],
    loc: &[T],
    attw: &[T],
    grad: &[T],
    (b, mi, li): (usize, usize, usize),
    want_value: bool,
) -> TaskGrads<T> {
    let CoreDims {
        s, m, dh, lq, l, p, ..
    } = geo.dims;
    let (h, w, start) = geo.levels[li];
    let (wt, ht) = (T::from_f64(w as f64), T::from_f64(h as f64));
    let nan = T::from_f64(f64::NAN);
    let base = b * s + start;
    let mut out = TaskGrads {
        value: vec![T::zero(); if want_value { h * w * dh } else { 0 }],
        loc: vec![T::zero(); lq * p * 2],
        attw: vec![T::zero(); lq * p],
    };
    for q in 0..lq {
        let g_at = ((b * lq + q) * m + mi) * dh;
        let g = &grad[g_at..g_at + dh];
        for pi in 0..p {
            let i = (((b * lq + q) * m + mi) * l + li) * p + pi;
            let j = q * p + pi;
            let a = attw[i];
            let Some(smp) = Sample::at(loc[2 * i], loc[2 * i + 1], h, w) else {
                out.attw[j] = nan;
                out.loc[2 * j] = nan;
                out.loc[2 * j + 1] = nan;
                continue;
            };
            let wc = smp.weights();
            // g · V at each corner (0 outside the level).
            let mut dots = [T::zero(); 4];
            for (c, pos) in smp.pos.iter().enumerate() {
                let Some(pos) = *pos else { continue };
                let at = ((base + pos) * m + mi) * dh;
                dots[c] = dot(g, &value[at..at + dh]);
                if want_value {
                    let coef = wc[c] * a;
                    let dst = &mut out.value[pos * dh..(pos + 1) * dh];
                    for (o, &gd) in dst.iter_mut().zip(g) {
                        *o += coef * gd;
                    }
                }
            }
            let (fx, fy) = (smp.fx, smp.fy);
            let (gx, gy) = (T::one() - fx, T::one() - fy);
            out.attw[j] = wc[0] * dots[0] + wc[1] * dots[1] + wc[2] * dots[2] + wc[3] * dots[3];
            let dfx = gy * (dots[1] - dots[0]) + fy * (dots[3] - dots[2]);
            let dfy = gx * (dots[2] - dots[0]) + fx * (dots[3] - dots[1]);
            out.loc[2 * j] = dfx * a * wt;
            out.loc[2 * j + 1] = dfy * a * ht;
        }
    }
    out
}

/// Independent partial sums in [`dot`].
const LANES: usize = 8;

/// `Σ a_i·b_i` in a fixed order that does not depend on the instruction set: lane `k` sums
/// the products `i ≡ k (mod 8)` in order, the lanes are added pairwise, then the tail. Eight
/// independent chains instead of one (the compiler may not reassociate a single running sum,
/// whose add latency would bound the backward pass).
#[inline(always)]
fn dot<T: WithDType>(a: &[T], b: &[T]) -> T {
    let mut lanes = [T::zero(); LANES];
    let (ca, cb) = (a.chunks_exact(LANES), b.chunks_exact(LANES));
    let tail: T = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .fold(T::zero(), |s, (&x, &y)| s + x * y);
    for (xa, xb) in ca.zip(cb) {
        for k in 0..LANES {
            lanes[k] += xa[k] * xb[k];
        }
    }
    let [l0, l1, l2, l3, l4, l5, l6, l7] = lanes;
    (((l0 + l1) + (l2 + l3)) + ((l4 + l5) + (l6 + l7))) + tail
}

/// The forward pass on slices.
fn forward<T: WithDType>(geo: &Geometry, value: &[T], loc: &[T], attw: &[T]) -> Vec<T> {
    let CoreDims { b, m, dh, lq, .. } = geo.dims;
    let row = m * dh;
    let mut out = vec![T::zero(); b * lq * row];
    if row == 0 {
        return out;
    }
    out.par_chunks_mut(row * ROWS_PER_TASK)
        .enumerate()
        .for_each(|(t, chunk)| fwd_rows(geo, value, loc, attw, t * ROWS_PER_TASK, chunk));
    out
}

/// Gradients (value, loc, attw) on slices; the value gradient only if `want_value`.
fn backward<T: WithDType>(
    geo: &Geometry,
    [value, loc, attw, grad]: [&[T]; 4],
    want_value: bool,
) -> (Option<Vec<T>>, Vec<T>, Vec<T>) {
    let CoreDims {
        b,
        s,
        m,
        dh,
        lq,
        l,
        p,
    } = geo.dims;
    let tasks: Vec<TaskGrads<T>> = (0..b * m * l)
        .into_par_iter()
        .map(|t| {
            let task = (t / (m * l), (t / l) % m, t % l);
            bwd_task(geo, value, loc, attw, grad, task, want_value)
        })
        .collect();
    let mut g_value = vec![T::zero(); if want_value { b * s * m * dh } else { 0 }];
    let mut g_loc = vec![T::zero(); loc.len()];
    let mut g_attw = vec![T::zero(); attw.len()];
    for (t, tg) in tasks.iter().enumerate() {
        let (bi, mi, li) = (t / (m * l), (t / l) % m, t % l);
        let (h, w, start) = geo.levels[li];
        if want_value {
            for pos in 0..h * w {
                let at = ((bi * s + start + pos) * m + mi) * dh;
                g_value[at..at + dh].copy_from_slice(&tg.value[pos * dh..(pos + 1) * dh]);
            }
        }
        for q in 0..lq {
            for pi in 0..p {
                let i = (((bi * lq + q) * m + mi) * l + li) * p + pi;
                let j = q * p + pi;
                g_attw[i] = tg.attw[j];
                g_loc[2 * i] = tg.loc[2 * j];
                g_loc[2 * i + 1] = tg.loc[2 * j + 1];
            }
        }
    }
    (want_value.then_some(g_value), g_loc, g_attw)
}

impl MsdaOp {
    #[allow(clippy::type_complexity)]
    fn bwd_t<T: WithDType>(
        &self,
        value: &Tensor,
        loc: &Tensor,
        attw: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let want_value = value.track_op();
        let (gv, gl, ga) = with_slices::<T, _>(&[value, loc, attw, grad], |s| {
            Ok(backward(&self.0, [s[0], s[1], s[2], s[3]], want_value))
        })?;
        let dev = value.device();
        let gv = gv
            .map(|v| Tensor::from_vec(v, value.shape(), dev))
            .transpose()?;
        let gl = loc
            .track_op()
            .then(|| Tensor::from_vec(gl, loc.shape(), dev))
            .transpose()?;
        let ga = attw
            .track_op()
            .then(|| Tensor::from_vec(ga, attw.shape(), dev))
            .transpose()?;
        Ok((gv, gl, ga))
    }
}

impl CustomOp3 for MsdaOp {
    fn name(&self) -> &'static str {
        "ms-deform-attn"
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
        let what = "ms_deform_attn input";
        let out = by_dtype!(s1, "ms_deform_attn", |T| {
            T::to_cpu_storage_owned(forward::<T>(
                &self.0,
                cpu_slice(s1, l1, what)?,
                cpu_slice(s2, l2, what)?,
                cpu_slice(s3, l3, what)?,
            ))
        });
        let CoreDims { b, m, dh, lq, .. } = self.0.dims;
        Ok((out, Shape::from((b, lq, m * dh))))
    }

    fn bwd(
        &self,
        value: &Tensor,
        loc: &Tensor,
        attw: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let grad = grad.contiguous()?;
        by_dtype!(dtype value.dtype(), "ms_deform_attn", |T| self
            .bwd_t::<T>(value, loc, attw, &grad))
    }
}
