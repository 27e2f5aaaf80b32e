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
mod tests {
    use super::*;
    use candle_core::{DType, Device};
    use candle_nn::VarMap;

    #[test]
    fn validate_reports_each_rule() {
        let ok = GraphHeadConfig::d3g();
        assert!(ok.validate().is_ok());
        let cases: [(GraphHeadConfig, &str); 6] = [
            (
                GraphHeadConfig {
                    in_dim: 0,
                    ..ok.clone()
                },
                "in_dim",
            ),
            (
                GraphHeadConfig {
                    hidden_dim: 1,
                    num_heads: 1,
                    ..ok.clone()
                },
                "hidden_dim",
            ),
            (
                GraphHeadConfig {
                    num_heads: 0,
                    ..ok.clone()
                },
                "num_heads",
            ),
            (
                GraphHeadConfig {
                    num_heads: 3,
                    ..ok.clone()
                },
                "num_heads",
            ),
            (
                GraphHeadConfig {
                    hidden_dim: 9,
                    num_heads: 3,
                    ..ok.clone()
                },
                "hidden_dim",
            ),
            (
                GraphHeadConfig {
                    dropout: 1.0,
                    ..ok.clone()
                },
                "dropout",
            ),
        ];
        for (cfg, field) in cases {
            match cfg.validate() {
                Err(ModelError::Config { field: f, .. }) => assert_eq!(f, field, "{cfg:?}"),
                other => panic!("{cfg:?}: expected a config error on {field}, got {other:?}"),
            }
        }
        // Odd widths are fine when the edge features are not split in halves.
        let sum = GraphHeadConfig {
            hidden_dim: 9,
            num_heads: 3,
            edge_init: EdgeInit::Sum,
            ..ok
        };
        assert!(sum.validate().is_ok());
    }

    #[test]
    fn config_serde_round_trip() {
        let cfg = GraphHeadConfig {
            edge_init: EdgeInit::Diff,
            ..GraphHeadConfig::cpu_small(64)
        };
        let json = serde_json::to_string(&cfg).unwrap();
        assert!(json.contains("\"edge_init\":\"diff\""), "{json}");
        assert_eq!(serde_json::from_str::<GraphHeadConfig>(&json).unwrap(), cfg);
        // A config written before pair features existed reads as the paper's head.
        assert!(json.contains(",\"pair_features\":\"none\""), "{json}");
        let old = json.replace(",\"pair_features\":\"none\"", "");
        assert_eq!(serde_json::from_str::<GraphHeadConfig>(&old).unwrap(), cfg);
        let depth = json.replace("\"none\"", "\"boxes_depth\"");
        let parsed: GraphHeadConfig = serde_json::from_str(&depth).unwrap();
        assert_eq!(parsed.pair_features, PairFeatures::BoxesDepth);
        assert_eq!("mul".parse::<EdgeInit>().unwrap(), EdgeInit::Mul);
        assert!("div".parse::<EdgeInit>().is_err());
    }

