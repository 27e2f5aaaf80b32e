//! Multi-scale deformable attention (MSDA) and its sampling core.
//!
//! Upstream: fundamentalvision/Deformable-DETR, `models/ops/modules/ms_deform_attn.py`
//! (`MSDeformAttn`, the layer) and `models/ops/functions/ms_deform_attn_func.py`
//! (`ms_deform_attn_core_pytorch`, the pure-PyTorch core that the CUDA kernel replaces).
//!
//! # Layouts
//!
//! - A multi-scale feature map is flattened level by level, row-major inside each level, into
//!   `S = Σ H_l·W_l` positions; [`Levels`] holds the `(H_l, W_l)` and the level start indices.
//! - `value` `(B, S, M, Dh)`: `M` heads of `Dh` channels each (`d_model = M·Dh`).
//! - `sampling_locations` `(B, Lq, M, L, P, 2)`: `P` points per head and level, normalised to
//!   `[0, 1]` of the level, **x first** (`(x, y)`); outside `[0, 1]` is allowed.
//! - `attention_weights` `(B, Lq, M, L, P)`, already normalised (the layer softmaxes jointly
//!   over the `L·P` samples of a head).
//! - Output `(B, Lq, M·Dh)`, heads concatenated.
//!
//! # Sampling
//!
//! The reference samples with `F.grid_sample(value_l, 2·loc − 1, mode="bilinear",
//! padding_mode="zeros", align_corners=False)`. In closed form, on level `l`:
//! `x = loc_x·W_l − 0.5`, `y = loc_y·H_l − 0.5`, `x0 = ⌊x⌋`, `y0 = ⌊y⌋`, `fx = x − x0`,
//! `fy = y − y0`; the sample is the sum over the four corners `(x0 + dx, y0 + dy)` of
//! `(dx ? fx : 1 − fx)·(dy ? fy : 1 − fy)·V[y0 + dy, x0 + dx]`, where a corner outside the
//! level contributes nothing. It is piecewise linear in the location; its gradient is the
//! one of `grid_sample` (taken with the floor held fixed).
//!
//! [`ms_deform_attn_core`] runs a CPU kernel with a hand-written backward on f32 / f64 CPU
//! tensors and [`ms_deform_attn_core_composed`] (candle ops only: one `index_select` and one
//! batched `matmul`) everywhere else. Both are differentiable in all three inputs.

use candle_core::{DType, Device, Module, Tensor, D};
use candle_nn::{Init, VarBuilder};

use crate::mlp::{xavier, Linear};
use crate::{ModelError, Result};

mod composed;
mod kernel;

pub use composed::ms_deform_attn_core_composed;

/// The levels of a flattened multi-scale feature map: (H_l, W_l) per level, in order.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Levels {
    shapes: Vec<(usize, usize)>,
    starts: Vec<usize>,
    total: usize,
}

impl Levels {
    /// The levels `(H_l, W_l)`, finest first as the reference orders them. An empty list, or
    /// a level with a zero side, is an error.
    pub fn new(shapes: Vec<(usize, usize)>) -> Result<Self> {
        if shapes.is_empty() {
            return Err(invalid("levels", "no level given".into()));
        }
        if let Some(i) = shapes.iter().position(|&(h, w)| h == 0 || w == 0) {
            return Err(invalid(
                "levels",
                format!("level {i} has shape {:?}: a side is zero", shapes[i]),
            ));
        }
        let mut starts = Vec::with_capacity(shapes.len());
        let mut total = 0usize;
        for &(h, w) in &shapes {
            starts.push(total);
            total = h
                .checked_mul(w)
                .and_then(|hw| total.checked_add(hw))
                .ok_or_else(|| invalid("levels", format!("{shapes:?} overflow usize")))?;
        }
        Ok(Self {
            shapes,
            starts,
            total,
        })
    }

    /// `(H_l, W_l)` per level (the reference's `spatial_shapes`).
    pub fn shapes(&self) -> &[(usize, usize)] {
        &self.shapes
    }

    /// The first flattened position of each level: the exclusive cumulative sum of `H_l·W_l`
    /// (the reference's `level_start_index`).
    pub fn starts(&self) -> &[usize] {
        &self.starts
    }

    /// The number of levels `L`.
    pub fn len(&self) -> usize {
        self.shapes.len()
    }

    /// Whether there is no level (never: [`Levels::new`] refuses that).
    pub fn is_empty(&self) -> bool {
        self.shapes.is_empty()
    }

    /// `S = Σ H_l·W_l`, the length of the flattened map.
    pub fn total(&self) -> usize {
        self.total
    }

