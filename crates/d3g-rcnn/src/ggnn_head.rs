//! GGNN's relation head (`GraphHeadGru` of the D3G code): one node per ordered pair, an input
//! projection, an optional gated graph convolution over the pairs of each image, and a
//! 3-way classifier.
//!
//! # Nodes and input
//!
//! Per image, one node per [`ordered_pairs`](crate::ordered_pairs) pair `(s, o)` (the triu
//! pairs, then the reversed ones). Its input is the three maps `[object s, object o, union]`
//! (the union shared by both orders) in the [`graph_input`](crate::graph_input) layout, each
//! averaged over space to `C` features, plus the fixed sinusoidal code of its position
//! `p ∈ {0, 1, 2}`: `code[p][2k] = sin(p·10000^(-2k/C))`, `code[p][2k+1] = cos(p·10000^(-2k/C))`
//! (`C` even). The three are concatenated to `3C` features.
//!
//! # Layers
//!
//! Paper widths in brackets:
//!
//! 1. `init_proj`: Linear `3C → hidden` (768 → 256), ReLU, BatchNorm1d.
//! 2. `gru_layer`, only with [`GgnnHeadConfig::use_propagation`]: PyG's GatedGraphConv with
//!    `steps` (5) steps over the fully connected graph of each image's pairs, self-loops
//!    included, sum aggregation: per step `m = h·W[step]`, each node receives the sum of `m`
//!    over all pair nodes of its image (messages never cross images), and
//!    `h ← GRUCell(input = received, hidden = h)` in PyTorch's gate layout (rows `r, z, n` of
//!    `weight_ih` / `weight_hh`): `r = σ(W_ir a + b_ir + W_hr h + b_hr)`, `z` alike,
//!    `n = tanh(W_in a + b_in + r ⊙ (W_hn h + b_hn))`, `h' = (1 − z) ⊙ n + z ⊙ h`.
//!    The released code computes this and then discards it (the classifier reads the
//!    projection), which is the default here (`use_propagation = false`): the GatedGraphConv
//!    parameters are loaded but unused and get no gradient, and the head is a per-pair MLP.
//! 3. `cls_head`: Linear `hidden → cls_hidden` (128), ReLU, BatchNorm1d, Linear
//!    `cls_hidden → cls_hidden`, ReLU, BatchNorm1d, Linear `cls_hidden → 3`.
//!
//! A batch of images is one node set: BatchNorm's statistics run over all pair nodes of the
//! batch.
//!
//! # Parameter names
//!
//! The reference's state-dict names: `init_proj.3.{weight,bias}` (Linear, weight `(out, in)`),
//! `init_proj.5.{weight,bias,running_mean,running_var}`, `gru_layer.weight`
//! `(steps, hidden, hidden)` (applied as `h·W`), `gru_layer.rnn.{weight_ih,weight_hh}`
//! `(3·hidden, hidden)`, `gru_layer.rnn.{bias_ih,bias_hh}` `(3·hidden)`,
//! `cls_head.{0,3,6}.{weight,bias}`, `cls_head.{2,5}.{weight,bias,running_mean,running_var}`.
//! The reference's `init_proj.1.pe` buffer is the position code, computed here. BatchNorm uses
//! eps 1e-5 and momentum 0.1 and in training updates the running statistics held by the
//! layer. Fresh GatedGraphConv weights are uniform in `±1/√hidden`, as PyG and PyTorch
//! initialise them.

use candle_core::{DType, Device, Module, ModuleT, Tensor};
use candle_nn::{BatchNorm, Init, Linear, VarBuilder};

use crate::error::{RcnnError, Result};
use crate::graph_input::{bn_config, index_tensor, spatial_mean, PairBatch};

/// The relation classes of GGNN: 0 none, 1 `A[s][o]`, 2 `A[o][s]`.
pub const GGNN_CLASSES: usize = 3;

/// The widths and options of the head.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GgnnHeadConfig {
    /// Channels of each pooled map, `C` (256); even, for the position code.
    pub in_channels: usize,
    /// Width of the projection and of the GatedGraphConv state (256).
    pub hidden: usize,
    /// Width of the classifier's hidden layers (128).
    pub cls_hidden: usize,
    /// GatedGraphConv steps (5).
    pub steps: usize,
    /// Whether the classifier reads the GatedGraphConv output (`false`: it reads the
    /// projection, as the released code does).
    pub use_propagation: bool,
}

