//! One dense graph-transformer layer: `MultiHeadAttentionLayer` and
//! `GraphTransformerLayerDense` of the D3G code (`models/graph_transformer_dense.py`).
//!
//! Order of operations, as the reference code (not the paper's text):
//! 1. `Q, K, V` on the nodes and `proj_e` on the edges, all without bias, heads split as
//!    `(H C)` in the feature dimension (z = F / S per head);
//! 2. `score_ij = Q_i ⊙ K_j / √z ⊙ proj_e(e_ij)` (unsummed: this is the edge output);
//! 3. `attn = softmax(clamp(Σ_c score, -5, 5))` **over i** (dim 2 of `B×S×N×N`), then
//!    `h_i = Σ_j attn_ij V_j`;
//! 4. dropout, `O_h` / `O_e` (with bias), residual, `norm1_*`;
//! 5. `FFN_*_layer1` (F→2F), ReLU, dropout, `FFN_*_layer2` (2F→F), residual, `norm2_*`.
//!
//! Norms are LayerNorm (eps 1e-5) as the head builds them, or identity with
//! `layer_norm: false`. On the CPU without active dropout, steps 1–5 of the edge stream run
//! as one op ([`fused::edge_stream`]); the node stream always runs in candle ops.

use candle_core::{Module, Result, Tensor, D};
use candle_nn::{Init, VarBuilder};

use super::fused;
use super::GraphHeadConfig;
use crate::mlp::{linear_with, Linear};
use crate::ops::dropout;

/// `torch.nn.LayerNorm`'s default epsilon.
const LN_EPS: f64 = 1e-5;

/// The bias of a layer built with one.
fn bias_of(l: &Linear) -> Result<&Tensor> {
    l.bias()
        .ok_or_else(|| candle_core::Error::Msg("linear layer without bias".into()))
}

/// `nn.LayerNorm(F)` or `nn.Identity()`.
#[derive(Debug, Clone)]
struct Norm(Option<(Tensor, Tensor)>);

impl Norm {
    fn new(dim: usize, layer_norm: bool, vb: VarBuilder) -> Result<Self> {
        if !layer_norm {
            return Ok(Self(None));
        }
        let w = vb.get_with_hints(dim, "weight", Init::Const(1.0))?;
        let b = vb.get_with_hints(dim, "bias", Init::Const(0.0))?;
        Ok(Self(Some((w, b))))
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        match &self.0 {
            Some((w, b)) => crate::fused::layer_norm(x, w, b, LN_EPS),
            None => Ok(x.clone()),
        }
    }

    fn params(&self) -> Option<(&Tensor, &Tensor)> {
        self.0.as_ref().map(|(w, b)| (w, b))
    }
}

/// `MultiHeadAttentionLayer`: dense edge-aware attention (parameters `Q, K, V, proj_e`).
#[derive(Debug, Clone)]
pub struct MultiHeadAttentionLayer {
    q: Linear,
    k: Linear,
    v: Linear,
    proj_e: Linear,
    num_heads: usize,
    head_dim: usize,
}

impl MultiHeadAttentionLayer {
    /// Builds the attention of width `cfg.hidden_dim` with `cfg.num_heads` heads under `vb`.
    pub fn new(cfg: &GraphHeadConfig, vb: VarBuilder) -> Result<Self> {
        let f = cfg.hidden_dim;
        Ok(Self {
            q: linear_with(f, f, false, vb.pp("Q"))?,
            k: linear_with(f, f, false, vb.pp("K"))?,
            v: linear_with(f, f, false, vb.pp("V"))?,
            proj_e: linear_with(f, f, false, vb.pp("proj_e"))?,
            num_heads: cfg.num_heads,
            head_dim: f / cfg.num_heads.max(1),
        })
    }

    /// `h: (B, N, F)`, `e: (B, N, N, F)` → `(h_out (B, N, F), e_out (B, N, N, F))`.
    pub fn forward(&self, h: &Tensor, e: &Tensor) -> Result<(Tensor, Tensor)> {
        let (b, n, _) = h.dims3()?;
        let (s, z) = (self.num_heads, self.head_dim);
        let q = self.q.forward(h)?;
        let k = self.k.forward(h)?;
        let p = self.proj_e.forward(e)?;
        let e_out = fused::pairwise_score(&q, &k, &p, self.scale())?;
        // Σ over the channels of each head.
        let sums = e_out.reshape((b, n, n, s, z))?.sum(4)?;
        Ok((self.attend(h, &sums)?, e_out))
    }

    /// `1/√z`, the score's scale.
    fn scale(&self) -> f64 {
        1.0 / (self.head_dim as f64).sqrt()
    }

    /// `h_out` from the per-head score sums `(B, Ni, Nj, S)`: softmax over i of the clamped
    /// sums, applied to `V(h)`.
    fn attend(&self, h: &Tensor, sums: &Tensor) -> Result<Tensor> {
        let (b, n, f) = h.dims3()?;
        let (s, z) = (self.num_heads, self.head_dim);
        let score = sums.permute((0, 3, 1, 2))?.clamp(-5f32, 5f32)?;
        // Normalised over i (dim 2), exactly as `softmax(score, dim=2)` in the reference.
        let attn = crate::ops::softmax(&score, D::Minus2)?;
        let v = self.v.forward(h)?;
        let v = v.reshape((b, n, s, z))?.transpose(1, 2)?.contiguous()?;
        attn.matmul(&v)?.transpose(1, 2)?.reshape((b, n, f))
    }
}