    /// `(W_l, H_l)` per level as a `(L, 2)` tensor: the offset normaliser, x first.
    fn normaliser(&self, dtype: DType, dev: &Device) -> Result<Tensor> {
        let wh: Vec<f64> = self
            .shapes
            .iter()
            .flat_map(|&(h, w)| [w as f64, h as f64])
            .collect();
        Ok(Tensor::from_vec(wh, (self.len(), 2), dev)?.to_dtype(dtype)?)
    }
}

fn invalid(what: &str, reason: String) -> ModelError {
    ModelError::Input {
        what: what.into(),
        reason,
    }
}

/// The sizes of one core call, read from and checked against its inputs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct CoreDims {
    pub b: usize,
    pub s: usize,
    pub m: usize,
    pub dh: usize,
    pub lq: usize,
    pub l: usize,
    pub p: usize,
}

/// Checks the shapes and dtypes of a core call and returns its sizes.
fn core_dims(value: &Tensor, levels: &Levels, loc: &Tensor, attw: &Tensor) -> Result<CoreDims> {
    let &[b, s, m, dh] = value.dims() else {
        return Err(invalid(
            "msda value",
            format!("expected (B, S, M, Dh), got {:?}", value.shape()),
        ));
    };
    if s != levels.total() {
        return Err(invalid(
            "msda value",
            format!(
                "has S = {s} positions but the levels {:?} hold {}",
                levels.shapes(),
                levels.total()
            ),
        ));
    }
    let &[lb, lq, lm, ll, p, two] = loc.dims() else {
        return Err(invalid(
            "msda sampling locations",
            format!("expected (B, Lq, M, L, P, 2), got {:?}", loc.shape()),
        ));
    };
    if (lb, lm, ll, two) != (b, m, levels.len(), 2) {
        return Err(invalid(
            "msda sampling locations",
            format!(
                "expected (B, Lq, M, L, P, 2) = ({b}, Lq, {m}, {}, P, 2), got {:?}",
                levels.len(),
                loc.shape()
            ),
        ));
    }
    if attw.dims() != [b, lq, m, ll, p] {
        return Err(invalid(
            "msda attention weights",
            format!(
                "expected (B, Lq, M, L, P) = {:?}, got {:?}",
                [b, lq, m, ll, p],
                attw.shape()
            ),
        ));
    }
    for (what, t) in [("sampling locations", loc), ("attention weights", attw)] {
        if t.dtype() != value.dtype() {
            return Err(invalid(
                &format!("msda {what}"),
                format!(
                    "dtype {:?} differs from value's {:?}",
                    t.dtype(),
                    value.dtype()
                ),
            ));
        }
    }
    if !value.dtype().is_float() {
        return Err(invalid(
            "msda value",
            format!("dtype {:?} is not a float type", value.dtype()),
        ));
    }
    Ok(CoreDims {
        b,
        s,
        m,
        dh,
        lq,
        l: ll,
        p,
    })
}

/// The MSDA core: bilinear samples of `value` at `sampling_locations`, weighted by
/// `attention_weights` and summed over levels and points.
///
/// value (B, S, M, Dh); sampling_locations (B, Lq, M, L, P, 2) normalised `[0, 1]` (x, y);
/// attention_weights (B, Lq, M, L, P) (already softmaxed) → (B, Lq, M*Dh). Differentiable in all three.
///
/// Equals `ms_deform_attn_core_pytorch` of the reference (module doc). Wrong shapes, a level
/// list that does not match `S` or the level axis, and mixed dtypes are errors.
///
/// On f32 / f64 CPU tensors a custom op samples and accumulates directly and has its own
/// backward (deterministic, the same bits for any thread count and instruction set); other
/// devices and dtypes run [`ms_deform_attn_core_composed`]. A non-finite location makes its
/// output row NaN.
pub fn ms_deform_attn_core(
    value: &Tensor,
    levels: &Levels,
    sampling_locations: &Tensor,
    attention_weights: &Tensor,
) -> Result<Tensor> {
    let dims = core_dims(value, levels, sampling_locations, attention_weights)?;
    if !crate::kernels::runs_fused(value) {
        return ms_deform_attn_core_composed(value, levels, sampling_locations, attention_weights);
    }
    let op = kernel::MsdaOp(kernel::Geometry::new(dims, levels));
    Ok(value.contiguous()?.apply_op3(
        &sampling_locations.contiguous()?,
        &attention_weights.contiguous()?,
        op,
    )?)
}

/// The sizes of one [`MsDeformAttn`] layer (Deformable DETR: `d_model` 256, 4 levels, 8
/// heads, 4 points).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct MsDeformAttnConfig {
    /// Width of queries, inputs and output (`M·Dh`).
    pub d_model: usize,
    /// Feature levels `L`.
    pub n_levels: usize,
    /// Attention heads `M`; must divide `d_model`.
    pub n_heads: usize,
    /// Sampling points `P` per head and level.
    pub n_points: usize,
}

