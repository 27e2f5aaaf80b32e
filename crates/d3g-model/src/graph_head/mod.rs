//! The D3G graph head: a dense graph transformer over the decoder queries that predicts,
//! for every ordered pair of queries, whether one object lies on the other.
//!
//! Rabino & Tommasi 2024, "A Modern Take on Visual Relationship Reasoning for Grasp
//! Planning"; this follows the reference code (`DenseGraphTransformerHead` in
//! `models/detr_gheads.py` of paolotron/D3G) where it differs from the paper:
//!
//! - node features: `proj_node_input` (F0 → F, with bias);
//! - edge features: `proj_e1`, `proj_e2` (with bias) combined pairwise — `concat`
//!   (`e_ij = [e1_i, e2_j]`, each F/2, no further mapping) or `sum` / `diff` / `mul`
//!   (`e_ij = e1_j ∘ e2_i`, each F, the reference's broadcasting order);
//! - `L` [`GraphTransformerLayer`]s (see [`layer`]), LayerNorm, residuals;
//! - `edge_cls`: DETR's 3-layer MLP F → F/2 → F/2 → 1 on the final edge features.
//!
//! - optionally ([`GraphHeadConfig::pair_features`], off in the paper's presets) hand-made
//!   geometry of each ordered pair of boxes ([`pair_geometry`]) through a 2-layer MLP
//!   `pair_embed` (P → F → F, output layer zero-initialised so the head starts as the
//!   paper's) added to the initial edge features.
//!
//! The head runs on every decoder layer's output at once (deep supervision): `hs`
//! `(L, B, N, F0)` → raw logits `(L, B, N, N)` where `logit[i][j]` scores "query i lies on
//! query j" (reference orientation). [`blocked_by_logits`] is the single place that turns it
//! into this project's `graph[i][j] = 1 ⇔ i is blocked by j` convention.
//!
//! Parameter names are the reference state-dict keys under `graph_embed.`, e.g.
//! `graph_embed.graph_transformer_layers.0.attention.Q.weight`.

pub mod fused;
pub mod layer;
pub mod pair_geometry;
pub mod parity;

use candle_core::{Module, Tensor};
use candle_nn::{Init, VarBuilder};
use serde::{Deserialize, Serialize};

use crate::error::{ModelError, Result};
use crate::mlp::{linear_with, Linear};
pub use layer::{GraphTransformerLayer, MultiHeadAttentionLayer};
pub use pair_geometry::{PairFeatures, PairInputs};

/// How the initial edge features are built from the two edge projections.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum EdgeInit {
    /// `e_ij = [proj_e1(x_i), proj_e2(x_j)]`, each half of the width (the paper's default).
    Concat,
    /// `e_ij = proj_e1(x_j) + proj_e2(x_i)`.
    Sum,
    /// `e_ij = proj_e1(x_j) - proj_e2(x_i)`.
    Diff,
    /// `e_ij = proj_e1(x_j) · proj_e2(x_i)`.
    Mul,
}

impl EdgeInit {
    /// The reference's `EDGE_FEATURES` string.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Concat => "concat",
            Self::Sum => "sum",
            Self::Diff => "diff",
            Self::Mul => "mul",
        }
    }
}

impl std::str::FromStr for EdgeInit {
    type Err = ModelError;

    fn from_str(s: &str) -> Result<Self> {
        match s {
            "concat" => Ok(Self::Concat),
            "sum" => Ok(Self::Sum),
            "diff" => Ok(Self::Diff),
            "mul" => Ok(Self::Mul),
            other => Err(config_error(
                "edge_init",
                format!(
                    "unknown edge initialisation {other:?} (expected concat, sum, diff or mul)"
                ),
            )),
        }
    }
}

/// Hyper-parameters of the graph head (`MODEL.GRAPH_HEAD` of the reference config).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GraphHeadConfig {
    /// Width F0 of the decoder output `hs`.
    pub in_dim: usize,
    /// Width F of node and edge features (`HIDDEN_DIM`).
    pub hidden_dim: usize,
    /// Attention heads S (`NUM_HEADS`).
    pub num_heads: usize,
    /// Graph-transformer layers (`NUM_LAYERS`).
    pub num_layers: usize,
    /// Edge initialisation (`EDGE_FEATURES`).
    pub edge_init: EdgeInit,
    /// LayerNorm after each residual (the reference head always sets it); identity otherwise.
    pub layer_norm: bool,
    /// Dropout probability inside the layers (training only).
    pub dropout: f32,
    /// Pair geometry added to the initial edge features ([`pair_geometry`]); `none` (the
    /// default, and the paper's head) adds no parameter.
    #[serde(default)]
    pub pair_features: PairFeatures,
}

