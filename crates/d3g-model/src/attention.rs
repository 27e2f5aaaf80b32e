//! `torch.nn.MultiheadAttention` as DETR uses it.
//!
//! Parameters `in_proj_weight` (3d, d), `in_proj_bias` (3d) hold the q/k/v projections fused,
//! `out_proj.{weight,bias}` the output projection; q/k/v are `narrow`ed out of the fused
//! tensors, so a PyTorch state dict loads as is. Inputs are batch-first `(B, L, d)` (DETR
//! is sequence-first; the layout is ours, the arithmetic is torch's): `q` is scaled by
//! `1/sqrt(d/h)`, attention is a differentiable softmax over keys (`ops::softmax`, never the
//! fused kernel, which drops gradients), dropout acts on the attention weights in training.

use candle_core::{Module, Result, Tensor, D};
use candle_nn::{Init, VarBuilder};

use crate::mlp::{xavier, Linear};
use crate::ops;

/// Multi-head attention with torch's parameter layout.
#[derive(Debug, Clone)]
pub struct MultiheadAttention {
    q_proj: Linear,
    k_proj: Linear,
    v_proj: Linear,
    out_proj: Linear,
    num_heads: usize,
    head_dim: usize,
    dropout: f32,
}

impl MultiheadAttention {
    /// Loads `in_proj_weight`, `in_proj_bias`, `out_proj.*` under `vb` (xavier weights, zero
    /// biases, as DETR initialises them).
    pub fn new(embed_dim: usize, num_heads: usize, dropout: f32, vb: VarBuilder) -> Result<Self> {
        if num_heads == 0 || !embed_dim.is_multiple_of(num_heads) {
            candle_core::bail!("embed_dim {embed_dim} is not divisible by num_heads {num_heads}");
        }
        let d = embed_dim;
        let w = vb.get_with_hints((3 * d, d), "in_proj_weight", xavier(d, 3 * d))?;
        let b = vb.get_with_hints(3 * d, "in_proj_bias", Init::Const(0.0))?;
        let part = |i: usize| -> Result<Linear> {
            Ok(Linear::new(
                w.narrow(0, i * d, d)?,
                Some(b.narrow(0, i * d, d)?),
            ))
        };
        let out_vb = vb.pp("out_proj");
        let out_w = out_vb.get_with_hints((d, d), "weight", xavier(d, d))?;
        let out_b = out_vb.get_with_hints(d, "bias", Init::Const(0.0))?;
        Ok(Self {
            q_proj: part(0)?,
            k_proj: part(1)?,
            v_proj: part(2)?,
            out_proj: Linear::new(out_w, Some(out_b)),
            num_heads,
            head_dim: d / num_heads,
            dropout,
        })
    }

    /// The query and key in-projections `W_q·query + b_q`, `W_k·key + b_k` (heads
    /// concatenated, `(B, L, d)` each), without the `1/sqrt(d/h)` scale that
    /// [`MultiheadAttention::forward`] applies to the query: the values EGTR reads its
    /// relations from ([`crate::egtr`]).
    pub fn in_projections_qk(&self, query: &Tensor, key: &Tensor) -> Result<(Tensor, Tensor)> {
        Ok((self.q_proj.forward(query)?, self.k_proj.forward(key)?))
    }

    /// `(B, Lq, d)` queries attend over `(B, Lk, d)` keys / values → `(B, Lq, d)`.
    pub fn forward(
        &self,
        query: &Tensor,
        key: &Tensor,
        value: &Tensor,
        train: bool,
    ) -> Result<Tensor> {
        self.forward_masked(query, key, value, None, train)
    }

    /// [`MultiheadAttention::forward`] with an additive `mask` on the attention scores,
    /// broadcast from `(B or 1, 1 or h, Lq, Lk)` (torch's float `attn_mask`): a large
    /// negative value hides a key from a query.
    pub fn forward_masked(
        &self,
        query: &Tensor,
        key: &Tensor,
        value: &Tensor,
        mask: Option<&Tensor>,
        train: bool,
    ) -> Result<Tensor> {
        let (b, lq, d) = query.dims3()?;
        let lk = key.dim(1)?;
        let heads = |x: Tensor, l: usize| -> Result<Tensor> {
            x.reshape((b, l, self.num_heads, self.head_dim))?
                .transpose(1, 2)?
                .contiguous()
        };
        let scale = 1.0 / (self.head_dim as f64).sqrt();
        let q = heads((self.q_proj.forward(query)? * scale)?, lq)?;
        let k = heads(self.k_proj.forward(key)?, lk)?;
        let v = heads(self.v_proj.forward(value)?, lk)?;
        let mut scores = q.matmul(&k.t()?.contiguous()?)?;
        if let Some(mask) = mask {
            scores = scores.broadcast_add(&mask.to_dtype(scores.dtype())?)?;
        }
        let attn = ops::dropout(&ops::softmax(&scores, D::Minus1)?, self.dropout, train)?;
        let out = attn.matmul(&v)?.transpose(1, 2)?.reshape((b, lq, d))?;
        self.out_proj.forward(&out)
    }
}