impl MsDeformAttnConfig {
    /// Checks that every size is positive and that `n_heads` divides `d_model`.
    pub fn validate(&self) -> Result<()> {
        let config = |field: &str, reason: String| ModelError::Config {
            field: field.into(),
            reason,
        };
        for (field, v) in [
            ("d_model", self.d_model),
            ("n_levels", self.n_levels),
            ("n_heads", self.n_heads),
            ("n_points", self.n_points),
        ] {
            if v == 0 {
                return Err(config(field, "must be positive, got 0".into()));
            }
        }
        if !self.d_model.is_multiple_of(self.n_heads) {
            return Err(config(
                "n_heads",
                format!("{} does not divide d_model {}", self.n_heads, self.d_model),
            ));
        }
        Ok(())
    }

    /// Channels per head, `Dh = d_model / n_heads`.
    pub fn head_dim(&self) -> usize {
        self.d_model / self.n_heads
    }

    /// Samples per query and head, `L·P`.
    fn samples(&self) -> usize {
        self.n_levels * self.n_points
    }
}

/// The reference's `_reset_parameters` grid init of `sampling_offsets.bias`, length M*L*P*2, head-major layout:
/// (cos θ_m, sin θ_m)/max(|cos|,|sin|), θ_m = 2πm/M, × (p+1) for point p, same for every level.
///
/// Index `((m·L + l)·P + p)·2 + {0: x, 1: y}`. Computed in f64 and rounded once, so a
/// direction on an axis has an exact 1 and a cosine of about 6e-17 where it is zero in exact
/// arithmetic (the reference, in f32, gets about −4e-8 there).
pub fn grid_init_bias(cfg: MsDeformAttnConfig) -> Vec<f32> {
    let (m_n, l_n, p_n) = (cfg.n_heads, cfg.n_levels, cfg.n_points);
    let mut out = Vec::with_capacity(m_n * l_n * p_n * 2);
    for m in 0..m_n {
        let theta = m as f64 * (2.0 * std::f64::consts::PI / m_n as f64);
        let (c, s) = (theta.cos(), theta.sin());
        let norm = c.abs().max(s.abs());
        for _ in 0..l_n {
            for p in 0..p_n {
                let k = (p + 1) as f64;
                out.push((c / norm * k) as f32);
                out.push((s / norm * k) as f32);
            }
        }
    }
    out
}

/// MSDeformAttn: params `sampling_offsets`, `attention_weights`, `value_proj`, `output_proj` (each .weight/.bias, PyTorch state-dict names).
///
/// `sampling_offsets` maps a query to `M·L·P·2` offsets (head-major, x first) in pixels of
/// each level, `attention_weights` to `M·L·P` logits softmaxed per head over `L·P`;
/// `value_proj` and `output_proj` are `d_model → d_model`.
#[derive(Debug, Clone)]
pub struct MsDeformAttn {
    cfg: MsDeformAttnConfig,
    sampling_offsets: Linear,
    attention_weights: Linear,
    value_proj: Linear,
    output_proj: Linear,
}

impl MsDeformAttn {
    /// Loads (or creates) the layer's parameters under `vb`.
    ///
    /// Fresh parameters follow the reference's `_reset_parameters`, except the grid init of
    /// `sampling_offsets.bias`, which starts at 0 here: a [`VarBuilder`] cannot take
    /// per-element values, so a model trained from scratch gets [`grid_init_bias`] from
    /// [`crate::deformable::detector::reset_parameters`] afterwards. `sampling_offsets.weight` and both
    /// `attention_weights` tensors are 0, the projections Xavier-uniform with zero bias.
    pub fn new(cfg: MsDeformAttnConfig, vb: VarBuilder) -> Result<Self> {
        cfg.validate()?;
        let d = cfg.d_model;
        let zero = Init::Const(0.0);
        let zero_linear = |out: usize, vb: VarBuilder| -> Result<Linear> {
            Ok(Linear::new(
                vb.get_with_hints((out, d), "weight", zero)?,
                Some(vb.get_with_hints(out, "bias", zero)?),
            ))
        };
        let xavier_linear = |vb: VarBuilder| -> Result<Linear> {
            Ok(Linear::new(
                vb.get_with_hints((d, d), "weight", xavier(d, d))?,
                Some(vb.get_with_hints(d, "bias", zero)?),
            ))
        };
        Ok(Self {
            cfg,
            sampling_offsets: zero_linear(
                cfg.n_heads * cfg.samples() * 2,
                vb.pp("sampling_offsets"),
            )?,
            attention_weights: zero_linear(
                cfg.n_heads * cfg.samples(),
                vb.pp("attention_weights"),
            )?,
            value_proj: xavier_linear(vb.pp("value_proj"))?,
            output_proj: xavier_linear(vb.pp("output_proj"))?,
        })
    }

