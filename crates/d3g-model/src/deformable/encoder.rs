//! Deformable DETR's encoder: post-norm layers of multi-scale deformable self-attention
//! and a feed-forward block, over the tokens of every feature level.
//!
//! Upstream: fundamentalvision/Deformable-DETR `models/deformable_transformer.py`
//! (`DeformableTransformerEncoderLayer`, `DeformableTransformerEncoder`), as D3G-Deformable
//! runs it. Keys: `transformer.encoder.layers.{i}.{self_attn.*, norm1, linear1, linear2,
//! norm2}`; no final norm. Batches here are same-size images without padding, so every
//! level's valid ratio is 1 and the padding mask is absent.

use candle_core::{DType, Device, Tensor};
use candle_nn::{Module, VarBuilder};

use crate::deformable::msda::{Levels, MsDeformAttn, MsDeformAttnConfig};
use crate::layer_norm::LayerNorm;
use crate::ops::dropout;
use crate::transformer::{with_pos, FeedForward, TransformerConfig, LN_EPS};
use crate::Result;

/// The encoder's reference points `(1, S, L, 2)`: the centre `(x, y)` of every token of
/// every level, normalised by its level's size, `((j + 0.5) / W_l, (i + 0.5) / H_l)`, the same
/// for every level it samples (`get_reference_points` with valid ratios of 1).
pub fn encoder_reference_points(levels: &Levels, dtype: DType, device: &Device) -> Result<Tensor> {
    let n_levels = levels.len();
    let mut values = Vec::with_capacity(levels.total() * n_levels * 2);
    for &(h, w) in levels.shapes() {
        for i in 0..h {
            for j in 0..w {
                let (x, y) = ((j as f64 + 0.5) / w as f64, (i as f64 + 0.5) / h as f64);
                for _ in 0..n_levels {
                    values.extend([x as f32, y as f32]);
                }
            }
        }
    }
    Ok(Tensor::from_vec(values, (1, levels.total(), n_levels, 2), device)?.to_dtype(dtype)?)
}

/// One encoder layer: `norm1(src + MSDA(src + pos))`, then `norm2(x + FFN(x))`.
#[derive(Debug, Clone)]
pub struct DeformableEncoderLayer {
    self_attn: MsDeformAttn,
    norm1: LayerNorm,
    ffn: FeedForward,
    norm2: LayerNorm,
    dropout: f32,
}

impl DeformableEncoderLayer {
    /// Loads one layer under `vb` (e.g. `transformer.encoder.layers.0`).
    pub fn new(cfg: &TransformerConfig, msda: MsDeformAttnConfig, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            self_attn: MsDeformAttn::new(msda, vb.pp("self_attn"))?,
            norm1: LayerNorm::new(cfg.d_model, LN_EPS, vb.pp("norm1"))?,
            ffn: FeedForward::new(cfg, &vb)?,
            norm2: LayerNorm::new(cfg.d_model, LN_EPS, vb.pp("norm2"))?,
            dropout: cfg.dropout,
        })
    }

    /// `src (B, S, d)` with positions `pos (B, S, d)` and `reference_points (B, S, L, 2)`.
    pub fn forward(
        &self,
        src: &Tensor,
        pos: &Tensor,
        reference_points: &Tensor,
        levels: &Levels,
        train: bool,
    ) -> Result<Tensor> {
        let p = self.dropout;
        let query = with_pos(src, Some(pos))?;
        let a = self
            .self_attn
            .forward(&query, reference_points, src, levels, None)?;
        let src = self.norm1.forward(&(src + dropout(&a, p, train)?)?)?;
        let f = self.ffn.forward(&src, train)?;
        Ok(self.norm2.forward(&(&src + dropout(&f, p, train)?)?)?)
    }
}

/// The encoder stack.
#[derive(Debug, Clone)]
pub struct DeformableEncoder {
    layers: Vec<DeformableEncoderLayer>,
}

impl DeformableEncoder {
    /// `cfg.num_encoder_layers` layers under `vb` (`transformer.encoder`).
    pub fn new(cfg: &TransformerConfig, msda: MsDeformAttnConfig, vb: VarBuilder) -> Result<Self> {
        let layers = (0..cfg.num_encoder_layers)
            .map(|i| DeformableEncoderLayer::new(cfg, msda, vb.pp("layers").pp(i)))
            .collect::<Result<_>>()?;
        Ok(Self { layers })
    }

    /// The memory `(B, S, d)` of the flattened levels `src (B, S, d)` with their positions
    /// `pos (B or 1, S, d)`.
    pub fn forward(
        &self,
        src: &Tensor,
        pos: &Tensor,
        levels: &Levels,
        train: bool,
    ) -> Result<Tensor> {
        let (b, s, d) = src.dims3()?;
        let pos = pos.broadcast_as((b, s, d))?;
        let reference = encoder_reference_points(levels, src.dtype(), src.device())?
            .broadcast_as((b, s, levels.len(), 2))?;
        let mut out = src.clone();
        for layer in &self.layers {
            out = layer.forward(&out, &pos, &reference, levels, train)?;
        }
        Ok(out)
    }
}
