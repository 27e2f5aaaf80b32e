//! GVMRN's relation head (`GraphHead` of the D3G code): a two-layer graph convolutional
//! network over [`GvmrnGraph`], the object + relation graph of each image.
//!
//! # Nodes and input
//!
//! Per image, `n` object nodes, then one relation node per
//! [`ordered_pairs`](crate::ordered_pairs) pair. An object node's input is its object map, a
//! relation node's the map of its pair's union box (the same for both orders), each averaged
//! over space to `C` features. The inputs follow the [`graph_input`](crate::graph_input)
//! layout; a batch of images is one block-diagonal graph (node offsets per image, as PyG's
//! `Batch`), so BatchNorm's statistics run over all nodes of the batch.
//!
//! # Layers
//!
//! Two parallel stacks, `conv_obj` and `conv_rel` (paper widths in brackets):
//!
//! 1. GCNConv `C → hidden` (256 → 2048), ReLU, BatchNorm1d;
//! 2. GCNConv `hidden → 3`.
//!
//! At each layer both stacks run on the whole graph and every node keeps the output of the
//! stack of its type (object or relation). The head returns the relation nodes' 3-way logits,
//! one row per ordered pair, image after image. The object nodes' second-layer output is
//! discarded, so `conv_obj.1`'s gradient is zero (as in the reference, which also evaluates
//! it and masks it out).
//!
//! GCNConv is PyG's: `X·Wᵀ`, then per edge `s → t` the message `norm(s, t)·(X·Wᵀ)[s]` summed
//! at `t`, plus a bias. The edge list gets a self-loop on every node that lacks one, and
//! `norm(s, t) = deg(s)^-½·deg(t)^-½` with `deg` the in-degree counted with those self-loops
//! ([`gcn_norm`]), the symmetric normalisation `D^-½(A+I)D^-½`. In GVMRN's graph an object
//! node has in-degree `n`, a relation node 2. The normalisation is computed on the CPU; the
//! messages are `index_select` (sources) and `index_add` (targets), both differentiable.
//!
//! A consequence of the edge directions (`s → (s, d) → d`): after the two layers, node
//! `(s, d)` depends on ROI(s), union(s, d) and the unions of the pairs `(x, s)`, never on
//! ROI(d).
//!
//! # Parameter names
//!
//! The reference's state-dict names (PyG `Sequential` children are `module_{i}`, PyG
//! `BatchNorm` wraps a BatchNorm1d as `module`), for `stack` in `conv_obj`, `conv_rel`:
//! `stack.0.module_0.lin.weight` `(hidden, C)`, `stack.0.module_0.bias` `(hidden)`,
//! `stack.0.module_2.module.{weight,bias,running_mean,running_var}` `(hidden)`,
//! `stack.1.lin.weight` `(3, hidden)`, `stack.1.bias` `(3)`. BatchNorm uses eps 1e-5 and
//! momentum 0.1; in training it updates the running statistics held by the layer. Fresh
//! weights are PyG's: Glorot-uniform `lin.weight`, zero bias.

use candle_core::{DType, Device, Module, ModuleT, Tensor};
use candle_nn::{BatchNorm, Init, Linear, VarBuilder};

use crate::error::{RcnnError, Result};
use crate::graph_input::{bn_config, index_tensor, spatial_mean, PairBatch};
use crate::pairs::{GvmrnGraph, GvmrnNode};

/// The relation classes of GVMRN: 0 none, 1 `A[s][d]`, 2 `A[d][s]`.
pub const GVMRN_CLASSES: usize = 3;

/// The widths of the head.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GvmrnHeadConfig {
    /// Channels of each pooled map (256).
    pub in_channels: usize,
    /// Width of the first GCN layer (2048).
    pub hidden: usize,
}

impl GvmrnHeadConfig {
    /// The paper's head: 256 → 2048 → 3.
    pub fn paper() -> Self {
        Self {
            in_channels: 256,
            hidden: 2048,
        }
    }

    /// A small head for tests: 8 → 16 → 3.
    pub fn small() -> Self {
        Self {
            in_channels: 8,
            hidden: 16,
        }
    }
}

impl Default for GvmrnHeadConfig {
    fn default() -> Self {
        Self::paper()
    }
}