    /// The layer's sizes.
    pub fn config(&self) -> MsDeformAttnConfig {
        self.cfg
    }

    /// query (B, Lq, d), reference_points (B, Lq, L, 2) normalised (x, y), input (B, S, d),
    /// padding_mask: optional (B, S) u8, 1 = padding (those value rows are zeroed) → (B, Lq, d)
    ///
    /// `loc = reference_points + offsets / (W_l, H_l)`, then [`ms_deform_attn_core`] and
    /// `output_proj`. Shapes that do not fit each other, the configuration or `levels` are
    /// errors.
    pub fn forward(
        &self,
        query: &Tensor,
        reference_points: &Tensor,
        input: &Tensor,
        levels: &Levels,
        padding_mask: Option<&Tensor>,
    ) -> Result<Tensor> {
        let c = self.cfg;
        let (d, m, l, p) = (c.d_model, c.n_heads, c.n_levels, c.n_points);
        let &[b, lq, qd] = query.dims() else {
            return Err(invalid(
                "msda query",
                format!("expected (B, Lq, d), got {:?}", query.shape()),
            ));
        };
        if qd != d {
            return Err(invalid(
                "msda query",
                format!("width {qd}, the layer's d_model is {d}"),
            ));
        }
        if levels.len() != l {
            return Err(invalid(
                "msda levels",
                format!("{} levels given, the layer has n_levels {l}", levels.len()),
            ));
        }
        if reference_points.dims() != [b, lq, l, 2] {
            return Err(invalid(
                "msda reference points",
                format!(
                    "expected (B, Lq, L, 2) = {:?}, got {:?}",
                    [b, lq, l, 2],
                    reference_points.shape()
                ),
            ));
        }
        let s = levels.total();
        if input.dims() != [b, s, d] {
            return Err(invalid(
                "msda input",
                format!(
                    "expected (B, S, d) = {:?} (S from the levels), got {:?}",
                    [b, s, d],
                    input.shape()
                ),
            ));
        }
        let mut value = self.value_proj.forward(input)?;
        if let Some(mask) = padding_mask {
            if mask.dims() != [b, s] || mask.dtype() != DType::U8 {
                return Err(invalid(
                    "msda padding mask",
                    format!(
                        "expected (B, S) = {:?} of u8, got {:?} of {:?}",
                        [b, s],
                        mask.shape(),
                        mask.dtype()
                    ),
                ));
            }
            let mask = mask.unsqueeze(2)?.broadcast_as((b, s, d))?;
            value = mask.where_cond(&value.zeros_like()?, &value)?;
        }
        let value = value.reshape((b, s, m, c.head_dim()))?;
        let offsets = self
            .sampling_offsets
            .forward(query)?
            .reshape((b, lq, m, l, p, 2))?;
        let logits = self
            .attention_weights
            .forward(query)?
            .reshape((b, lq, m, l * p))?;
        let weights = crate::ops::softmax(&logits, D::Minus1)?.reshape((b, lq, m, l, p))?;
        let normaliser = levels
            .normaliser(offsets.dtype(), offsets.device())?
            .reshape((1, 1, 1, l, 1, 2))?;
        let loc = reference_points
            .reshape((b, lq, 1, l, 1, 2))?
            .broadcast_add(&offsets.broadcast_div(&normaliser)?)?;
        let out = ms_deform_attn_core(&value, levels, &loc, &weights)?;
        Ok(self.output_proj.forward(&out)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn levels_hold_starts_and_total() {
        let lv = Levels::new(vec![(6, 7), (3, 4), (2, 2), (1, 1)]).unwrap();
        assert_eq!(lv.starts(), [0, 42, 54, 58]);
        assert_eq!((lv.total(), lv.len(), lv.is_empty()), (59, 4, false));
        assert!(Levels::new(vec![]).is_err());
        assert!(Levels::new(vec![(3, 0)]).is_err());
    }

    #[test]
    fn config_is_validated() {
        let ok = MsDeformAttnConfig {
            d_model: 256,
            n_levels: 4,
            n_heads: 8,
            n_points: 4,
        };
        assert!(ok.validate().is_ok());
        assert_eq!(ok.head_dim(), 32);
        for bad in [
            MsDeformAttnConfig { n_heads: 7, ..ok },
            MsDeformAttnConfig { n_points: 0, ..ok },
            MsDeformAttnConfig { n_heads: 0, ..ok },
        ] {
            assert!(
                matches!(bad.validate(), Err(ModelError::Config { .. })),
                "{bad:?}"
            );
        }
    }
}
