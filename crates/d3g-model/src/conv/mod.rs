//! 2-D convolution whose CPU forward *and* backward are matrix multiplications.
//!
//! candle 0.11's built-in CPU `conv2d` computes its input gradient with `conv_transpose2d`,
//! a plain loop that made convolution backward ~75% of a training step, and its backward
//! fails for stride > 1 when height and width have different parity. [`Conv2d`] (the layer,
//! parameters named as `torch.nn.Conv2d`: `weight` (Cout, Cin, kh, kw), optional `bias`)
//! and [`conv2d`] (the function) run on the CPU as a `CustomOp2` on (input, kernel):
//!
//! - forward: per image, im2col `(Cin·kh·kw, Ho·Wo)` then `out = W · col` (a 1×1 stride-1
//!   convolution skips im2col: the image already is the column matrix);
//! - input gradient: `gcol = Wᵀ · g` per image, then col2im (scatter-add) into `dx`;
//! - kernel gradient: `dW = Σ_b g_b · rows_b`, the patches recomputed as rows
//!   `(Ho·Wo, kh·kw·Cin)` from the image in channels-last layout (so that the gemm reads
//!   both operands with their inner dimension contiguous), accumulated over the batch.
//!
//! Gradients are only computed for the operands that take part in autograd (the image fed to
//! the stem gets none). Work is spread over rayon either inside each gemm, im2col and
//! col2im running channel-parallel ([`ConvParallelism::Gemm`], the default: faster on the
//! heavy layers on 2 cores, see `docs/benchmarks.md`) or across the
//! images of the batch ([`ConvParallelism::Batch`]). On other devices
//! the layer falls back to candle's built-in `conv2d`. Only `groups = 1` is supported.
//!
//! The submodule `im2col` builds the column and patch matrices (and scatters them back);
//! `backward` holds the gradient ops.

mod backward;
mod im2col;

use candle_core::{bail, CpuStorage, CustomOp2, DType, Layout, Result, Shape, Tensor, WithDType};
use candle_nn::{Init, VarBuilder};
use gemm::Parallelism;
use rayon::prelude::*;

use crate::kernels::{by_dtype, cpu_slice};
use backward::{ConvInputGradOp, ConvKernelGradOp};

/// Stride, padding and dilation of a convolution (the same in both spatial dimensions).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Conv2dConfig {
    /// Step between output positions.
    pub stride: usize,
    /// Zero padding added on every side.
    pub padding: usize,
    /// Spacing between kernel taps.
    pub dilation: usize,
}

impl Default for Conv2dConfig {
    fn default() -> Self {
        Self {
            stride: 1,
            padding: 0,
            dilation: 1,
        }
    }
}

/// How the CPU convolution spreads its work over rayon's threads.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum ConvParallelism {
    /// One image per task, each gemm single-threaded.
    Batch,
    /// Images one after another, each gemm parallel over the rayon pool's threads and
    /// im2col / col2im parallel over channels (the default).
    #[default]
    Gemm,
}

/// `torch.nn.Conv2d` with `groups = 1`: `weight` (Cout, Cin, kh, kw) and optional `bias` (Cout).
#[derive(Clone, Debug)]
pub struct Conv2d {
    weight: Tensor,
    bias: Option<Tensor>,
    cfg: Conv2dConfig,
}

impl Conv2d {
    /// Loads a `kernel × kernel` convolution under `vb`; `init` initialises `weight`, and the
    /// bias (when `bias` is true) is drawn like PyTorch's, `U(-1/√fan_in, 1/√fan_in)`.
    pub fn new(
        in_channels: usize,
        out_channels: usize,
        kernel: usize,
        cfg: Conv2dConfig,
        bias: bool,
        init: Init,
        vb: VarBuilder,
    ) -> Result<Self> {
        let weight =
            vb.get_with_hints((out_channels, in_channels, kernel, kernel), "weight", init)?;
        let bias = if bias {
            let bound = 1.0 / ((in_channels * kernel * kernel) as f64).sqrt();
            let init = Init::Uniform {
                lo: -bound,
                up: bound,
            };
            Some(vb.get_with_hints(out_channels, "bias", init)?)
        } else {
            None
        };
        Ok(Self { weight, bias, cfg })
    }