/// `GraphTransformerLayerDense` with residual connections (as the head builds it).
#[derive(Debug, Clone)]
pub struct GraphTransformerLayer {
    attention: MultiHeadAttentionLayer,
    o_h: Linear,
    o_e: Linear,
    norm1_h: Norm,
    norm1_e: Norm,
    ffn_h_layer1: Linear,
    ffn_h_layer2: Linear,
    ffn_e_layer1: Linear,
    ffn_e_layer2: Linear,
    norm2_h: Norm,
    norm2_e: Norm,
    dropout: f32,
}

impl GraphTransformerLayer {
    /// Builds one layer of width `cfg.hidden_dim` under `vb` (e.g.
    /// `graph_embed.graph_transformer_layers.0`).
    pub fn new(cfg: &GraphHeadConfig, vb: VarBuilder) -> Result<Self> {
        let f = cfg.hidden_dim;
        let ln = cfg.layer_norm;
        Ok(Self {
            attention: MultiHeadAttentionLayer::new(cfg, vb.pp("attention"))?,
            o_h: linear_with(f, f, true, vb.pp("O_h"))?,
            o_e: linear_with(f, f, true, vb.pp("O_e"))?,
            norm1_h: Norm::new(f, ln, vb.pp("norm1_h"))?,
            norm1_e: Norm::new(f, ln, vb.pp("norm1_e"))?,
            ffn_h_layer1: linear_with(f, 2 * f, true, vb.pp("FFN_h_layer1"))?,
            ffn_h_layer2: linear_with(2 * f, f, true, vb.pp("FFN_h_layer2"))?,
            ffn_e_layer1: linear_with(f, 2 * f, true, vb.pp("FFN_e_layer1"))?,
            ffn_e_layer2: linear_with(2 * f, f, true, vb.pp("FFN_e_layer2"))?,
            norm2_h: Norm::new(f, ln, vb.pp("norm2_h"))?,
            norm2_e: Norm::new(f, ln, vb.pp("norm2_e"))?,
            dropout: cfg.dropout,
        })
    }

    /// `h: (B, N, F)`, `e: (B, N, N, F)` → updated `(h, e)`; dropout only when `train`.
    ///
    /// On the CPU, without active dropout, the edge stream runs as one fused op
    /// ([`fused::edge_stream`]); otherwise as [`Self::forward_unfused`].
    pub fn forward(&self, h: &Tensor, e: &Tensor, train: bool) -> Result<(Tensor, Tensor)> {
        let dropout_active = train && self.dropout > 0.0;
        let fusable = crate::fused::runs_fused(e) && e.elem_count() > 0;
        if dropout_active || !fusable {
            return self.forward_unfused(h, e, train);
        }
        let att = &self.attention;
        let q = att.q.forward(h)?;
        let k = att.k.forward(h)?;
        let weights = fused::EdgeStreamWeights {
            proj_e: att.proj_e.weight(),
            o_e: (self.o_e.weight(), bias_of(&self.o_e)?),
            norm1: self.norm1_e.params(),
            ffn1: (self.ffn_e_layer1.weight(), bias_of(&self.ffn_e_layer1)?),
            ffn2: (self.ffn_e_layer2.weight(), bias_of(&self.ffn_e_layer2)?),
            norm2: self.norm2_e.params(),
        };
        let (e2, sums) =
            fused::edge_stream(e, &q, &k, &weights, att.num_heads, att.scale(), LN_EPS)?;
        let h2 = self.node_update(h, &att.attend(h, &sums)?, train)?;
        Ok((h2, e2))
    }

    /// The layer in separate ops (each fused kernel on its own), with dropout: the path
    /// for training with dropout and for other devices, and the fused path's reference.
    pub fn forward_unfused(&self, h: &Tensor, e: &Tensor, train: bool) -> Result<(Tensor, Tensor)> {
        let p = self.dropout;
        let (h_attn, e_attn) = self.attention.forward(h, e)?;
        let h2 = self.node_update(h, &h_attn, train)?;
        let e_attn = dropout(&e_attn, p, train)?;
        let e1 = self
            .norm1_e
            .forward(&self.o_e.forward_residual(&e_attn, e)?)?;
        let e2 = dropout(&self.ffn_e_layer1.forward_relu(&e1)?, p, train)?;
        let e2 = self
            .norm2_e
            .forward(&self.ffn_e_layer2.forward_residual(&e2, &e1)?)?;
        Ok((h2, e2))
    }

    /// The node stream after the attention: dropout, `O_h`, residual, `norm1_h`, FFN,
    /// residual, `norm2_h`.
    fn node_update(&self, h: &Tensor, h_attn: &Tensor, train: bool) -> Result<Tensor> {
        let p = self.dropout;
        let h_attn = dropout(h_attn, p, train)?;
        let h1 = self
            .norm1_h
            .forward(&self.o_h.forward_residual(&h_attn, h)?)?;
        let h2 = dropout(&self.ffn_h_layer1.forward_relu(&h1)?, p, train)?;
        self.norm2_h
            .forward(&self.ffn_h_layer2.forward_residual(&h2, &h1)?)
    }
}
