//! DETR's transformer: post-norm (or pre-norm) encoder and decoder layers.
//!
//! Upstream: facebookresearch/detr `models/transformer.py`, with its three changes from
//! `torch.nn.Transformer` kept: positional encodings are added to queries and keys at every
//! attention (not to values), the encoder has no final norm in post-norm mode, and the
//! decoder returns every layer's output passed through its final `norm`
//! (`return_intermediate`). Keys: `transformer.encoder.layers.{i}.{self_attn, linear1,
//! linear2, norm1, norm2}`, `transformer.decoder.layers.{i}.{self_attn, multihead_attn,
//! linear1, linear2, norm1, norm2, norm3}`, `transformer.decoder.norm`, and with `pre_norm`
//! also `transformer.encoder.norm`. Tensors are batch-first `(B, L, d)`.

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

use crate::attention::MultiheadAttention;
use crate::layer_norm::LayerNorm;
use crate::mlp::{linear_xavier, Linear};
use crate::ops::dropout;

/// PyTorch's `nn.LayerNorm` default epsilon.
pub(crate) const LN_EPS: f64 = 1e-5;

/// Sizes shared by every layer of the transformer.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TransformerConfig {
    /// Model width `d`.
    pub d_model: usize,
    /// Attention heads.
    pub nhead: usize,
    /// Encoder layers.
    pub num_encoder_layers: usize,
    /// Decoder layers.
    pub num_decoder_layers: usize,
    /// Hidden size of the feed-forward blocks.
    pub dim_feedforward: usize,
    /// Dropout on attention weights and residual branches (training only).
    pub dropout: f32,
    /// Pre-norm (`normalize_before`) instead of DETR's default post-norm.
    pub pre_norm: bool,
}

/// `x + pos`, or `x` without positions.
pub(crate) fn with_pos(x: &Tensor, pos: Option<&Tensor>) -> Result<Tensor> {
    match pos {
        Some(p) => x.broadcast_add(p),
        None => Ok(x.clone()),
    }
}

/// `linear2(dropout(relu(linear1(x))))`.
#[derive(Debug, Clone)]
pub(crate) struct FeedForward {
    linear1: Linear,
    linear2: Linear,
    dropout: f32,
}

impl FeedForward {
    /// `linear1` and `linear2` under `vb`, xavier-initialised.
    pub(crate) fn new(cfg: &TransformerConfig, vb: &VarBuilder) -> Result<Self> {
        Ok(Self {
            linear1: linear_xavier(cfg.d_model, cfg.dim_feedforward, vb.pp("linear1"))?,
            linear2: linear_xavier(cfg.dim_feedforward, cfg.d_model, vb.pp("linear2"))?,
            dropout: cfg.dropout,
        })
    }

    /// The block on `x (…, d)`; dropout only when `train`.
    pub(crate) fn forward(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let h = dropout(&self.linear1.forward(x)?.relu()?, self.dropout, train)?;
        self.linear2.forward(&h)
    }
}

/// `TransformerEncoderLayer`: self-attention then feed-forward, each with residual and norm.
#[derive(Debug, Clone)]
pub struct TransformerEncoderLayer {
    self_attn: MultiheadAttention,
    ffn: FeedForward,
    norm1: LayerNorm,
    norm2: LayerNorm,
    dropout: f32,
    pre_norm: bool,
}