    /// Wraps existing tensors (`weight` (Cout, Cin, kh, kw), `bias` (Cout)).
    pub fn from_tensors(weight: Tensor, bias: Option<Tensor>, cfg: Conv2dConfig) -> Result<Self> {
        let (c_out, _, _, _) = weight.dims4()?;
        if let Some(b) = &bias {
            if b.dims() != [c_out] {
                bail!("conv2d bias has shape {:?}, expected [{c_out}]", b.dims());
            }
        }
        Ok(Self { weight, bias, cfg })
    }

    /// The kernel, (Cout, Cin, kh, kw).
    pub fn weight(&self) -> &Tensor {
        &self.weight
    }

    /// The bias, (Cout), if any.
    pub fn bias(&self) -> Option<&Tensor> {
        self.bias.as_ref()
    }

    /// Stride, padding and dilation.
    pub fn config(&self) -> Conv2dConfig {
        self.cfg
    }
}

impl candle_core::Module for Conv2d {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let y = conv2d(x, &self.weight, self.cfg)?;
        match &self.bias {
            Some(b) => y.broadcast_add(&b.reshape((1, b.dim(0)?, 1, 1))?),
            None => Ok(y),
        }
    }
}

/// Convolution of `x` (B, Cin, H, W) with `kernel` (Cout, Cin, kh, kw), no bias.
pub fn conv2d(x: &Tensor, kernel: &Tensor, cfg: Conv2dConfig) -> Result<Tensor> {
    conv2d_with(x, kernel, cfg, ConvParallelism::default())
}

/// [`conv2d`] with an explicit work split (benches compare the two).
pub fn conv2d_with(
    x: &Tensor,
    kernel: &Tensor,
    cfg: Conv2dConfig,
    par: ConvParallelism,
) -> Result<Tensor> {
    Geometry::new(x.dims(), kernel.dims(), cfg)?;
    // Off the CPU, and in half precision (a compute copy, `crate::precision`), candle's
    // own convolution runs.
    let half = x.dtype() == kernel.dtype() && crate::dtype::is_half(x.dtype());
    if !x.device().is_cpu() || half {
        return x.conv2d(kernel, cfg.padding, cfg.stride, cfg.dilation, 1);
    }
    if x.dtype() != kernel.dtype() || !matches!(x.dtype(), DType::F32 | DType::F64) {
        bail!(
            "conv2d: input {:?} and kernel {:?} must both be f32 or f64",
            x.dtype(),
            kernel.dtype()
        );
    }
    x.contiguous()?
        .apply_op2(&kernel.contiguous()?, ConvOp { cfg, par })
}

/// Shapes of one convolution, checked.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Geometry {
    b: usize,
    c_in: usize,
    h: usize,
    w: usize,
    c_out: usize,
    kh: usize,
    kw: usize,
    cfg: Conv2dConfig,
    ho: usize,
    wo: usize,
}

impl Geometry {
    fn new(x: &[usize], k: &[usize], cfg: Conv2dConfig) -> Result<Self> {
        let (&[b, c_in, h, w], &[c_out, k_in, kh, kw]) = (x, k) else {
            bail!("conv2d expects a 4-d input and kernel, got {x:?} and {k:?}");
        };
        if k_in != c_in {
            bail!("conv2d: input has {c_in} channels but the kernel expects {k_in}");
        }
        if [b, c_in, h, w, c_out].contains(&0) {
            bail!("conv2d: empty input {x:?} or kernel {k:?}");
        }
        if cfg.stride == 0 || cfg.dilation == 0 || kh == 0 || kw == 0 {
            bail!("conv2d: stride, dilation and kernel size must be positive ({cfg:?}, {kh}×{kw})");
        }
        let span_h = cfg.dilation * (kh - 1) + 1;
        let span_w = cfg.dilation * (kw - 1) + 1;
        if h + 2 * cfg.padding < span_h || w + 2 * cfg.padding < span_w {
            bail!("conv2d: input {h}×{w} with padding {} is smaller than the kernel span {span_h}×{span_w}", cfg.padding);
        }
        let ho = (h + 2 * cfg.padding - span_h) / cfg.stride + 1;
        let wo = (w + 2 * cfg.padding - span_w) / cfg.stride + 1;
        Ok(Self {
            b,
            c_in,
            h,
            w,
            c_out,
            kh,
            kw,
            cfg,
            ho,
            wo,
        })
    }

    /// Rows of the column matrix.
    fn k(&self) -> usize {
        self.c_in * self.kh * self.kw
    }

    /// Output positions per image.
    fn n(&self) -> usize {
        self.ho * self.wo
    }

