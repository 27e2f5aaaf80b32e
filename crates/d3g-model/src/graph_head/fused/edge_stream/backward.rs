//! The backward worker of the edge stream: each thread takes its rows chunk by chunk and
//! runs the forward's steps in reverse, recomputing `e1` from the saved `u` and the norm
//! statistics; its parameter and `[dq | dk]` gradients are summed over the threads at the
//! end.

use std::mem::MaybeUninit;
use std::ops::Range;

use candle_core::{bail, Result, Tensor, WithDType};
use rayon::prelude::*;

use super::{
    assume_init, edge_nodes, gemm, lock, partition, q_k, split_rows, uninit, write, Dims,
    EdgeStreamOp, ParamLayout, Params, Saved, CHUNK, STATS,
};
use crate::fused::rows::{ln_apply, ln_row_bwd};
use crate::fused::with_slices;

impl EdgeStreamOp {
    /// The gradients of `(e, [q | k], params)` from the head sums' gradient and the `e2`
    /// gradient that [`super::TakeEdges`] left.
    #[allow(clippy::type_complexity)]
    pub(super) fn bwd_t<T: WithDType>(
        &self,
        e: &Tensor,
        qk: &Tensor,
        params: &Tensor,
        sums_grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let d = self.d;
        let (m, f) = (d.rows(), d.f);
        let (want_e, want_qk, want_p) = (e.track_op(), qk.track_op(), params.track_op());
        let st = lock(&self.state)?;
        let Some(saved) = st.saved.as_ref() else {
            bail!("edge_stream: backward without saved intermediates")
        };
        let edges_grad = st.edges_grad.as_ref().map(|g| g.contiguous()).transpose()?;
        let sums_grad = sums_grad.contiguous()?;
        let mut tensors = vec![e, qk, params, &sums_grad];
        if let Some(g) = edges_grad.as_ref() {
            tensors.push(g);
        }
        let parts = partition(m);
        let (de, acc) = with_slices::<T, _>(&tensors, |sl| {
            let (es, qks, ps, gs) = (sl[0], sl[1], sl[2], sl[3]);
            let g2 = sl.get(4).copied();
            let sv = Saved::slices::<T>(saved)?;
            let pr = Params::new(ps, &self.layout);
            let mut de = want_e.then(|| uninit::<T>(m * f));
            let de_parts: Vec<Option<&mut [MaybeUninit<T>]>> = match de.as_mut() {
                Some(v) => split_rows(v, f, &parts).into_iter().map(Some).collect(),
                None => parts.iter().map(|_| None).collect(),
            };
            let acc = parts
                .iter()
                .cloned()
                .zip(de_parts)
                .collect::<Vec<_>>()
                .into_par_iter()
                .map(|(rows, de)| {
                    let inp = BwdIn {
                        e: es,
                        qk: qks,
                        sums_grad: gs,
                        edges_grad: g2,
                        saved: &sv,
                    };
                    backward_worker(&d, &self.layout, &pr, &inp, rows, de)
                })
                .reduce_with(|mut a, b| {
                    a.add(&b);
                    a
                });
            // SAFETY: every worker wrote all its rows of `de`.
            let de = de.map(|v| unsafe { assume_init(v) });
            Ok((de, acc))
        })?;
        drop(st);
        let acc = acc.unwrap_or_else(|| Acc::new(&d, &self.layout));
        let dev = e.device();
        let de = de.map(|v| Tensor::from_vec(v, (m, f), dev)).transpose()?;
        let dqk = want_qk
            .then(|| Tensor::from_vec(acc.qk, qk.shape(), dev))
            .transpose()?;
        let dp = want_p
            .then(|| Tensor::from_vec(acc.params, self.layout.len, dev))
            .transpose()?;
        let de = de.map(|t| t.reshape(e.shape())).transpose()?;
        Ok((de, dqk, dp))
    }
}

impl Saved {
    fn slices<T: WithDType>(&self) -> Result<[&[T]; 6]> {
        Ok([
            self.stats.as_slice::<T>()?,
            self.p.as_slice::<T>()?,
            self.s.as_slice::<T>()?,
            self.u.as_slice::<T>()?,
            self.f.as_slice::<T>()?,
            self.v.as_slice::<T>()?,
        ])
    }
}

/// One worker's gradient sums: the flat parameter vector and `[dq | dk]` rows.
struct Acc<T> {
    params: Vec<T>,
    qk: Vec<T>,
}

