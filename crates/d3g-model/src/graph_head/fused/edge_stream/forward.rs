//! The forward worker of the edge stream: each thread runs its rows chunk by chunk and
//! writes `e2`, the head sums and, when a gradient is needed, what the backward reads.

use std::mem::MaybeUninit;
use std::ops::Range;

use candle_core::{Result, WithDType};
use rayon::prelude::*;

use super::{
    assume_init, gemm, lock, partition, q_k, split_rows, uninit, write, Dims, EdgeStreamOp, Params,
    Saved, CHUNK, STATS,
};
use crate::fused::rows::{ln_row, sum};

/// `dst = residual + bias`, row by row (rows of `bias.len()`).
#[inline(always)]
fn residual_plus_bias<T: WithDType>(dst: &mut [T], residual: &[T], bias: &[T]) {
    let f = bias.len();
    for (d, r) in dst.chunks_exact_mut(f).zip(residual.chunks_exact(f)) {
        for c in 0..f {
            d[c] = r[c] + bias[c];
        }
    }
}

/// `y = norm(x)` row by row — layer norm with `(weight, bias)`, recording each row's mean
/// and `1/std` at `stats[row·STATS + at..]`, or the identity without layer norm.
#[inline(always)]
fn norm_rows<T: WithDType>(
    d: &Dims,
    x: &[T],
    (g, b): (&[T], &[T]),
    y: &mut [T],
    (stats, at): (&mut [T], usize),
) {
    if !d.layer_norm {
        y.copy_from_slice(x);
        return;
    }
    let f = d.f;
    let rows = x.chunks_exact(f).zip(y.chunks_exact_mut(f));
    for ((xr, yr), st) in rows.zip(stats.chunks_exact_mut(STATS)) {
        let (mean, rstd) = ln_row(xr, g, b, d.eps, yr);
        st[at] = mean;
        st[at + 1] = rstd;
    }
}

/// One worker's forward outputs (its row range of each).
struct FwdOut<'a, T> {
    rows: Range<usize>,
    e2: &'a mut [MaybeUninit<T>],
    sums: &'a mut [MaybeUninit<T>],
    saved: Option<[&'a mut [MaybeUninit<T>]; 6]>,
}

crate::kernels::multiversion!(fn forward_worker = forward_worker_body,
    (d: &Dims, pr: &Params<T>, e: &[T], qk: &[T], out: FwdOut<T>) -> ());

#[inline(always)]
fn forward_worker_body<T: WithDType>(d: &Dims, pr: &Params<T>, e: &[T], qk: &[T], out: FwdOut<T>) {
    let (f, h, z) = (d.f, d.hid, d.f / d.heads);
    let scale = T::from_f64(d.scale);
    let c = CHUNK.min(out.rows.len());
    let mut p = vec![T::zero(); c * f];
    let mut s = vec![T::zero(); c * f];
    let mut u = vec![T::zero(); c * f];
    let mut e1 = vec![T::zero(); c * f];
    let mut fh = vec![T::zero(); c * h];
    let mut v = vec![T::zero(); c * f];
    let mut e2 = vec![T::zero(); c * f];
    let mut sums = vec![T::zero(); c * d.heads];
    let mut stats = vec![T::zero(); c * STATS];
    let FwdOut {
        rows,
        e2: e2_out,
        sums: sums_out,
        mut saved,
    } = out;
    let mut start = rows.start;
    while start < rows.end {
        let end = (start + CHUNK).min(rows.end);
        let m = end - start;
        let (lo, hi) = (start - rows.start, end - rows.start);
        let ec = &e[start * f..end * f];
        let (p, s, u, e1, fh, v, e2, sums, stats) = (
            &mut p[..m * f],
            &mut s[..m * f],
            &mut u[..m * f],
            &mut e1[..m * f],
            &mut fh[..m * h],
            &mut v[..m * f],
            &mut e2[..m * f],
            &mut sums[..m * d.heads],
            &mut stats[..m * STATS],
        );
        gemm((m, f, f), p, f, false, (ec, f, 1), (pr.w_e, 1, f));
        for t in 0..m {
            let (qi, kj) = q_k(qk, d, start + t);
            let (pt, st) = (&p[t * f..(t + 1) * f], &mut s[t * f..(t + 1) * f]);
            let (qi, kj, pt) = (&qi[..f], &kj[..f], &pt[..f]);
            for c in 0..f {
                st[c] = scale * qi[c] * kj[c] * pt[c];
            }
            for (hd, out) in sums[t * d.heads..(t + 1) * d.heads].iter_mut().enumerate() {
                *out = T::from_f64(sum(&st[hd * z..(hd + 1) * z]));
            }
        }
        residual_plus_bias(u, ec, pr.b_o);
        gemm((m, f, f), u, f, true, (s, f, 1), (pr.w_o, 1, f));
        norm_rows(d, u, (pr.g1, pr.be1), e1, (stats, 0));
        fh.chunks_mut(h).for_each(|row| row.copy_from_slice(pr.b1));
        gemm((m, h, f), fh, h, true, (e1, f, 1), (pr.w1, 1, f));
        fh.iter_mut().for_each(|x| {
            if *x < T::zero() {
                *x = T::zero()
            }
        });
        residual_plus_bias(v, e1, pr.b2);
        gemm((m, f, h), v, f, true, (fh, h, 1), (pr.w2, 1, h));
        norm_rows(d, v, (pr.g2, pr.be2), e2, (stats, 2));
        write(&mut e2_out[lo * f..hi * f], e2);
        write(&mut sums_out[lo * d.heads..hi * d.heads], sums);
        if let Some([sp, ss, su, sf, sv, sst]) = saved.as_mut() {
            write(&mut sst[lo * STATS..hi * STATS], stats);
            write(&mut sp[lo * f..hi * f], p);
            write(&mut ss[lo * f..hi * f], s);
            write(&mut su[lo * f..hi * f], u);
            write(&mut sf[lo * h..hi * h], fh);
            write(&mut sv[lo * f..hi * f], v);
        }
        start = end;
    }
}