fn config_error(field: &str, reason: String) -> ModelError {
    ModelError::Config {
        field: field.to_string(),
        reason,
    }
}

impl GraphHeadConfig {
    /// The paper's head (`configs/detr_graphdense.yaml`): F = 256, 2 heads, 2 layers, concat,
    /// on a 256-wide decoder.
    pub fn d3g() -> Self {
        Self {
            in_dim: 256,
            hidden_dim: 256,
            num_heads: 2,
            num_layers: 2,
            edge_init: EdgeInit::Concat,
            layer_norm: true,
            dropout: 0.0,
            pair_features: PairFeatures::None,
        }
    }

    /// A small head for CPU training on a `in_dim`-wide decoder: F = 128, 2 heads, 2 layers,
    /// concat, no dropout.
    pub fn cpu_small(in_dim: usize) -> Self {
        Self {
            in_dim,
            hidden_dim: 128,
            ..Self::d3g()
        }
    }

    /// Checks every rule; the first broken one is returned.
    pub fn validate(&self) -> Result<()> {
        if self.in_dim == 0 {
            return Err(config_error("in_dim", "must be positive".into()));
        }
        if self.hidden_dim < 2 {
            return Err(config_error(
                "hidden_dim",
                format!(
                    "must be at least 2 (edge_cls has hidden_dim / 2 units), got {}",
                    self.hidden_dim
                ),
            ));
        }
        if self.num_heads == 0 {
            return Err(config_error("num_heads", "must be positive".into()));
        }
        if !self.hidden_dim.is_multiple_of(self.num_heads) {
            return Err(config_error(
                "num_heads",
                format!(
                    "hidden_dim {} is not divisible by num_heads {}",
                    self.hidden_dim, self.num_heads
                ),
            ));
        }
        if self.edge_init == EdgeInit::Concat && !self.hidden_dim.is_multiple_of(2) {
            return Err(config_error(
                "hidden_dim",
                format!(
                    "concat edge init needs an even hidden_dim, got {}",
                    self.hidden_dim
                ),
            ));
        }
        if !(self.dropout.is_finite() && (0.0..1.0).contains(&self.dropout)) {
            return Err(config_error(
                "dropout",
                format!("must lie in [0, 1), got {}", self.dropout),
            ));
        }
        Ok(())
    }

    fn edge_proj_dim(&self) -> usize {
        match self.edge_init {
            EdgeInit::Concat => self.hidden_dim / 2,
            _ => self.hidden_dim,
        }
    }
}

/// `DenseGraphTransformerHead` (state-dict prefix `graph_embed`).
#[derive(Debug, Clone)]
pub struct GraphHead {
    proj_e1: Linear,
    proj_e2: Linear,
    proj_node_input: Linear,
    graph_transformer_layers: Vec<GraphTransformerLayer>,
    edge_cls: [Linear; 3],
    pair_embed: Option<[Linear; 2]>,
    cfg: GraphHeadConfig,
}

impl GraphHead {
    /// Validates `cfg` and loads (or initialises) the head's parameters under `vb`, which
    /// should point at `graph_embed`.
    pub fn new(cfg: &GraphHeadConfig, vb: VarBuilder) -> Result<Self> {
        cfg.validate()?;
        let (f0, f) = (cfg.in_dim, cfg.hidden_dim);
        let fe = cfg.edge_proj_dim();
        let layers = (0..cfg.num_layers)
            .map(|l| GraphTransformerLayer::new(cfg, vb.pp("graph_transformer_layers").pp(l)))
            .collect::<candle_core::Result<Vec<_>>>()?;
        let cls = vb.pp("edge_cls").pp("layers");
        let pair_embed = match cfg.pair_features.dim() {
            0 => None,
            p => {
                let vb = vb.pp("pair_embed").pp("layers");
                let out = vb.pp(1);
                Some([
                    linear_with(p, f, true, vb.pp(0))?,
                    Linear::new(
                        out.get_with_hints((f, f), "weight", Init::Const(0.0))?,
                        Some(out.get_with_hints(f, "bias", Init::Const(0.0))?),
                    ),
                ])
            }
        };
        Ok(Self {
            proj_e1: linear_with(f0, fe, true, vb.pp("proj_e1"))?,
            proj_e2: linear_with(f0, fe, true, vb.pp("proj_e2"))?,
            proj_node_input: linear_with(f0, f, true, vb.pp("proj_node_input"))?,
            graph_transformer_layers: layers,
            edge_cls: [
                linear_with(f, f / 2, true, cls.pp(0))?,
                linear_with(f / 2, f / 2, true, cls.pp(1))?,
                linear_with(f / 2, 1, true, cls.pp(2))?,
            ],
            pair_embed,
            cfg: cfg.clone(),
        })
    }