impl GgnnHeadConfig {
    /// The paper's head: 256 channels, hidden 256, classifier 128, 5 steps, no propagation.
    pub fn paper() -> Self {
        Self {
            in_channels: 256,
            hidden: 256,
            cls_hidden: 128,
            steps: 5,
            use_propagation: false,
        }
    }

    /// A small head for tests: 8 channels, hidden 8, classifier 4, 3 steps, no propagation.
    pub fn small() -> Self {
        Self {
            in_channels: 8,
            hidden: 8,
            cls_hidden: 4,
            steps: 3,
            use_propagation: false,
        }
    }
}

impl Default for GgnnHeadConfig {
    fn default() -> Self {
        Self::paper()
    }
}

/// The position code `(3, d)` of positions 0, 1, 2 (see the [module docs](self)), `d` even.
pub fn position_code(d: usize, dtype: DType, dev: &Device) -> Result<Tensor> {
    if d == 0 || !d.is_multiple_of(2) {
        return Err(RcnnError::Param(format!(
            "the position code needs a positive even width, got {d}"
        )));
    }
    let mut v = vec![0.0f64; 3 * d];
    for p in 0..3 {
        for k in 0..d / 2 {
            let freq = (-((2 * k) as f64) * 10000f64.ln() / d as f64).exp();
            let a = p as f64 * freq;
            v[p * d + 2 * k] = a.sin();
            v[p * d + 2 * k + 1] = a.cos();
        }
    }
    Ok(Tensor::from_vec(v, (3, d), dev)?.to_dtype(dtype)?)
}

/// PyG's GatedGraphConv with PyTorch's GRUCell, on per-image fully connected graphs.
#[derive(Debug, Clone)]
struct GatedGraphConv {
    /// `(steps, d, d)`.
    weight: Tensor,
    weight_ih: Tensor,
    weight_hh: Tensor,
    bias_ih: Tensor,
    bias_hh: Tensor,
    d: usize,
}

impl GatedGraphConv {
    fn new(d: usize, steps: usize, vb: VarBuilder) -> Result<Self> {
        let a = 1.0 / (d as f64).sqrt();
        let init = Init::Uniform { lo: -a, up: a };
        let rnn = vb.pp("rnn");
        Ok(Self {
            weight: vb.get_with_hints((steps, d, d), "weight", init)?,
            weight_ih: rnn.get_with_hints((3 * d, d), "weight_ih", init)?,
            weight_hh: rnn.get_with_hints((3 * d, d), "weight_hh", init)?,
            bias_ih: rnn.get_with_hints(3 * d, "bias_ih", init)?,
            bias_hh: rnn.get_with_hints(3 * d, "bias_hh", init)?,
            d,
        })
    }

    /// `h` `(N, d)`; `group[i]` the image of node `i`, in `0..n_groups`.
    fn forward(&self, h: &Tensor, group: &Tensor, n_groups: usize) -> Result<Tensor> {
        let d = self.d;
        let mut h = h.clone();
        for step in 0..self.weight.dim(0)? {
            let m = h.matmul(&self.weight.get(step)?)?;
            let sums =
                Tensor::zeros((n_groups, d), m.dtype(), m.device())?.index_add(group, &m, 0)?;
            let received = sums.index_select(group, 0)?;
            h = self.gru(&received, &h)?;
        }
        Ok(h)
    }

    fn gru(&self, a: &Tensor, h: &Tensor) -> Result<Tensor> {
        let d = self.d;
        let gi = a
            .matmul(&self.weight_ih.t()?)?
            .broadcast_add(&self.bias_ih)?;
        let gh = h
            .matmul(&self.weight_hh.t()?)?
            .broadcast_add(&self.bias_hh)?;
        let r = candle_nn::ops::sigmoid(&(gi.narrow(1, 0, d)? + gh.narrow(1, 0, d)?)?)?;
        let z = candle_nn::ops::sigmoid(&(gi.narrow(1, d, d)? + gh.narrow(1, d, d)?)?)?;
        let n = (gi.narrow(1, 2 * d, d)? + (r * gh.narrow(1, 2 * d, d)?)?)?.tanh()?;
        // (1 − z)·n + z·h
        Ok((&n + (z * (h - &n)?)?)?)
    }
}

/// GGNN's relation head; see the [module docs](self).
#[derive(Debug, Clone)]
pub struct GgnnHead {
    config: GgnnHeadConfig,
    proj: Linear,
    proj_bn: BatchNorm,
    ggc: GatedGraphConv,
    cls: [(Linear, BatchNorm); 2],
    out: Linear,
}

