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
//! heavy layers on this project's 2-core machine, see `docs/benchmarks.md`) or across the
//! images of the batch ([`ConvParallelism::Batch`]). On other devices
//! the layer falls back to candle's built-in `conv2d`. Only `groups = 1` is supported.

use candle_core::{bail, CpuStorage, CustomOp2, DType, Layout, Result, Shape, Tensor, WithDType};
use candle_nn::{Init, VarBuilder};
use gemm::Parallelism;
use rayon::prelude::*;

use crate::kernels::{by_dtype, cpu_slice, valid_outputs};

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
    if !x.device().is_cpu() {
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

    /// Every kernel tap of one channel as `(row, dy, dx)`: its row among the channel's
    /// `kh·kw` rows of the column matrix and its dilated offset inside the window.
    fn taps(&self) -> impl Iterator<Item = (usize, usize, usize)> + '_ {
        let d = self.cfg.dilation;
        (0..self.kh)
            .flat_map(move |ki| (0..self.kw).map(move |kj| (ki * self.kw + kj, ki * d, kj * d)))
    }

    /// Fills the column matrix (K, N) of one image `x` (Cin, H, W), channels in parallel
    /// when `parallel`.
    fn im2col<T: WithDType>(&self, x: &[T], col: &mut [T], parallel: bool) {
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
        // The contiguous copy, clipped to the plane (what it leaves out is border).
        let (a, b) = (q0.max(-off), q1.min(hw - off).max(q0.max(-off)));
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
    fn im2row<T: WithDType>(&self, hwc: &[T], rows: &mut [T], parallel: bool) {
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
    fn col2im<T: WithDType>(&self, col: &[T], dx: &mut [T], parallel: bool) {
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

/// `hwc (H·W, C) = chw (C, H·W)ᵀ`, in blocks of 32 positions (a block's `32·C` outputs stay
/// in cache while every channel writes into them); blocks in parallel when `parallel`.
fn channels_last<T: WithDType>(chw: &[T], c: usize, hwc: &mut [T], parallel: bool) {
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

/// Fails unless `gd` is the shape of the convolution's output under `g`.
fn check_output_grad(g: &Geometry, gd: &[usize], op: &str) -> Result<()> {
    let out = [g.b, g.c_out, g.ho, g.wo];
    if gd != out {
        bail!("{op}: gradient shape {gd:?} does not match the output {out:?}");
    }
    Ok(())
}

/// Input gradient op on (kernel, output gradient).
struct ConvInputGradOp {
    cfg: Conv2dConfig,
    par: ConvParallelism,
    input_hw: (usize, usize),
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
struct ConvKernelGradOp {
    cfg: Conv2dConfig,
    par: ConvParallelism,
    kernel_hw: (usize, usize),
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