/// PyG's `gcn_norm` of a graph of `n_nodes` nodes with unit edge weights: the edges with a
/// self-loop on every node (existing self-loops kept once, missing ones added; other edges
/// kept with their multiplicity), each with `deg(s)^-½·deg(t)^-½`, `deg` the in-degree of the
/// edge list with self-loops. Edges are `(source, target)`; the self-loops come last, in node
/// order.
///
/// # Errors
/// [`RcnnError::Param`] if an edge names a node `>= n_nodes`.
pub fn gcn_norm(n_nodes: usize, edges: &[(usize, usize)]) -> Result<Vec<(usize, usize, f64)>> {
    if let Some(&(s, t)) = edges.iter().find(|&&(s, t)| s >= n_nodes || t >= n_nodes) {
        return Err(RcnnError::Param(format!(
            "edge ({s}, {t}) outside a graph of {n_nodes} nodes"
        )));
    }
    let mut all: Vec<(usize, usize)> = edges.iter().copied().filter(|&(s, t)| s != t).collect();
    all.extend((0..n_nodes).map(|i| (i, i)));
    let mut deg = vec![0.0f64; n_nodes];
    for &(_, t) in &all {
        deg[t] += 1.0;
    }
    // Every node has its self-loop, so every degree is at least 1.
    let inv_sqrt: Vec<f64> = deg.iter().map(|d| 1.0 / d.sqrt()).collect();
    Ok(all
        .into_iter()
        .map(|(s, t)| (s, t, inv_sqrt[s] * inv_sqrt[t]))
        .collect())
}

/// The CPU-side tables of one batch's block-diagonal graph.
struct BatchGraph {
    /// Rows of `cat([objects, unions])` that give each node's input.
    input_rows: Tensor,
    /// Edge sources, targets (node ids) and normalisation `(E, 1)`.
    src: Tensor,
    tgt: Tensor,
    norm: Tensor,
    /// 1 on object nodes, 0 on relation nodes, `(N, 1)`.
    is_object: Tensor,
    /// The relation nodes, in output order.
    relation_rows: Tensor,
}

impl BatchGraph {
    fn new(batch: &PairBatch, dtype: DType, dev: &Device) -> Result<Self> {
        let (mut input_rows, mut is_object, mut relation_rows) = (vec![], vec![], vec![]);
        let (mut src, mut tgt, mut norm) = (vec![], vec![], vec![]);
        let mut base = 0;
        for (b, &n) in batch.counts.iter().enumerate() {
            if n == 0 {
                continue;
            }
            let graph = GvmrnGraph::new(n)?;
            let n_triu = n * (n - 1) / 2;
            for (k, node) in graph.nodes.iter().enumerate() {
                match *node {
                    GvmrnNode::Object(i) => {
                        input_rows.push(batch.obj_offsets[b] + i);
                        is_object.push(1.0);
                    }
                    GvmrnNode::Relation { .. } => {
                        let pair = (k - n) % n_triu;
                        input_rows.push(batch.n_objects + batch.union_offsets[b] + pair);
                        is_object.push(0.0);
                        relation_rows.push(base + k);
                    }
                }
            }
            for (s, t, w) in gcn_norm(graph.nodes.len(), &graph.edges)? {
                src.push(base + s);
                tgt.push(base + t);
                norm.push(w);
            }
            base += graph.nodes.len();
        }
        let n_edges = norm.len();
        Ok(Self {
            input_rows: index_tensor(&input_rows, dev)?,
            src: index_tensor(&src, dev)?,
            tgt: index_tensor(&tgt, dev)?,
            norm: Tensor::from_vec(norm, (n_edges, 1), dev)?.to_dtype(dtype)?,
            is_object: Tensor::from_vec(is_object, (base, 1), dev)?.to_dtype(dtype)?,
            relation_rows: index_tensor(&relation_rows, dev)?,
        })
    }
}

/// PyG's GCNConv (see the [module docs](self)).
#[derive(Debug, Clone)]
struct GcnConv {
    lin: Linear,
    bias: Tensor,
}

impl GcnConv {
    fn new(cin: usize, cout: usize, vb: VarBuilder) -> Result<Self> {
        let a = (6.0 / (cin + cout) as f64).sqrt();
        let weight =
            vb.pp("lin")
                .get_with_hints((cout, cin), "weight", Init::Uniform { lo: -a, up: a })?;
        let bias = vb.get_with_hints(cout, "bias", Init::Const(0.0))?;
        Ok(Self {
            lin: Linear::new(weight, None),
            bias,
        })
    }

    fn forward(&self, x: &Tensor, g: &BatchGraph) -> Result<Tensor> {
        let xw = self.lin.forward(x)?;
        let msg = xw.index_select(&g.src, 0)?.broadcast_mul(&g.norm)?;
        let out = xw.zeros_like()?.index_add(&g.tgt, &msg, 0)?;
        Ok(out.broadcast_add(&self.bias)?)
    }
}

