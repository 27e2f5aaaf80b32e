//! EGTR's relation head: relations read from the self-attention of every decoder layer.
//!
//! Im et al., CVPR 2024, "EGTR: Extracting Graph from Transformer for Scene Graph
//! Generation"; this follows the official code (naver-ai/egtr `model/egtr.py`,
//! `DetrForSceneGraphGeneration`) on a Deformable DETR detector. For decoder layer
//! `l = 1…L`, `q_l` and `k_l` are that layer's self-attention query and key of
//! `h_{l−1} + p` (heads concatenated, without the `1/sqrt(d_head)` query scale; see
//! [`crate::deformable::detector::DeformableDetr::self_attention_qk`]). Pair `(i, j)` gets
//! `L + 1` terms of `2d` features:
//!
//! - `R_l(i, j) = [proj_q[l](q_l[i]); proj_k[l](k_l[j])]` for every layer,
//! - `R_{L+1}(i, j) = [final_sub_proj(h_L[i]); final_obj_proj(h_L[j])]`;
//!
//! a gate shared by all terms, `g_t(i, j) = σ(rel_predictor_gate(R_t(i, j)))` (`Linear(2d,
//! 1)`), fuses them into `Z_ij = Σ_t g_t(i, j)·R_t(i, j)`; the relation logit is
//! `rel_predictor(Z_ij)` and the connectivity logit `connectivity_layer(Z_ij)`, two MLPs
//! `2d → d → d → 1` with ReLU (`DeformableDetrMLPPredictionHead`). Row i is the subject,
//! column j the object.
//!
//! **Computed without `Q × Q × (L+1) × 2d`.** The gate is linear in `R` before its sigmoid
//! and the first layer of both MLPs is linear in `Z`, so with `W = [W_a, W_b]` split into
//! the subject and object halves: `gate_t(i, j) = w_a·a_t[i] + w_b·b_t[j] + c` and
//! `W·Z_ij = Σ_t g_t(i, j)·(W_a·a_t[i]) + Σ_t g_t(i, j)·(W_b·b_t[j])`. Both sums are batched
//! products of the `(L+1)`-wide gate rows with per-query projections, one batched over i,
//! one over j; the largest tensor is the first MLP layer's `Q × Q × 2d` output (both MLPs
//! side by side), the size the reference's second layers work on anyway. Exact: the unit
//! tests compare it with the formula above in f64.
//!
//! **D3GD adaptation** (the paper is silent on all of these; the choices are ours):
//!
//! - one relation class (`num_rel_labels = 1`): `rel[i][j]` is "query i lies on query j",
//!   the reference orientation of [`crate::d3g::D3gOutput::graph_logits`], trained against
//!   `A[i][j]` with A in that orientation;
//! - the edge probability is `σ(rel)·σ(conn)` ([`EdgeProbability`]; EGTR ranks its triplets
//!   by this product, the protocol's threshold of 0.5 is then applied to it);
//! - no frequency bias: the official training script adds a log-count table of subject and
//!   object classes, counted from the training set, which this head leaves out (its
//!   counts would have to come from the data, and D3GD has one relation class);
//! - no relation logits for the earlier decoder layers (EGTR has none either): the head's
//!   output is one layer, the last.
//! - detection scores are [`crate::d3g::postprocess`]'s for the detector's class head: the
//!   largest sigmoid of the sigmoid head ([`crate::config::D3gConfig::egtr_r50`]), where
//!   EGTR's own evaluation takes a softmax over the logits; all `Q` queries are kept, and
//!   the protocol's score filter of 0.5 then applies to these scores;
//! - the query count and the training schedule (see the presets).
//!
//! Parameter names are the official ones: `proj_q.{l}`, `proj_k.{l}`, `final_sub_proj`,
//! `final_obj_proj`, `rel_predictor_gate`, `rel_predictor.layers.{0,1,2}`,
//! `connectivity_layer.layers.{0,1,2}`, each `.weight` / `.bias`, at the model root (the
//! official model keeps them beside its detector). Initialisation as the official
//! `_init_weights`: weights normal with standard deviation 0.02, biases 0.

