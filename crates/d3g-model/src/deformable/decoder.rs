//! Deformable DETR's decoder: post-norm layers of query self-attention, multi-scale
//! deformable cross-attention to the encoder memory, and a feed-forward block.
//!
//! Upstream: fundamentalvision/Deformable-DETR `models/deformable_transformer.py`
//! (`DeformableTransformerDecoderLayer`, `DeformableTransformerDecoder` with
//! `return_intermediate`), as D3G-Deformable runs it: no box refinement, so every layer
//! samples around the same reference points. Keys: `transformer.decoder.layers.{i}.
//! {self_attn.in_proj_weight, self_attn.in_proj_bias, self_attn.out_proj.*, norm2,
//! cross_attn.*, norm1, linear1, linear2, norm3}` (the reference numbers the norms in that
//! order: `norm2` follows self-attention, `norm1` cross-attention). No final norm.

use candle_core::Tensor;
use candle_nn::{Module, VarBuilder};

use crate::attention::MultiheadAttention;
use crate::deformable::msda::{Levels, MsDeformAttn, MsDeformAttnConfig};
use crate::layer_norm::LayerNorm;
use crate::ops::dropout;
use crate::transformer::{with_pos, FeedForward, TransformerConfig, LN_EPS};
use crate::Result;

/// One decoder layer.
#[derive(Debug, Clone)]
pub struct DeformableDecoderLayer {
    self_attn: MultiheadAttention,
    norm2: LayerNorm,
    cross_attn: MsDeformAttn,
    norm1: LayerNorm,
    ffn: FeedForward,
    norm3: LayerNorm,
    dropout: f32,
}

impl DeformableDecoderLayer {
    /// Loads one layer under `vb` (e.g. `transformer.decoder.layers.0`).
    pub fn new(cfg: &TransformerConfig, msda: MsDeformAttnConfig, vb: VarBuilder) -> Result<Self> {
        let d = cfg.d_model;
        Ok(Self {
            self_attn: MultiheadAttention::new(d, cfg.nhead, cfg.dropout, vb.pp("self_attn"))?,
            norm2: LayerNorm::new(d, LN_EPS, vb.pp("norm2"))?,
            cross_attn: MsDeformAttn::new(msda, vb.pp("cross_attn"))?,
            norm1: LayerNorm::new(d, LN_EPS, vb.pp("norm1"))?,
            ffn: FeedForward::new(cfg, &vb)?,
            norm3: LayerNorm::new(d, LN_EPS, vb.pp("norm3"))?,
            dropout: cfg.dropout,
        })
    }

    /// The layer's query self-attention.
    pub fn self_attn(&self) -> &MultiheadAttention {
        &self.self_attn
    }

    /// Queries `tgt (B, Q, d)` with positions `query_pos (B, Q, d)` and reference points
    /// `(B, Q, L, 2)`, over the encoder `memory (B, S, d)`.
    pub fn forward(
        &self,
        tgt: &Tensor,
        query_pos: &Tensor,
        reference_points: &Tensor,
        memory: &Tensor,
        levels: &Levels,
        train: bool,
    ) -> Result<Tensor> {
        let p = self.dropout;
        let qk = with_pos(tgt, Some(query_pos))?;
        let a = self.self_attn.forward(&qk, &qk, tgt, train)?;
        let tgt = self.norm2.forward(&(tgt + dropout(&a, p, train)?)?)?;
        let query = with_pos(&tgt, Some(query_pos))?;
        let a = self
            .cross_attn
            .forward(&query, reference_points, memory, levels, None)?;
        let tgt = self.norm1.forward(&(&tgt + dropout(&a, p, train)?)?)?;
        let f = self.ffn.forward(&tgt, train)?;
        Ok(self.norm3.forward(&(&tgt + dropout(&f, p, train)?)?)?)
    }
}

/// The decoder stack; returns every layer's output.
#[derive(Debug, Clone)]
pub struct DeformableDecoder {
    layers: Vec<DeformableDecoderLayer>,
}

impl DeformableDecoder {
    /// `cfg.num_decoder_layers` layers under `vb` (`transformer.decoder`).
    pub fn new(cfg: &TransformerConfig, msda: MsDeformAttnConfig, vb: VarBuilder) -> Result<Self> {
        let layers = (0..cfg.num_decoder_layers)
            .map(|i| DeformableDecoderLayer::new(cfg, msda, vb.pp("layers").pp(i)))
            .collect::<Result<_>>()?;
        Ok(Self { layers })
    }

    /// The layers, first to last.
    pub fn layers(&self) -> &[DeformableDecoderLayer] {
        &self.layers
    }

    /// Every layer's output `(L, B, Q, d)`, for queries `tgt (B, Q, d)`, `query_pos (B, Q,
    /// d)` and their reference points `(B, Q, 2)` in `[0, 1]`, shared by every level (valid
    /// ratios of 1).
    pub fn forward(
        &self,
        tgt: &Tensor,
        query_pos: &Tensor,
        reference_points: &Tensor,
        memory: &Tensor,
        levels: &Levels,
        train: bool,
    ) -> Result<Tensor> {
        let (b, q, _) = reference_points.dims3()?;
        let reference = reference_points
            .unsqueeze(2)?
            .broadcast_as((b, q, levels.len(), 2))?;
        let mut out = tgt.clone();
        let mut every = Vec::with_capacity(self.layers.len());
        for layer in &self.layers {
            out = layer.forward(&out, query_pos, &reference, memory, levels, train)?;
            every.push(out.clone());
        }
        Ok(Tensor::stack(&every, 0)?)
    }
}