impl TransformerEncoderLayer {
    /// Loads one layer under `vb` (e.g. `transformer.encoder.layers.0`).
    pub fn new(cfg: &TransformerConfig, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            self_attn: MultiheadAttention::new(
                cfg.d_model,
                cfg.nhead,
                cfg.dropout,
                vb.pp("self_attn"),
            )?,
            ffn: FeedForward::new(cfg, &vb)?,
            norm1: LayerNorm::new(cfg.d_model, LN_EPS, vb.pp("norm1"))?,
            norm2: LayerNorm::new(cfg.d_model, LN_EPS, vb.pp("norm2"))?,
            dropout: cfg.dropout,
            pre_norm: cfg.pre_norm,
        })
    }

    /// `src (B, L, d)`, optional `pos (B or 1, L, d)` added to queries and keys.
    pub fn forward(&self, src: &Tensor, pos: Option<&Tensor>, train: bool) -> Result<Tensor> {
        let p = self.dropout;
        if self.pre_norm {
            let s = self.norm1.forward(src)?;
            let qk = with_pos(&s, pos)?;
            let src = (src + dropout(&self.self_attn.forward(&qk, &qk, &s, train)?, p, train)?)?;
            let s = self.norm2.forward(&src)?;
            &src + dropout(&self.ffn.forward(&s, train)?, p, train)?
        } else {
            let qk = with_pos(src, pos)?;
            let a = self.self_attn.forward(&qk, &qk, src, train)?;
            let src = self.norm1.forward(&(src + dropout(&a, p, train)?)?)?;
            let f = self.ffn.forward(&src, train)?;
            self.norm2.forward(&(&src + dropout(&f, p, train)?)?)
        }
    }
}

/// `TransformerDecoderLayer`: self-attention, cross-attention to the memory, feed-forward.
#[derive(Debug, Clone)]
pub struct TransformerDecoderLayer {
    self_attn: MultiheadAttention,
    multihead_attn: MultiheadAttention,
    ffn: FeedForward,
    norm1: LayerNorm,
    norm2: LayerNorm,
    norm3: LayerNorm,
    dropout: f32,
    pre_norm: bool,
}

impl TransformerDecoderLayer {
    /// Loads one layer under `vb` (e.g. `transformer.decoder.layers.0`).
    pub fn new(cfg: &TransformerConfig, vb: VarBuilder) -> Result<Self> {
        let d = cfg.d_model;
        Ok(Self {
            self_attn: MultiheadAttention::new(d, cfg.nhead, cfg.dropout, vb.pp("self_attn"))?,
            multihead_attn: MultiheadAttention::new(
                d,
                cfg.nhead,
                cfg.dropout,
                vb.pp("multihead_attn"),
            )?,
            ffn: FeedForward::new(cfg, &vb)?,
            norm1: LayerNorm::new(d, LN_EPS, vb.pp("norm1"))?,
            norm2: LayerNorm::new(d, LN_EPS, vb.pp("norm2"))?,
            norm3: LayerNorm::new(d, LN_EPS, vb.pp("norm3"))?,
            dropout: cfg.dropout,
            pre_norm: cfg.pre_norm,
        })
    }

    /// `tgt (B, Q, d)` queries, `memory (B, L, d)`; `pos` is added to memory keys,
    /// `query_pos` to the queries of both attentions.
    pub fn forward(
        &self,
        tgt: &Tensor,
        memory: &Tensor,
        pos: Option<&Tensor>,
        query_pos: Option<&Tensor>,
        train: bool,
    ) -> Result<Tensor> {
        self.forward_masked(tgt, memory, pos, query_pos, None, train)
    }

    /// [`TransformerDecoderLayer::forward`] with an additive mask on the queries'
    /// self-attention (`(B or 1, 1, Q, Q)`, see [`MultiheadAttention::forward_masked`]).
    pub fn forward_masked(
        &self,
        tgt: &Tensor,
        memory: &Tensor,
        pos: Option<&Tensor>,
        query_pos: Option<&Tensor>,
        self_attn_mask: Option<&Tensor>,
        train: bool,
    ) -> Result<Tensor> {
        let p = self.dropout;
        let m = self_attn_mask;
        let mem_k = with_pos(memory, pos)?;
        if self.pre_norm {
            let t = self.norm1.forward(tgt)?;
            let qk = with_pos(&t, query_pos)?;
            let a = self.self_attn.forward_masked(&qk, &qk, &t, m, train)?;
            let tgt = (tgt + dropout(&a, p, train)?)?;
            let t = self.norm2.forward(&tgt)?;
            let a =
                self.multihead_attn
                    .forward(&with_pos(&t, query_pos)?, &mem_k, memory, train)?;
            let tgt = (&tgt + dropout(&a, p, train)?)?;
            let t = self.norm3.forward(&tgt)?;
            &tgt + dropout(&self.ffn.forward(&t, train)?, p, train)?
        } else {
            let qk = with_pos(tgt, query_pos)?;
            let a = self.self_attn.forward_masked(&qk, &qk, tgt, m, train)?;
            let tgt = self.norm1.forward(&(tgt + dropout(&a, p, train)?)?)?;
            let a =
                self.multihead_attn
                    .forward(&with_pos(&tgt, query_pos)?, &mem_k, memory, train)?;
            let tgt = self.norm2.forward(&(&tgt + dropout(&a, p, train)?)?)?;
            let f = self.ffn.forward(&tgt, train)?;
            self.norm3.forward(&(&tgt + dropout(&f, p, train)?)?)
        }
    }
}

