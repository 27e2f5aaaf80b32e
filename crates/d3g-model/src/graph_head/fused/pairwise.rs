//! The unsummed attention score `q_i ⊙ k_j ⊙ p_ij · scale`, without repeated copies of q, k.

use candle_core::{bail, CpuStorage, CustomOp3, Layout, Result, Shape, Tensor, WithDType};
use rayon::prelude::*;

use super::{slice_of, with_slices};
use crate::kernels::by_dtype;

/// `out[b,i,j,c] = scale · q[b,i,c] · k[b,j,c] · p[b,i,j,c]` for `q, k: (B, N, F)` and
/// `p: (B, N, N, F)`: the reference's `Q_h[:, :, :, None] * K_h[:, :, None] / √z * proj_e`.
pub fn pairwise_score(q: &Tensor, k: &Tensor, p: &Tensor, scale: f64) -> Result<Tensor> {
    let (b, n, f) = q.dims3()?;
    if k.dims() != [b, n, f] || p.dims() != [b, n, n, f] {
        bail!(
            "pairwise_score: q {:?}, k {:?}, p {:?} disagree",
            q.shape(),
            k.shape(),
            p.shape()
        )
    }
    if b * n * f == 0 || !super::runs_fused(q) {
        return pairwise_score_plain(q, k, p, scale);
    }
    let op = PairOp { b, n, f, scale };
    q.contiguous()?
        .apply_op3(&k.contiguous()?, &p.contiguous()?, op)
}

/// The same maths in plain candle broadcasting ops.
pub fn pairwise_score_plain(q: &Tensor, k: &Tensor, p: &Tensor, scale: f64) -> Result<Tensor> {
    let qk = q.unsqueeze(2)?.broadcast_mul(&k.unsqueeze(1)?)?;
    (qk * scale)?.mul(p)
}

#[derive(Debug, Clone, Copy)]
struct PairOp {
    b: usize,
    n: usize,
    f: usize,
    scale: f64,
}

impl PairOp {
    fn fwd<T: WithDType>(&self, q: &[T], k: &[T], p: &[T]) -> Vec<T> {
        let (n, f) = (self.n, self.f);
        let s = T::from_f64(self.scale);
        let mut out = vec![T::zero(); p.len()];
        out.par_chunks_mut(n * f).enumerate().for_each(|(bi, row)| {
            let bb = bi / n;
            let qi = &q[bi * f..(bi + 1) * f];
            let prow = &p[bi * n * f..(bi + 1) * n * f];
            for j in 0..n {
                let kj = &k[(bb * n + j) * f..(bb * n + j + 1) * f];
                let pij = &prow[j * f..(j + 1) * f];
                let o = &mut row[j * f..(j + 1) * f];
                for c in 0..f {
                    o[c] = s * qi[c] * kj[c] * pij[c];
                }
            }
        });
        out
    }

    #[allow(clippy::type_complexity)]
    fn bwd_t<T: WithDType>(
        &self,
        q: &Tensor,
        k: &Tensor,
        p: &Tensor,
        g: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (b, n, f) = (self.b, self.n, self.f);
        let s = T::from_f64(self.scale);
        let (want_q, want_k, want_p) = (q.track_op(), k.track_op(), p.track_op());
        let (dq, dk, dp) =
            with_slices::<T, _>(&[q, k, p, g], |sl| {
                let (qs, ks, ps, gs) = (sl[0], sl[1], sl[2], sl[3]);
                let mut dq = want_q.then(|| vec![T::zero(); b * n * f]);
                let mut dp = want_p.then(|| vec![T::zero(); b * n * n * f]);
                if want_q || want_p {
                    let dq_rows: Vec<Option<&mut [T]>> = match dq.as_mut() {
                        Some(v) => v.chunks_mut(f).map(Some).collect(),
                        None => (0..b * n).map(|_| None).collect(),
                    };
                    let dp_rows: Vec<Option<&mut [T]>> = match dp.as_mut() {
                        Some(v) => v.chunks_mut(n * f).map(Some).collect(),
                        None => (0..b * n).map(|_| None).collect(),
                    };
                    dq_rows.into_par_iter().zip(dp_rows).enumerate().for_each(
                        |(bi, (dqi, dprow))| {
                            let bb = bi / n;
                            let qi = &qs[bi * f..(bi + 1) * f];
                            let prow = &ps[bi * n * f..(bi + 1) * n * f];
                            let grow = &gs[bi * n * f..(bi + 1) * n * f];
                            let mut acc = vec![T::zero(); f];
                            let mut dprow = dprow;
                            for j in 0..n {
                                let kj = &ks[(bb * n + j) * f..(bb * n + j + 1) * f];
                                let pij = &prow[j * f..(j + 1) * f];
                                let gij = &grow[j * f..(j + 1) * f];
                                if let Some(dp) = dprow.as_deref_mut() {
                                    let dpij = &mut dp[j * f..(j + 1) * f];
                                    for c in 0..f {
                                        dpij[c] = s * gij[c] * qi[c] * kj[c];
                                    }
                                }
                                for c in 0..f {
                                    acc[c] += gij[c] * kj[c] * pij[c];
                                }
                            }
                            if let Some(dqi) = dqi {
                                for c in 0..f {
                                    dqi[c] = s * acc[c];
                                }
                            }
                        },
                    );
                }
                let dk = want_k.then(|| {
                    let mut dk = vec![T::zero(); b * n * f];
                    dk.par_chunks_mut(f).enumerate().for_each(|(bj, dkj)| {
                        let (bb, j) = (bj / n, bj % n);
                        for i in 0..n {
                            let qi = &qs[(bb * n + i) * f..(bb * n + i + 1) * f];
                            let at = ((bb * n + i) * n + j) * f;
                            let (pij, gij) = (&ps[at..at + f], &gs[at..at + f]);
                            for c in 0..f {
                                dkj[c] += gij[c] * qi[c] * pij[c];
                            }
                        }
                        dkj.iter_mut().for_each(|v| *v *= s);
                    });
                    dk
                });
                Ok((dq, dk, dp))
            })?;
        let dev = q.device();
        let dq = dq
            .map(|v| Tensor::from_vec(v, (b, n, f), dev))
            .transpose()?;
        let dk = dk
            .map(|v| Tensor::from_vec(v, (b, n, f), dev))
            .transpose()?;
        let dp = dp
            .map(|v| Tensor::from_vec(v, (b, n, n, f), dev))
            .transpose()?;
        Ok((dq, dk, dp))
    }
}

impl CustomOp3 for PairOp {
    fn name(&self) -> &'static str {
        "graph-pairwise-score"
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
        let out = by_dtype!(s1, "pairwise_score", |T| {
            T::to_cpu_storage_owned(self.fwd::<T>(
                slice_of(s1, l1)?,
                slice_of(s2, l2)?,
                slice_of(s3, l3)?,
            ))
        });
        Ok((out, Shape::from((self.b, self.n, self.n, self.f))))
    }

    fn bwd(
        &self,
        q: &Tensor,
        k: &Tensor,
        p: &Tensor,
        _res: &Tensor,
        g: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let g = g.contiguous()?;
        by_dtype!(dtype q.dtype(), "pairwise_score", |T| self.bwd_t::<T>(q, k, p, &g))
    }
}