    fn is_pointwise(&self) -> bool {
        self.kh == 1 && self.kw == 1 && self.cfg.stride == 1 && self.cfg.padding == 0
    }
}

/// `dst (m×n) = [dst +] lhs · rhs` with `dst` row-major and `lhs`/`rhs` given by their
/// (row, column) strides (see [`crate::kernels::gemm_rm`]).
#[allow(clippy::too_many_arguments)]
fn matmul<T: WithDType>(
    (m, n, k): (usize, usize, usize),
    dst: &mut [T],
    accumulate: bool,
    lhs: &[T],
    (lhs_rs, lhs_cs): (usize, usize),
    rhs: &[T],
    (rhs_rs, rhs_cs): (usize, usize),
    par: Parallelism,
) {
    crate::kernels::gemm_rm(
        (m, n, k),
        (dst, n),
        accumulate,
        (lhs, lhs_rs, lhs_cs),
        (rhs, rhs_rs, rhs_cs),
        par,
    );
}

fn gemm_par(par: ConvParallelism) -> Parallelism {
    match par {
        ConvParallelism::Batch => Parallelism::None,
        ConvParallelism::Gemm => crate::kernels::gemm_parallelism(),
    }
}

/// Runs `f(image_index, out_chunk, scratch)` over the batch, in parallel when `par` is
/// `Batch`. `scratch` holds `scratch_len` values that `f` must overwrite before reading;
/// it is allocated (zeroed) once per task, not once per image.
fn for_each_image<T: WithDType>(
    out: &mut [T],
    per_image: usize,
    par: ConvParallelism,
    scratch_len: usize,
    f: impl Fn(usize, &mut [T], &mut [T]) + Sync + Send,
) {
    let scratch = || vec![T::zero(); scratch_len];
    match par {
        ConvParallelism::Batch => out
            .par_chunks_mut(per_image)
            .enumerate()
            .for_each_init(scratch, |col, (b, o)| f(b, o, col)),
        ConvParallelism::Gemm => {
            let mut col = scratch();
            out.chunks_mut(per_image)
                .enumerate()
                .for_each(|(b, o)| f(b, o, &mut col))
        }
    }
}

fn forward<T: WithDType>(g: &Geometry, x: &[T], w: &[T], par: ConvParallelism) -> Vec<T> {
    let (k, n) = (g.k(), g.n());
    let img = g.c_in * g.h * g.w;
    let mut out = vec![T::zero(); g.b * g.c_out * n];
    let gp = gemm_par(par);
    let col_len = if g.is_pointwise() { 0 } else { k * n };
    for_each_image(&mut out, g.c_out * n, par, col_len, |b, o, col| {
        let xb = &x[b * img..(b + 1) * img];
        if g.is_pointwise() {
            matmul((g.c_out, n, k), o, false, w, (k, 1), xb, (n, 1), gp);
        } else {
            // im2col writes every entry of the column matrix.
            g.im2col(xb, col, par == ConvParallelism::Gemm);
            matmul((g.c_out, n, k), o, false, w, (k, 1), col, (n, 1), gp);
        }
    });
    out
}

/// Forward op on (input, kernel).
struct ConvOp {
    cfg: Conv2dConfig,
    par: ConvParallelism,
}

impl CustomOp2 for ConvOp {
    fn name(&self) -> &'static str {
        "d3g-conv2d"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let g = Geometry::new(l1.dims(), l2.dims(), self.cfg)?;
        let shape = Shape::from((g.b, g.c_out, g.ho, g.wo));
        by_dtype!(s1, self.name(), |T| {
            let x = cpu_slice::<T>(s1, l1, "conv2d input")?;
            let w = cpu_slice::<T>(s2, l2, "conv2d kernel")?;
            Ok((T::to_cpu_storage_owned(forward(&g, x, w, self.par)), shape))
        })
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let grad = grad.contiguous()?;
        let dx = if x.track_op() {
            let op = ConvInputGradOp {
                cfg: self.cfg,
                par: self.par,
                input_hw: (x.dim(2)?, x.dim(3)?),
            };
            Some(w.apply_op2_no_bwd(&grad, &op)?)
        } else {
            None
        };
        let dw = if w.track_op() {
            let op = ConvKernelGradOp {
                cfg: self.cfg,
                par: self.par,
                kernel_hw: (w.dim(2)?, w.dim(3)?),
            };
            Some(x.apply_op2_no_bwd(&grad, &op)?)
        } else {
            None
        };
        Ok((dx, dw))
    }
}