use candle_core::{DType, Module, Tensor, D};
use candle_nn::{Init, VarBuilder};
use serde::{Deserialize, Serialize};

use crate::mlp::Linear;
use crate::{ModelError, Result};

/// Standard deviation of the weights at initialisation (the official `init_std`).
const INIT_STD: f64 = 0.02;

/// The state-dict prefixes of the head's parameters (each followed by `.`).
pub const PARAMETER_PREFIXES: [&str; 7] = [
    "proj_q.",
    "proj_k.",
    "final_sub_proj.",
    "final_obj_proj.",
    "rel_predictor_gate.",
    "rel_predictor.",
    "connectivity_layer.",
];

/// How the head's two logits become the probability of an edge.
///
/// *Unverified*: EGTR scores a triplet by the product of its relation and connectivity
/// probabilities (and the two objects' scores); how the D3G paper turned that into its
/// thresholded graph is not stated, so the product is our choice and the relation alone
/// the alternative.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EdgeProbability {
    /// `σ(rel)·σ(conn)`.
    #[default]
    RelationTimesConnectivity,
    /// `σ(rel)`; the connectivity head is trained but not read.
    Relation,
}

/// The EGTR head's settings. Its widths follow the detector (`d = detr.hidden_dim`, as
/// `d_model` in the official head).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EgtrConfig {
    /// How [`crate::d3g::D3gOutput::graph_logits`] combines the two logits.
    #[serde(default)]
    pub edge_probability: EdgeProbability,
}

/// The relation head's raw logits, `(B, Q, Q)` each, reference orientation (`[i][j]`:
/// subject query i lies on object query j).
#[derive(Debug, Clone)]
pub struct RelationLogits {
    /// `rel_predictor`'s logit.
    pub relation: Tensor,
    /// `connectivity_layer`'s logit (any relation between i and j, in this order).
    pub connectivity: Tensor,
}

impl RelationLogits {
    /// Both logits cast to `dtype` (differentiably).
    pub fn to_dtype(&self, dtype: DType) -> Result<Self> {
        Ok(Self {
            relation: self.relation.to_dtype(dtype)?,
            connectivity: self.connectivity.to_dtype(dtype)?,
        })
    }

    /// The edge logit `logit(p)` of the probability `rule` gives, `(B, Q, Q)`
    /// ([`edge_logits`]).
    pub fn edge_logits(&self, rule: EdgeProbability) -> Result<Tensor> {
        match rule {
            EdgeProbability::Relation => Ok(self.relation.clone()),
            EdgeProbability::RelationTimesConnectivity => {
                edge_logits(&self.relation, &self.connectivity)
            }
        }
    }
}

/// `logit(σ(r)·σ(c))`, element-wise and stable for logits of any size: with
/// `log σ(x) = −softplus(−x)`, `log p = log σ(r) + log σ(c)` and, since
/// `1 − σ(r)σ(c) = σ(−r) + σ(−c)·σ(r)` (a sum of positive terms, no cancellation),
/// `log(1 − p) = logaddexp(log σ(−r), log σ(−c) + log σ(r))`.
pub fn edge_logits(relation: &Tensor, connectivity: &Tensor) -> Result<Tensor> {
    let ls = crate::ops::log_sigmoid;
    let (r, c) = (relation, connectivity);
    let (ls_r, ls_c) = (ls(r)?, ls(c)?);
    let log_p = (&ls_r + &ls_c)?;
    let x = ls(&r.neg()?)?;
    let y = (ls(&c.neg()?)? + &ls_r)?;
    let (hi, lo) = (x.maximum(&y)?, x.minimum(&y)?);
    let log_q = (&hi + ((lo - &hi)?.exp()? + 1.0)?.log()?)?;
    Ok((log_p - log_q)?)
}

/// A `Linear(i, o)` initialised as the official head: weight `N(0, 0.02²)`, bias 0.
fn linear(i: usize, o: usize, vb: VarBuilder) -> candle_core::Result<Linear> {
    let w = vb.get_with_hints(
        (o, i),
        "weight",
        Init::Randn {
            mean: 0.0,
            stdev: INIT_STD,
        },
    )?;
    let b = vb.get_with_hints(o, "bias", Init::Const(0.0))?;
    Ok(Linear::new(w, Some(b)))
}