    #[test]
    fn parameter_names_follow_the_reference_state_dict() -> Result<()> {
        let cfg = GraphHeadConfig {
            num_layers: 1,
            ..GraphHeadConfig::cpu_small(16)
        };
        let vm = VarMap::new();
        GraphHead::new(
            &cfg,
            VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu).pp("graph_embed"),
        )?;
        let data = vm.data().lock().unwrap();
        let mut names: Vec<(String, Vec<usize>)> = data
            .iter()
            .map(|(k, v)| (k.clone(), v.dims().to_vec()))
            .collect();
        names.sort();
        let l = "graph_embed.graph_transformer_layers.0";
        let mut expected: Vec<(String, Vec<usize>)> = vec![
            ("graph_embed.proj_e1.weight".into(), vec![64, 16]),
            ("graph_embed.proj_e1.bias".into(), vec![64]),
            ("graph_embed.proj_e2.weight".into(), vec![64, 16]),
            ("graph_embed.proj_e2.bias".into(), vec![64]),
            ("graph_embed.proj_node_input.weight".into(), vec![128, 16]),
            ("graph_embed.proj_node_input.bias".into(), vec![128]),
            ("graph_embed.edge_cls.layers.0.weight".into(), vec![64, 128]),
            ("graph_embed.edge_cls.layers.0.bias".into(), vec![64]),
            ("graph_embed.edge_cls.layers.1.weight".into(), vec![64, 64]),
            ("graph_embed.edge_cls.layers.1.bias".into(), vec![64]),
            ("graph_embed.edge_cls.layers.2.weight".into(), vec![1, 64]),
            ("graph_embed.edge_cls.layers.2.bias".into(), vec![1]),
        ];
        for p in ["Q", "K", "V", "proj_e"] {
            expected.push((format!("{l}.attention.{p}.weight"), vec![128, 128]));
        }
        for p in ["O_h", "O_e"] {
            expected.push((format!("{l}.{p}.weight"), vec![128, 128]));
            expected.push((format!("{l}.{p}.bias"), vec![128]));
        }
        for s in ["h", "e"] {
            for n in ["norm1", "norm2"] {
                expected.push((format!("{l}.{n}_{s}.weight"), vec![128]));
                expected.push((format!("{l}.{n}_{s}.bias"), vec![128]));
            }
            expected.push((format!("{l}.FFN_{s}_layer1.weight"), vec![256, 128]));
            expected.push((format!("{l}.FFN_{s}_layer1.bias"), vec![256]));
            expected.push((format!("{l}.FFN_{s}_layer2.weight"), vec![128, 256]));
            expected.push((format!("{l}.FFN_{s}_layer2.bias"), vec![128]));
        }
        expected.sort();
        assert_eq!(names, expected);
        Ok(())
    }

    #[test]
    fn pair_features_add_only_pair_embed_and_start_as_the_paper_head() -> Result<()> {
        let dev = Device::Cpu;
        let plain_cfg = GraphHeadConfig {
            num_layers: 1,
            ..GraphHeadConfig::cpu_small(16)
        };
        let pair_cfg = GraphHeadConfig {
            pair_features: PairFeatures::Boxes,
            ..plain_cfg.clone()
        };
        let (plain_vm, pair_vm) = (VarMap::new(), VarMap::new());
        let plain = GraphHead::new(
            &plain_cfg,
            VarBuilder::from_varmap(&plain_vm, DType::F32, &dev),
        )?;
        let paired = GraphHead::new(
            &pair_cfg,
            VarBuilder::from_varmap(&pair_vm, DType::F32, &dev),
        )?;
        let plain_names: Vec<String> = plain_vm.data().lock().unwrap().keys().cloned().collect();
        let mut extra: Vec<(String, Vec<usize>)> = pair_vm
            .data()
            .lock()
            .unwrap()
            .iter()
            .filter(|(k, _)| !plain_names.contains(k))
            .map(|(k, v)| (k.clone(), v.dims().to_vec()))
            .collect();
        extra.sort();
        let p = pair_geometry::BOX_FEATURES;
        assert_eq!(
            extra,
            vec![
                ("pair_embed.layers.0.bias".to_string(), vec![128]),
                ("pair_embed.layers.0.weight".to_string(), vec![128, p]),
                ("pair_embed.layers.1.bias".to_string(), vec![128]),
                ("pair_embed.layers.1.weight".to_string(), vec![128, 128]),
            ]
        );
        // Same shared weights: the zero-initialised output layer makes the logits identical.
        for (k, v) in plain_vm.data().lock().unwrap().iter() {
            pair_vm.data().lock().unwrap()[k].set(v.as_tensor())?;
        }
        let hs = Tensor::randn(0f32, 1.0, (2, 1, 3, 16), &dev)?;
        let boxes = Tensor::rand(0.2f32, 0.6, (2, 1, 3, 4), &dev)?;
        let pairs = PairInputs {
            boxes: &boxes,
            depth: None,
        };
        let a = plain.forward(&hs, false)?;
        let b = paired.forward_with_pairs(&hs, Some(&pairs), false)?;
        let diff = (a - &b)?.abs()?.max_all()?.to_scalar::<f32>()?;
        assert_eq!(diff, 0.0);
        // Missing or misshapen boxes are errors naming what is wrong.
        let err = paired.forward(&hs, false).unwrap_err().to_string();
        assert!(err.contains("pair_features"), "{err}");
        let short = boxes.narrow(0, 0, 1)?;
        let err = paired
            .forward_with_pairs(
                &hs,
                Some(&PairInputs {
                    boxes: &short,
                    depth: None,
                }),
                false,
            )
            .unwrap_err()
            .to_string();
        assert!(err.contains("pair boxes"), "{err}");
        // The features reach the logits once the output layer is trained: a gradient step
        // on pair_embed changes them.
        let loss = b.sqr()?.sum_all()?;
        let grads = loss.backward()?;
        let w = pair_vm.data().lock().unwrap()["pair_embed.layers.1.weight"].clone();
        let g = grads
            .get(w.as_tensor())
            .expect("pair_embed gets a gradient");
        assert!(g.abs()?.max_all()?.to_scalar::<f32>()? > 0.0);
        w.set(&(w.as_tensor() - (g * 10.0)?)?)?;
        let c = paired.forward_with_pairs(&hs, Some(&pairs), false)?;
        let moved = (c - &b)?.abs()?.max_all()?.to_scalar::<f32>()?;
        assert!(moved > 0.0);
        Ok(())
    }

    #[test]
    fn blocked_by_is_the_transpose() -> Result<()> {
        let raw = Tensor::arange(0f32, 8.0, &Device::Cpu)?.reshape((1, 2, 2, 2))?;
        let t = blocked_by_logits(&raw)?;
        assert_eq!(
            t.squeeze(0)?.to_vec3::<f32>()?,
            vec![
                vec![vec![0., 2.], vec![1., 3.]],
                vec![vec![4., 6.], vec![5., 7.]]
            ]
        );
        assert!(blocked_by_logits(&Tensor::zeros(3, DType::F32, &Device::Cpu)?).is_err());
        Ok(())
    }

    #[test]
    fn forward_rejects_bad_input_by_name() -> Result<()> {
        // Degenerate but valid shapes give empty outputs rather than panics.
        let cfg0 = GraphHeadConfig {
            num_layers: 1,
            ..GraphHeadConfig::cpu_small(8)
        };
        let vm0 = VarMap::new();
        let head0 = GraphHead::new(
            &cfg0,
            VarBuilder::from_varmap(&vm0, DType::F32, &Device::Cpu),
        )?;
        let empty = Tensor::zeros((2, 1, 0, 8), DType::F32, &Device::Cpu)?;
        assert_eq!(head0.forward(&empty, false)?.dims(), &[2, 1, 0, 0]);
        let empty = Tensor::zeros((0, 3, 4, 8), DType::F32, &Device::Cpu)?;
        assert_eq!(head0.forward(&empty, false)?.dims(), &[0, 3, 4, 4]);
        let cfg = GraphHeadConfig {
            num_layers: 1,
            ..GraphHeadConfig::cpu_small(8)
        };
        let vm = VarMap::new();
        let head = GraphHead::new(&cfg, VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu))?;
        let bad = Tensor::zeros((2, 3, 8), DType::F32, &Device::Cpu)?;
        assert!(head
            .forward(&bad, false)
            .unwrap_err()
            .to_string()
            .contains("hs"));
        let bad = Tensor::zeros((1, 2, 3, 7), DType::F32, &Device::Cpu)?;
        assert!(head
            .forward(&bad, false)
            .unwrap_err()
            .to_string()
            .contains("in_dim"));
        let ok = Tensor::zeros((2, 1, 3, 8), DType::F32, &Device::Cpu)?;
        assert_eq!(head.forward(&ok, false)?.dims(), &[2, 1, 3, 3]);
        Ok(())
    }
}