impl EdgeStreamOp {
    /// Runs the forward workers; returns the head sums and leaves `e2` (and what the
    /// backward reads) in the shared state.
    pub(super) fn fwd<T: WithDType>(&self, e: &[T], qk: &[T], params: &[T]) -> Result<Vec<T>> {
        let d = &self.d;
        let (m, f, h) = (d.rows(), d.f, d.hid);
        let parts = partition(m);
        let mut e2 = uninit::<T>(m * f);
        let mut sums = uninit::<T>(m * d.heads);
        let mut saved: Option<[Vec<MaybeUninit<T>>; 6]> = self.save.then(|| {
            [
                uninit(m * f),
                uninit(m * f),
                uninit(m * f),
                uninit(m * h),
                uninit(m * f),
                uninit(m * STATS),
            ]
        });
        {
            let pr = Params::new(params, &self.layout);
            let e2p = split_rows(&mut e2, f, &parts);
            let sump = split_rows(&mut sums, d.heads, &parts);
            // Per part, its rows of each saved buffer (widths in the order of `saved`).
            let widths = [f, f, f, h, f, STATS];
            let mut savedp: Vec<Option<[&mut [MaybeUninit<T>]; 6]>> = match saved.as_mut() {
                Some(bufs) => {
                    let mut by_buf: Vec<_> = bufs
                        .iter_mut()
                        .zip(widths)
                        .map(|(buf, w)| split_rows(buf, w, &parts).into_iter())
                        .collect();
                    (0..parts.len())
                        .map(|_| {
                            Some(std::array::from_fn(|i| {
                                by_buf[i].next().expect("one slice per part")
                            }))
                        })
                        .collect()
                }
                None => (0..parts.len()).map(|_| None).collect(),
            };
            let outs: Vec<FwdOut<T>> = parts
                .iter()
                .cloned()
                .zip(e2p)
                .zip(sump)
                .zip(savedp.drain(..))
                .map(|(((rows, e2), sums), saved)| FwdOut {
                    rows,
                    e2,
                    sums,
                    saved,
                })
                .collect();
            outs.into_par_iter()
                .for_each(|o| forward_worker(d, &pr, e, qk, o));
        }
        // SAFETY: the parts cover every row, and each worker wrote all of its rows of
        // every output.
        let (e2, sums) = unsafe { (assume_init(e2), assume_init(sums)) };
        let mut st = lock(&self.state)?;
        st.edges = Some(T::to_cpu_storage_owned(e2));
        st.saved = saved.map(|[p, s, u, f, v, stats]| {
            // SAFETY: as above.
            unsafe {
                Saved {
                    p: T::to_cpu_storage_owned(assume_init(p)),
                    s: T::to_cpu_storage_owned(assume_init(s)),
                    u: T::to_cpu_storage_owned(assume_init(u)),
                    f: T::to_cpu_storage_owned(assume_init(f)),
                    v: T::to_cpu_storage_owned(assume_init(v)),
                    stats: T::to_cpu_storage_owned(assume_init(stats)),
                }
            }
        });
        Ok(sums)
    }
}
