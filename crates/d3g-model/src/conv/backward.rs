//! The gradients of a convolution as their own ops (no backward of their own): the input
//! gradient `gcol = Wᵀ · g` then col2im, and the kernel gradient `dW = Σ_b g_b · rows_b`.

use candle_core::{bail, CpuStorage, CustomOp2, Layout, Result, Shape, WithDType};
use gemm::Parallelism;
use rayon::prelude::*;

use super::im2col::channels_last;
use super::{for_each_image, gemm_par, matmul, Conv2dConfig, ConvParallelism, Geometry};
use crate::kernels::{by_dtype, cpu_slice};

fn input_grad<T: WithDType>(g: &Geometry, w: &[T], dy: &[T], par: ConvParallelism) -> Vec<T> {
    let (k, n) = (g.k(), g.n());
    let img = g.c_in * g.h * g.w;
    let mut dx = vec![T::zero(); g.b * img];
    let gp = gemm_par(par);
    let col_len = if g.is_pointwise() { 0 } else { k * n };
    for_each_image(&mut dx, img, par, col_len, |b, dxb, col| {
        let dyb = &dy[b * g.c_out * n..(b + 1) * g.c_out * n];
        if g.is_pointwise() {
            matmul((k, n, g.c_out), dxb, false, w, (1, k), dyb, (n, 1), gp);
        } else {
            // The product overwrites the whole column matrix (no accumulation).
            matmul((k, n, g.c_out), col, false, w, (1, k), dyb, (n, 1), gp);
            g.col2im(col, dxb, par == ConvParallelism::Gemm);
        }
    });
    dx
}

/// `dW = Σ_b g_b · rows_b` with the image's patches as *rows* `(Ho·Wo, kh·kw·Cin)`, taps
/// outer and channels inner (from the image in channels-last layout), then permuted to
/// `(Cout, Cin, kh, kw)`. With the im2col matrix `(K, N)` instead, the gemm's right operand
/// is read transposed (its reduction dimension contiguous) and `gemm` re-packs it through a
/// generic strided loop, which had taken more time than the product itself.
fn kernel_grad<T: WithDType>(g: &Geometry, x: &[T], dy: &[T], par: ConvParallelism) -> Vec<T> {
    let (k, n) = (g.k(), g.n());
    let img = g.c_in * g.h * g.w;
    let partial = |images: std::ops::Range<usize>, gp: Parallelism| {
        let parallel = !matches!(gp, Parallelism::None);
        // dW with its columns in (tap, channel) order.
        let mut dw_taps = vec![T::zero(); g.c_out * k];
        let mut hwc = vec![T::zero(); img];
        let mut rows = if g.is_pointwise() {
            Vec::new()
        } else {
            vec![T::zero(); n * k]
        };
        for (i, b) in images.enumerate() {
            channels_last(&x[b * img..(b + 1) * img], g.c_in, &mut hwc, parallel);
            let patches: &[T] = if g.is_pointwise() {
                &hwc
            } else {
                g.im2row(&hwc, &mut rows, parallel);
                &rows
            };
            let dyb = &dy[b * g.c_out * n..(b + 1) * g.c_out * n];
            matmul(
                (g.c_out, k, n),
                &mut dw_taps,
                i > 0,
                dyb,
                (n, 1),
                patches,
                (k, 1),
                gp,
            );
        }
        dw_taps
    };
    let dw_taps = match par {
        ConvParallelism::Gemm => partial(0..g.b, gemm_par(par)),
        ConvParallelism::Batch => {
            let tasks = rayon::current_num_threads().clamp(1, g.b.max(1));
            let per = g.b.div_ceil(tasks);
            let parts: Vec<Vec<T>> = (0..tasks)
                .into_par_iter()
                .map(|t| partial(t * per..((t + 1) * per).min(g.b), Parallelism::None))
                .collect();
            let mut parts = parts.into_iter();
            let mut dw = parts.next().unwrap_or_else(|| vec![T::zero(); g.c_out * k]);
            for p in parts {
                dw.iter_mut().zip(&p).for_each(|(a, &b)| *a += b);
            }
            dw
        }
    };
    // (Cout, kh·kw, Cin) → (Cout, Cin, kh·kw).
    let taps = g.kh * g.kw;
    let mut dw = vec![T::zero(); g.c_out * k];
    for (dst, src) in dw.chunks_exact_mut(k).zip(dw_taps.chunks_exact(k)) {
        for (t, tap) in src.chunks_exact(g.c_in).enumerate() {
            for (c, &v) in tap.iter().enumerate() {
                dst[c * taps + t] = v;
            }
        }
    }
    dw
}

/// Fails unless `gd` is the shape of the convolution's output under `g`.
fn check_output_grad(g: &Geometry, gd: &[usize], op: &str) -> Result<()> {
    let out = [g.b, g.c_out, g.ho, g.wo];
    if gd != out {
        bail!("{op}: gradient shape {gd:?} does not match the output {out:?}");
    }
    Ok(())
}

/// Input gradient op on (kernel, output gradient).
pub(super) struct ConvInputGradOp {
    pub(super) cfg: Conv2dConfig,
    pub(super) par: ConvParallelism,
    pub(super) input_hw: (usize, usize),
}

impl CustomOp2 for ConvInputGradOp {
    fn name(&self) -> &'static str {
        "d3g-conv2d-input-grad"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (kd, gd) = (l1.dims(), l2.dims());
        let (&[_, c_in, _, _], &[b, _, _, _]) = (kd, gd) else {
            bail!("conv2d input grad: bad shapes {kd:?} {gd:?}");
        };
        let (h, w) = self.input_hw;
        let g = Geometry::new(&[b, c_in, h, w], kd, self.cfg)?;
        check_output_grad(&g, gd, "conv2d input grad")?;
        by_dtype!(s1, self.name(), |T| {
            let k = cpu_slice::<T>(s1, l1, "conv2d kernel")?;
            let dy = cpu_slice::<T>(s2, l2, "conv2d output gradient")?;
            Ok((
                T::to_cpu_storage_owned(input_grad(&g, k, dy, self.par)),
                Shape::from((b, c_in, h, w)),
            ))
        })
    }
}

/// Kernel gradient op on (input, output gradient).
pub(super) struct ConvKernelGradOp {
    pub(super) cfg: Conv2dConfig,
    pub(super) par: ConvParallelism,
    pub(super) kernel_hw: (usize, usize),
}

impl CustomOp2 for ConvKernelGradOp {
    fn name(&self) -> &'static str {
        "d3g-conv2d-kernel-grad"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (xd, gd) = (l1.dims(), l2.dims());
        let (&[_, c_in, _, _], &[_, c_out, _, _]) = (xd, gd) else {
            bail!("conv2d kernel grad: bad shapes {xd:?} {gd:?}");
        };
        let (kh, kw) = self.kernel_hw;
        let g = Geometry::new(xd, &[c_out, c_in, kh, kw], self.cfg)?;
        check_output_grad(&g, gd, "conv2d kernel grad")?;
        by_dtype!(s1, self.name(), |T| {
            let x = cpu_slice::<T>(s1, l1, "conv2d input")?;
            let dy = cpu_slice::<T>(s2, l2, "conv2d output gradient")?;
            Ok((
                T::to_cpu_storage_owned(kernel_grad(&g, x, dy, self.par)),
                Shape::from((c_out, c_in, kh, kw)),
            ))
        })
    }
}