impl<T: WithDType> Acc<T> {
    fn new(d: &Dims, pl: &ParamLayout) -> Self {
        Self {
            params: vec![T::zero(); pl.len],
            qk: vec![T::zero(); d.b * d.n * 2 * d.f],
        }
    }

    fn add(&mut self, o: &Self) {
        self.params
            .iter_mut()
            .zip(&o.params)
            .for_each(|(a, b)| *a += *b);
        self.qk.iter_mut().zip(&o.qk).for_each(|(a, b)| *a += *b);
    }
}

struct BwdIn<'a, T> {
    e: &'a [T],
    qk: &'a [T],
    sums_grad: &'a [T],
    edges_grad: Option<&'a [T]>,
    saved: &'a [&'a [T]; 6],
}

crate::kernels::multiversion!(fn backward_worker = backward_worker_body,
    (d: &Dims, pl: &ParamLayout, pr: &Params<T>, inp: &BwdIn<T>, rows: Range<usize>,
     de_out: Option<&mut [MaybeUninit<T>]>) -> Acc<T>);

#[inline(always)]
fn backward_worker_body<T: WithDType>(
    d: &Dims,
    pl: &ParamLayout,
    pr: &Params<T>,
    inp: &BwdIn<T>,
    rows: Range<usize>,
    mut de_out: Option<&mut [MaybeUninit<T>]>,
) -> Acc<T> {
    let (f, h, z, heads) = (d.f, d.hid, d.f / d.heads, d.heads);
    let scale = T::from_f64(d.scale);
    let [sst, sp, ss, su, sf, sv] = *inp.saved;
    let mut xh = vec![T::zero(); f];
    let mut acc = Acc::new(d, pl);
    let c = CHUNK.min(rows.len());
    let mut dv = vec![T::zero(); c * f];
    let mut dz = vec![T::zero(); c * h];
    let mut e1 = vec![T::zero(); c * f];
    let mut de1 = vec![T::zero(); c * f];
    let mut du = vec![T::zero(); c * f];
    let mut ds = vec![T::zero(); c * f];
    let mut dp = vec![T::zero(); c * f];
    let mut de = vec![T::zero(); c * f];
    // The parameter gradients, split out of the flat accumulator.
    let ParamLayout {
        w_e,
        w_o,
        b_o,
        g1,
        be1,
        w1,
        b1,
        w2,
        b2,
        g2,
        be2,
        ..
    } = pl.clone();
    let mut start = rows.start;
    while start < rows.end {
        let end = (start + CHUNK).min(rows.end);
        let m = end - start;
        let (dv, dz, e1, de1, du, ds, dp, de) = (
            &mut dv[..m * f],
            &mut dz[..m * h],
            &mut e1[..m * f],
            &mut de1[..m * f],
            &mut du[..m * f],
            &mut ds[..m * f],
            &mut dp[..m * f],
            &mut de[..m * f],
        );
        let rf = start * f..end * f;
        let (ec, pc, sc, uc, vc) = (
            &inp.e[rf.clone()],
            &sp[rf.clone()],
            &ss[rf.clone()],
            &su[rf.clone()],
            &sv[rf.clone()],
        );
        let fc = &sf[start * h..end * h];
        let stc = &sst[start * STATS..end * STATS];
        let ap = &mut acc.params;
        // norm2_e
        match inp.edges_grad {
            Some(g) => {
                let gc = &g[rf.clone()];
                if d.layer_norm {
                    let norm = (pr.g2, two_mut(ap, g2.clone(), be2.clone()));
                    ln_rows_bwd(vc, (stc, 2), norm, gc, &mut xh, dv);
                } else {
                    dv.copy_from_slice(gc);
                }
            }
            None => dv.fill(T::zero()),
        }
        // FFN_e_layer2: v = e1 + f·W2ᵀ + b2
        gemm(
            (f, h, m),
            &mut ap[w2.clone()],
            h,
            true,
            (dv, 1, f),
            (fc, h, 1),
        );
        add_rows(&mut ap[b2.clone()], dv);
        gemm((m, h, f), dz, h, false, (dv, f, 1), (pr.w2, h, 1));
        dz.iter_mut().zip(fc).for_each(|(g, y)| {
            if *y <= T::zero() {
                *g = T::zero()
            }
        });
        // FFN_e_layer1: f = relu(e1·W1ᵀ + b1), from e1 = norm1_e(u) recomputed
        let e1: &[T] = if d.layer_norm {
            for ((ur, er), st) in uc
                .chunks_exact(f)
                .zip(e1.chunks_exact_mut(f))
                .zip(stc.chunks_exact(STATS))
            {
                ln_apply(ur, (st[0], st[1]), pr.g1, pr.be1, er);
            }
            e1
        } else {
            uc
        };
        gemm(
            (h, f, m),
            &mut ap[w1.clone()],
            f,
            true,
            (dz, 1, h),
            (e1, f, 1),
        );
        add_rows(&mut ap[b1.clone()], dz);
        de1.copy_from_slice(dv);
        gemm((m, f, h), de1, f, true, (dz, h, 1), (pr.w1, f, 1));
        // norm1_e
        if d.layer_norm {
            let norm = (pr.g1, two_mut(ap, g1.clone(), be1.clone()));
            ln_rows_bwd(uc, (stc, 0), norm, de1, &mut xh, du);
        } else {
            du.copy_from_slice(de1);
        }
        // O_e: u = e + s·W_Oeᵀ + b_Oe; the head sums' gradient joins the score's
        gemm(
            (f, f, m),
            &mut ap[w_o.clone()],
            f,
            true,
            (du, 1, f),
            (sc, f, 1),
        );
        add_rows(&mut ap[b_o.clone()], du);
        for t in 0..m {
            let gs = &inp.sums_grad[(start + t) * heads..(start + t + 1) * heads];
            let dst = &mut ds[t * f..(t + 1) * f];
            for (hd, g) in gs.iter().enumerate() {
                dst[hd * z..(hd + 1) * z].fill(*g);
            }
        }
        gemm((m, f, f), ds, f, true, (du, f, 1), (pr.w_o, f, 1));
        // score: s = scale · q_i ⊙ k_j ⊙ p
        for t in 0..m {
            let r = start + t;
            let (qi, kj) = q_k(inp.qk, d, r);
            let (bi, bj) = edge_nodes(d, r);
            let (dst, pt) = (&ds[t * f..(t + 1) * f], &pc[t * f..(t + 1) * f]);
            let dpt = &mut dp[t * f..(t + 1) * f];
            let (qi, kj) = (&qi[..f], &kj[..f]);
            for c in 0..f {
                dpt[c] = scale * dst[c] * qi[c] * kj[c];
            }
            let dq = &mut acc.qk[bi * 2 * f..bi * 2 * f + f];
            for c in 0..f {
                dq[c] += scale * dst[c] * kj[c] * pt[c];
            }
            let dk = &mut acc.qk[bj * 2 * f + f..bj * 2 * f + 2 * f];
            for c in 0..f {
                dk[c] += scale * dst[c] * qi[c] * pt[c];
            }
        }
        let ap = &mut acc.params;
        // proj_e: p = e·W_Eᵀ
        gemm(
            (f, f, m),
            &mut ap[w_e.clone()],
            f,
            true,
            (dp, 1, f),
            (ec, f, 1),
        );
        if let Some(out) = de_out.as_deref_mut() {
            de.copy_from_slice(du);
            gemm((m, f, f), de, f, true, (dp, f, 1), (pr.w_e, f, 1));
            let lo = start - rows.start;
            write(&mut out[lo * f..(lo + m) * f], de);
        }
        start = end;
    }
    acc
}

