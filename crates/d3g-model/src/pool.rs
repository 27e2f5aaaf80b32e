//! 2-D max pooling with a backward pass (ResNet's 3×3 stride-2 padding-1 stem pool).
//!
//! candle 0.11 cannot backpropagate a 3×3 stride-2 max-pool, and has no padded max-pool at
//! all. [`max_pool2d`] is a `CustomOp1`: padding counts as −∞ (as `torch.nn.MaxPool2d`), and
//! the gradient of each output goes to the first maximum of its window in row-major order
//! (PyTorch's tie rule). On other devices, only the unpadded case falls back to candle.

use candle_core::{
    bail, CpuStorage, CustomOp1, CustomOp2, Layout, Result, Shape, Tensor, WithDType,
};
use rayon::prelude::*;

use crate::conv::{by_dtype, cpu_slice};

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
        Ok(())
    }
}

/// Max pool of `x` (B, C, H, W) → (B, C, Ho, Wo), differentiable.
pub fn max_pool2d(x: &Tensor, cfg: MaxPool2dConfig) -> Result<Tensor> {
    let (_, _, h, w) = x.dims4()?;
    cfg.check(h, w)?;
    if !x.device().is_cpu() {
        if cfg.padding != 0 {
            bail!("max pool with padding is only implemented on the CPU");
        }
        return x.max_pool2d_with_stride(cfg.kernel, cfg.stride);
    }
    x.contiguous()?.apply_op1(MaxPoolOp { cfg })
}

/// For every output of one plane, the flat index of its window's first maximum.
fn argmax_plane<T: WithDType>(
    x: &[T],
    (h, w): (usize, usize),
    cfg: MaxPool2dConfig,
    out: &mut [usize],
) {
    let (ho, wo) = (cfg.out_len(h), cfg.out_len(w));
    let p = cfg.padding as isize;
    for oy in 0..ho {
        let y0 = (oy * cfg.stride) as isize - p;
        let ys = y0.max(0) as usize..((y0 + cfg.kernel as isize).min(h as isize)) as usize;
        for ox in 0..wo {
            let x0 = (ox * cfg.stride) as isize - p;
            let xs = x0.max(0) as usize..((x0 + cfg.kernel as isize).min(w as isize)) as usize;
            let mut best = ys.start * w + xs.start;
            for iy in ys.clone() {
                for ix in xs.clone() {
                    let i = iy * w + ix;
                    // NaN propagates like PyTorch: a NaN wins its window.
                    if x[i] > x[best] || (x[i].to_f64().is_nan() && !x[best].to_f64().is_nan()) {
                        best = i;
                    }
                }
            }
            out[oy * wo + ox] = best;
        }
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
                .for_each(|(p, yo)| {
                    let plane = &x[p * h * w..(p + 1) * h * w];
                    let mut idx = vec![0usize; ho * wo];
                    argmax_plane(plane, (h, w), cfg, &mut idx);
                    yo.iter_mut().zip(&idx).for_each(|(o, &i)| *o = plane[i]);
                });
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
            dx.par_chunks_mut((h * w).max(1))
                .enumerate()
                .for_each(|(p, dxp)| {
                    let mut idx = vec![0usize; ho * wo];
                    argmax_plane(&x[p * h * w..(p + 1) * h * w], (h, w), cfg, &mut idx);
                    for (&i, &gv) in idx.iter().zip(&g[p * ho * wo..(p + 1) * ho * wo]) {
                        dxp[i] += gv;
                    }
                });
            Ok((T::to_cpu_storage_owned(dx), l1.shape().clone()))
        })
    }
}