/// `DeformableDetrMLPPredictionHead(2d, d, 1, 3)` under `vb` (`layers.{0,1,2}`).
fn mlp(d: usize, vb: VarBuilder) -> candle_core::Result<[Linear; 3]> {
    let vb = vb.pp("layers");
    Ok([
        linear(2 * d, d, vb.pp(0))?,
        linear(d, d, vb.pp(1))?,
        linear(d, 1, vb.pp(2))?,
    ])
}

/// The EGTR relation head (parameters at the model root, see the module docs).
#[derive(Debug, Clone)]
pub struct EgtrHead {
    proj_q: Vec<Linear>,
    proj_k: Vec<Linear>,
    final_sub_proj: Linear,
    final_obj_proj: Linear,
    rel_predictor_gate: Linear,
    rel_predictor: [Linear; 3],
    connectivity_layer: [Linear; 3],
    cfg: EgtrConfig,
    d: usize,
}

impl EgtrHead {
    /// Loads (or initialises) the head for `layers` decoder layers of width `d` under `vb`
    /// (the model root).
    pub fn new(cfg: &EgtrConfig, d: usize, layers: usize, vb: VarBuilder) -> Result<Self> {
        if d == 0 || layers == 0 {
            return Err(ModelError::Config {
                field: "relation_head.egtr".into(),
                reason: format!(
                    "needs a decoder of positive width and depth, got d = {d}, {layers} layers"
                ),
            });
        }
        let per_layer = |name: &str| -> candle_core::Result<Vec<Linear>> {
            (0..layers)
                .map(|l| linear(d, d, vb.pp(name).pp(l)))
                .collect()
        };
        Ok(Self {
            proj_q: per_layer("proj_q")?,
            proj_k: per_layer("proj_k")?,
            final_sub_proj: linear(d, d, vb.pp("final_sub_proj"))?,
            final_obj_proj: linear(d, d, vb.pp("final_obj_proj"))?,
            rel_predictor_gate: linear(2 * d, 1, vb.pp("rel_predictor_gate"))?,
            rel_predictor: mlp(d, vb.pp("rel_predictor"))?,
            connectivity_layer: mlp(d, vb.pp("connectivity_layer"))?,
            cfg: *cfg,
            d,
        })
    }

    /// The configuration the head was built with.
    pub fn config(&self) -> &EgtrConfig {
        &self.cfg
    }

    /// The per-term subject and object features `a_t`, `b_t`, stacked `(B, L+1, Q, d)`
    /// each, from every layer's self-attention `(q_l, k_l)` `(B, Q, d)` and the last
    /// decoder output `last` `(B, Q, d)`.
    fn terms(&self, qk: &[(Tensor, Tensor)], last: &Tensor) -> Result<(Tensor, Tensor)> {
        let (b, q, d) = last.dims3()?;
        let bad = |reason: String| ModelError::Input {
            what: "EGTR head inputs".into(),
            reason,
        };
        if d != self.d {
            return Err(bad(format!("width {d}, the head was built for {}", self.d)));
        }
        if qk.len() != self.proj_q.len() {
            return Err(bad(format!(
                "{} layers of self-attention, the head was built for {}",
                qk.len(),
                self.proj_q.len()
            )));
        }
        let mut subjects = Vec::with_capacity(qk.len() + 1);
        let mut objects = Vec::with_capacity(qk.len() + 1);
        for ((query, key), (proj_q, proj_k)) in qk.iter().zip(self.proj_q.iter().zip(&self.proj_k))
        {
            for t in [query, key] {
                if t.dims() != [b, q, d] {
                    return Err(bad(format!(
                        "self-attention query/key of shape {:?}, expected [{b}, {q}, {d}]",
                        t.dims()
                    )));
                }
            }
            subjects.push(proj_q.forward(query)?);
            objects.push(proj_k.forward(key)?);
        }
        subjects.push(self.final_sub_proj.forward(last)?);
        objects.push(self.final_obj_proj.forward(last)?);
        Ok((Tensor::stack(&subjects, 1)?, Tensor::stack(&objects, 1)?))
    }