impl GgnnHead {
    /// Builds the head from `vb` under the reference's names (see the [module docs](self)).
    ///
    /// # Errors
    /// [`RcnnError::Param`] for a zero width or step count, or an odd `in_channels`;
    /// [`RcnnError::Candle`] for missing or misshapen parameters.
    pub fn new(config: GgnnHeadConfig, vb: VarBuilder) -> Result<Self> {
        let c = config;
        if c.in_channels == 0
            || !c.in_channels.is_multiple_of(2)
            || c.hidden == 0
            || c.cls_hidden == 0
            || c.steps == 0
        {
            return Err(RcnnError::Param(format!(
                "GGNN head widths and steps must be positive, in_channels even: {c:?}"
            )));
        }
        let init = vb.pp("init_proj");
        let cls = vb.pp("cls_head");
        let bn = |n, vb: VarBuilder| candle_nn::batch_norm(n, bn_config(), vb);
        Ok(Self {
            config,
            proj: candle_nn::linear(3 * c.in_channels, c.hidden, init.pp(3))?,
            proj_bn: bn(c.hidden, init.pp(5))?,
            ggc: GatedGraphConv::new(c.hidden, c.steps, vb.pp("gru_layer"))?,
            cls: [
                (
                    candle_nn::linear(c.hidden, c.cls_hidden, cls.pp(0))?,
                    bn(c.cls_hidden, cls.pp(2))?,
                ),
                (
                    candle_nn::linear(c.cls_hidden, c.cls_hidden, cls.pp(3))?,
                    bn(c.cls_hidden, cls.pp(5))?,
                ),
            ],
            out: candle_nn::linear(c.cls_hidden, GGNN_CLASSES, cls.pp(6))?,
        })
    }

    /// The head's widths and options.
    pub fn config(&self) -> GgnnHeadConfig {
        self.config
    }

    /// The 3-way logits `(Σ n_b(n_b-1), 3)` of the pair nodes, in
    /// [`ordered_pairs`](crate::ordered_pairs) order per image, image after image.
    ///
    /// `objects` `(Σ n_b, C, H, W)` and `unions` `(Σ n_b(n_b-1)/2, C, H', W')` are the pooled
    /// maps in the [`graph_input`](crate::graph_input) layout, `counts[b] = n_b`. `train`
    /// selects BatchNorm's batch statistics over all pair nodes of the batch (and updates the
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
        let c = self.config.in_channels;
        let batch = PairBatch::new(counts)?;
        batch.check(objects, unions, c)?;
        let (dtype, dev) = (objects.dtype(), objects.device());
        if batch.n_pairs() == 0 {
            return Ok(Tensor::zeros((0, GGNN_CLASSES), dtype, dev)?);
        }
        let n_pairs = batch.n_pairs();
        let (mut rows_s, mut rows_o) = (Vec::with_capacity(n_pairs), Vec::with_capacity(n_pairs));
        let (mut rows_u, mut group) = (Vec::with_capacity(n_pairs), Vec::with_capacity(n_pairs));
        let mut n_groups = 0;
        for (b, &n) in batch.counts.iter().enumerate() {
            if n < 2 {
                continue;
            }
            let (oo, uo) = (batch.obj_offsets[b], batch.union_offsets[b]);
            for order in 0..2 {
                let mut k = 0;
                for i in 0..n {
                    for j in i + 1..n {
                        let (s, o) = if order == 0 { (i, j) } else { (j, i) };
                        rows_s.push(oo + s);
                        rows_o.push(oo + o);
                        rows_u.push(uo + k);
                        group.push(n_groups);
                        k += 1;
                    }
                }
            }
            n_groups += 1;
        }
        let code = position_code(c, dtype, dev)?;
        let obj = spatial_mean(objects)?;
        let uni = spatial_mean(unions)?;
        let parts = [(&obj, &rows_s, 0), (&obj, &rows_o, 1), (&uni, &rows_u, 2)]
            .into_iter()
            .map(|(maps, rows, p)| {
                maps.index_select(&index_tensor(rows, dev)?, 0)?
                    .broadcast_add(&code.get(p)?)
                    .map_err(RcnnError::from)
            })
            .collect::<Result<Vec<_>>>()?;
        let x = Tensor::cat(&parts, 1)?;
        let mut h = self
            .proj_bn
            .forward_t(&self.proj.forward(&x)?.relu()?, train)?;
        if self.config.use_propagation {
            h = self
                .ggc
                .forward(&h, &index_tensor(&group, dev)?, n_groups)?;
        }
        for (lin, bn) in &self.cls {
            h = bn.forward_t(&lin.forward(&h)?.relu()?, train)?;
        }
        Ok(self.out.forward(&h)?)
    }
}