    /// The configuration the head was built with.
    pub fn config(&self) -> &GraphHeadConfig {
        &self.cfg
    }

    /// Pairwise edge features `(L·B, N, N, F)` from `(L·B, N, F0)` queries.
    fn edge_features(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let e1 = self.proj_e1.forward(x)?;
        let e2 = self.proj_e2.forward(x)?;
        let (lb, n, fe) = e1.dims3()?;
        let shape = (lb, n, n, fe);
        // `row` varies with i, `col` with j.
        match self.cfg.edge_init {
            EdgeInit::Concat => {
                let row = e1.unsqueeze(2)?.broadcast_as(shape)?;
                let col = e2.unsqueeze(1)?.broadcast_as(shape)?;
                Tensor::cat(&[&row, &col], 3)
            }
            EdgeInit::Sum => e1.unsqueeze(1)?.broadcast_add(&e2.unsqueeze(2)?),
            EdgeInit::Diff => e1.unsqueeze(1)?.broadcast_sub(&e2.unsqueeze(2)?),
            EdgeInit::Mul => e1.unsqueeze(1)?.broadcast_mul(&e2.unsqueeze(2)?),
        }
    }

    /// `hs: (L, B, N, F0)` (every decoder layer's output) → raw edge logits `(L, B, N, N)`,
    /// reference orientation (`[i][j]`: query i lies on query j). Dropout only when `train`.
    /// For a head without pair features; see [`GraphHead::forward_with_pairs`].
    pub fn forward(&self, hs: &Tensor, train: bool) -> Result<Tensor> {
        self.forward_with_pairs(hs, None, train)
    }

    /// [`GraphHead::forward`] with what the pair features are computed from; `pairs` is
    /// required when the head has pair features and ignored otherwise.
    pub fn forward_with_pairs(
        &self,
        hs: &Tensor,
        pairs: Option<&PairInputs>,
        train: bool,
    ) -> Result<Tensor> {
        let dims = hs.dims();
        let [l, b, n, f0] = *dims else {
            return Err(ModelError::Input {
                what: "hs".into(),
                reason: format!("expected rank 4 (L, B, N, F0), got shape {dims:?}"),
            });
        };
        if f0 != self.cfg.in_dim {
            return Err(ModelError::Input {
                what: "hs".into(),
                reason: format!(
                    "last dimension {f0} does not match in_dim {}",
                    self.cfg.in_dim
                ),
            });
        }
        if l * b * n == 0 {
            // No queries (or no images): nothing to relate.
            return Ok(Tensor::zeros((l, b, n, n), hs.dtype(), hs.device())?);
        }
        let x = hs.reshape((l * b, n, f0))?;
        let mut e = self.edge_features(&x)?;
        if let Some([first, second]) = &self.pair_embed {
            let Some(pairs) = pairs else {
                return Err(ModelError::Input {
                    what: "pair features".into(),
                    reason: format!(
                        "the head was configured with pair_features = {:?} but got no boxes",
                        self.cfg.pair_features
                    ),
                });
            };
            let got = pairs.boxes.dims();
            if got.len() != 4 || got[..3] != [l, b, n] {
                return Err(ModelError::Input {
                    what: "pair boxes".into(),
                    reason: format!("expected ({l}, {b}, {n}, 4), got shape {got:?}"),
                });
            }
            let g = pair_geometry::pair_features(self.cfg.pair_features, pairs, hs.device())?
                .to_dtype(e.dtype())?;
            let g = second.forward(&first.forward_relu(&g)?)?;
            e = (e + g)?;
        }
        let mut h = self.proj_node_input.forward(&x)?;
        for layer in &self.graph_transformer_layers {
            (h, e) = layer.forward(&h, &e, train)?;
        }
        let e = self.edge_cls[0].forward_relu(&e)?;
        let e = self.edge_cls[1].forward_relu(&e)?;
        let e = self.edge_cls[2].forward(&e)?;
        Ok(e.reshape((l, b, n, n))?)
    }
}

/// Raw head logits (reference orientation, `[..., i, j]`: i lies on j) → this project's
/// `blocked_by` convention (`[..., i, j]`: i is blocked by j, i.e. j lies on i): the one
/// transpose of the last two dimensions.
pub fn blocked_by_logits(raw: &Tensor) -> Result<Tensor> {
    let rank = raw.rank();
    if rank < 2 {
        return Err(config_error(
            "graph logits",
            format!("need rank >= 2, got shape {:?}", raw.dims()),
        ));
    }
    Ok(raw.transpose(rank - 2, rank - 1)?.contiguous()?)
}

#[cfg(test)]
mod tests;