/// [`ln_row_bwd`] over the rows of `x`, whose statistics sit at `stats[row·STATS + at..]`;
/// `norm` is the weight and the accumulators of its weight and bias gradients.
#[inline(always)]
fn ln_rows_bwd<T: WithDType>(
    x: &[T],
    (stats, at): (&[T], usize),
    (g, (dg, db)): (&[T], (&mut [T], &mut [T])),
    dy: &[T],
    xh: &mut [T],
    dx: &mut [T],
) {
    let f = g.len();
    for (t, st) in stats.chunks_exact(STATS).enumerate() {
        let r = t * f..(t + 1) * f;
        let (mean, rstd) = (st[at], st[at + 1]);
        ln_row_bwd(
            &x[r.clone()],
            (mean, rstd),
            g,
            &dy[r.clone()],
            xh,
            &mut dx[r],
            dg,
            db,
        );
    }
}

#[inline(always)]
fn add_rows<T: WithDType>(acc: &mut [T], rows: &[T]) {
    for row in rows.chunks(acc.len()) {
        acc.iter_mut().zip(row).for_each(|(a, v)| *a += *v);
    }
}

/// Two disjoint ranges of `v` (`a` before `b`), mutably.
fn two_mut<T>(v: &mut [T], a: Range<usize>, b: Range<usize>) -> (&mut [T], &mut [T]) {
    let (lo, hi) = v.split_at_mut(b.start);
    (&mut lo[a], &mut hi[..b.len()])
}