/// One type stack: GCNConv → ReLU → BatchNorm, then GCNConv.
#[derive(Debug, Clone)]
struct Stack {
    conv1: GcnConv,
    bn1: BatchNorm,
    conv2: GcnConv,
}

impl Stack {
    fn new(config: GvmrnHeadConfig, vb: VarBuilder) -> Result<Self> {
        let block = vb.pp(0);
        Ok(Self {
            conv1: GcnConv::new(config.in_channels, config.hidden, block.pp("module_0"))?,
            bn1: candle_nn::batch_norm(
                config.hidden,
                bn_config(),
                block.pp("module_2").pp("module"),
            )?,
            conv2: GcnConv::new(config.hidden, GVMRN_CLASSES, vb.pp(1))?,
        })
    }

    fn layer1(&self, x: &Tensor, g: &BatchGraph, train: bool) -> Result<Tensor> {
        let h = self.conv1.forward(x, g)?.relu()?;
        Ok(self.bn1.forward_t(&h, train)?)
    }
}

/// GVMRN's relation head; see the [module docs](self).
#[derive(Debug, Clone)]
pub struct GvmrnHead {
    config: GvmrnHeadConfig,
    conv_obj: Stack,
    conv_rel: Stack,
}

impl GvmrnHead {
    /// Builds the head from `vb` under the reference's names (see the [module docs](self)).
    ///
    /// # Errors
    /// [`RcnnError::Param`] for a zero width; [`RcnnError::Candle`] for missing or misshapen
    /// parameters.
    pub fn new(config: GvmrnHeadConfig, vb: VarBuilder) -> Result<Self> {
        if config.in_channels == 0 || config.hidden == 0 {
            return Err(RcnnError::Param(format!(
                "GVMRN head widths must be positive: {config:?}"
            )));
        }
        Ok(Self {
            config,
            conv_obj: Stack::new(config, vb.pp("conv_obj"))?,
            conv_rel: Stack::new(config, vb.pp("conv_rel"))?,
        })
    }

    /// The head's widths.
    pub fn config(&self) -> GvmrnHeadConfig {
        self.config
    }

    /// The 3-way logits `(Σ n_b(n_b-1), 3)` of the relation nodes, in
    /// [`ordered_pairs`](crate::ordered_pairs) order per image, image after image.
    ///
    /// `objects` `(Σ n_b, C, H, W)` and `unions` `(Σ n_b(n_b-1)/2, C, H', W')` are the pooled
    /// maps in the [`graph_input`](crate::graph_input) layout, `counts[b] = n_b`. `train`
    /// selects BatchNorm's batch statistics over all nodes of the batch (and updates the
    /// running statistics) over the running statistics. A batch without pairs gives `(0, 3)`
    /// without running the layers.
    ///
    /// # Errors
    /// [`RcnnError::Shape`] for inputs that do not match `counts`;
    /// [`RcnnError::TooManyObjects`]; [`RcnnError::Candle`].
    pub fn forward(
        &self,
        objects: &Tensor,
        unions: &Tensor,
        counts: &[usize],
        train: bool,
    ) -> Result<Tensor> {
        let batch = PairBatch::new(counts)?;
        batch.check(objects, unions, self.config.in_channels)?;
        if batch.n_pairs() == 0 {
            return Ok(Tensor::zeros(
                (0, GVMRN_CLASSES),
                objects.dtype(),
                objects.device(),
            )?);
        }
        let g = BatchGraph::new(&batch, objects.dtype(), objects.device())?;
        let pooled = Tensor::cat(&[spatial_mean(objects)?, spatial_mean(unions)?], 0)?;
        let x = pooled.index_select(&g.input_rows, 0)?;
        let obj = self.conv_obj.layer1(&x, &g, train)?;
        let rel = self.conv_rel.layer1(&x, &g, train)?;
        let is_rel = g.is_object.affine(-1.0, 1.0)?;
        let h = (obj.broadcast_mul(&g.is_object)? + rel.broadcast_mul(&is_rel)?)?;
        let obj = self.conv_obj.conv2.forward(&h, &g)?;
        let rel = self.conv_rel.conv2.forward(&h, &g)?;
        let out = (obj.broadcast_mul(&g.is_object)? + rel.broadcast_mul(&is_rel)?)?;
        Ok(out.index_select(&g.relation_rows, 0)?)
    }
}