    /// The relation and connectivity logits `(B, Q, Q)` from every decoder layer's
    /// self-attention query and key `qk[l] = (q_l, k_l)`, `(B, Q, d)` each, first layer to
    /// last, and the last decoder output `last` `(B, Q, d)`.
    pub fn forward(&self, qk: &[(Tensor, Tensor)], last: &Tensor) -> Result<RelationLogits> {
        let (a, b_feat) = self.terms(qk, last)?;
        let (b, t, q, d) = a.dims4()?;
        if b * q == 0 {
            let zeros = Tensor::zeros((b, q, q), a.dtype(), a.device())?;
            return Ok(RelationLogits {
                relation: zeros.clone(),
                connectivity: zeros,
            });
        }
        // Gate: σ(w_a·a_t[i] + w_b·b_t[j] + c), (B, T, Q, Q).
        let gw = self.rel_predictor_gate.weight();
        let (wa, wb) = (gw.narrow(1, 0, d)?, gw.narrow(1, d, d)?);
        let u = a.broadcast_matmul(&wa.t()?)?; // (B, T, Q, 1)
        let v = b_feat.broadcast_matmul(&wb.t()?)?.transpose(2, 3)?; // (B, T, 1, Q)
        let mut logit = u.broadcast_add(&v)?;
        if let Some(c) = self.rel_predictor_gate.bias() {
            logit = logit.broadcast_add(&c.reshape((1, 1, 1, 1))?)?;
        }
        let gate = candle_nn::ops::sigmoid(&logit)?;
        // The first layers of both MLPs side by side: W (2d, 2d) = [W_a, W_b].
        let (r0, c0) = (&self.rel_predictor[0], &self.connectivity_layer[0]);
        let w1 = Tensor::cat(&[r0.weight(), c0.weight()], 0)?;
        let (w1a, w1b) = (w1.narrow(1, 0, d)?, w1.narrow(1, d, d)?);
        let h = w1.dim(0)?;
        // Per-query projections, batched by query: (B·Q, T, 2d).
        let pa = a
            .broadcast_matmul(&w1a.t()?)?
            .transpose(1, 2)?
            .reshape((b * q, t, h))?;
        let pb = b_feat
            .broadcast_matmul(&w1b.t()?)?
            .transpose(1, 2)?
            .reshape((b * q, t, h))?;
        // Σ_t g_t(i, j)·W_a·a_t[i]: the gate rows of subject i, (B·Q_i, Q_j, T) @ (B·Q_i, T, 2d).
        let g_by_i = gate.permute((0, 2, 3, 1))?.reshape((b * q, q, t))?;
        let from_subject = g_by_i.matmul(&pa)?.reshape((b, q, q, h))?;
        // Σ_t g_t(i, j)·W_b·b_t[j]: batched over object j, then back to (B, Q_i, Q_j, 2d).
        let g_by_j = gate.permute((0, 3, 2, 1))?.reshape((b * q, q, t))?;
        let from_object = g_by_j.matmul(&pb)?.reshape((b, q, q, h))?.transpose(1, 2)?;
        let mut hidden = (from_subject + from_object)?;
        let biases: Vec<Tensor> = [r0.bias(), c0.bias()]
            .into_iter()
            .flatten()
            .cloned()
            .collect();
        if biases.len() == 2 {
            hidden = hidden.broadcast_add(&Tensor::cat(&biases, 0)?)?;
        }
        let hidden = hidden.relu()?;
        let rest = |layers: &[Linear; 3], start: usize| -> Result<Tensor> {
            let x = hidden.narrow(D::Minus1, start, d)?.contiguous()?;
            let x = layers[1].forward_relu(&x)?;
            Ok(layers[2].forward(&x)?.squeeze(D::Minus1)?)
        };
        Ok(RelationLogits {
            relation: rest(&self.rel_predictor, 0)?,
            connectivity: rest(&self.connectivity_layer, d)?,
        })
    }
}

#[cfg(test)]
mod tests;