/// The encoder stack (final `norm` only with `pre_norm`, as DETR).
#[derive(Debug, Clone)]
pub struct TransformerEncoder {
    layers: Vec<TransformerEncoderLayer>,
    norm: Option<LayerNorm>,
}

impl TransformerEncoder {
    /// Loads `layers.{i}` (and `norm` when pre-norm) under `vb` (`transformer.encoder`).
    pub fn new(cfg: &TransformerConfig, vb: VarBuilder) -> Result<Self> {
        let layers = (0..cfg.num_encoder_layers)
            .map(|i| TransformerEncoderLayer::new(cfg, vb.pp("layers").pp(i)))
            .collect::<Result<Vec<_>>>()?;
        let norm = if cfg.pre_norm {
            Some(LayerNorm::new(cfg.d_model, LN_EPS, vb.pp("norm"))?)
        } else {
            None
        };
        Ok(Self { layers, norm })
    }

    /// Runs every layer; `src (B, L, d)` → memory `(B, L, d)`.
    pub fn forward(&self, src: &Tensor, pos: Option<&Tensor>, train: bool) -> Result<Tensor> {
        let mut x = src.clone();
        for layer in &self.layers {
            x = layer.forward(&x, pos, train)?;
        }
        match &self.norm {
            Some(n) => n.forward(&x),
            None => Ok(x),
        }
    }
}

/// The decoder stack with its final `norm`.
#[derive(Debug, Clone)]
pub struct TransformerDecoder {
    /// The decoder layers (public so two-stage decoding can interleave box refinement).
    pub layers: Vec<TransformerDecoderLayer>,
    /// The final norm applied to every returned layer output.
    pub norm: LayerNorm,
}

impl TransformerDecoder {
    /// Loads `layers.{i}` and `norm` under `vb` (`transformer.decoder`).
    pub fn new(cfg: &TransformerConfig, vb: VarBuilder) -> Result<Self> {
        let layers = (0..cfg.num_decoder_layers)
            .map(|i| TransformerDecoderLayer::new(cfg, vb.pp("layers").pp(i)))
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            layers,
            norm: LayerNorm::new(cfg.d_model, LN_EPS, vb.pp("norm"))?,
        })
    }

    /// `return_intermediate`: every layer's output through `norm`, stacked `(L, B, Q, d)`.
    pub fn forward(
        &self,
        tgt: &Tensor,
        memory: &Tensor,
        pos: Option<&Tensor>,
        query_pos: Option<&Tensor>,
        train: bool,
    ) -> Result<Tensor> {
        let mut x = tgt.clone();
        let mut out = Vec::with_capacity(self.layers.len());
        for layer in &self.layers {
            x = layer.forward(&x, memory, pos, query_pos, train)?;
            out.push(self.norm.forward(&x)?);
        }
        Tensor::stack(&out, 0)
    }
}

/// Encoder + decoder, as DETR's `Transformer` (keys under `transformer.`).
#[derive(Debug, Clone)]
pub struct Transformer {
    /// `transformer.encoder`.
    pub encoder: TransformerEncoder,
    /// `transformer.decoder`.
    pub decoder: TransformerDecoder,
}

impl Transformer {
    /// Loads `encoder` and `decoder` under `vb` (`transformer`).
    pub fn new(cfg: &TransformerConfig, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            encoder: TransformerEncoder::new(cfg, vb.pp("encoder"))?,
            decoder: TransformerDecoder::new(cfg, vb.pp("decoder"))?,
        })
    }
}
