//! The Deformable DETR detector: a backbone read at several strides, one projection per
//! level, the deformable encoder and decoder, and the class and box heads.
//!
//! Upstream: fundamentalvision/Deformable-DETR `models/deformable_detr.py::DeformableDETR`
//! and `deformable_transformer.py::DeformableTransformer`, with D3G-Deformable's settings
//! (paolotron/D3G `models/deformable_detr_graph.py`; no two-stage, no box refinement).
//! Keys: `backbone.0.body.*`; `input_proj.{l}.0` (1×1 convolution on a backbone level, or
//! the 3×3 stride-2 one of an extra level) and `input_proj.{l}.1` (`GroupNorm(32, d)`);
//! `transformer.level_embed` `(L, d)`; `transformer.encoder.*`, `transformer.decoder.*`;
//! `transformer.reference_points` (`Linear(d, 2)`); `query_embed.weight` `(Q, 2d)`, split
//! into the query position (first `d`) and the content (last `d`); `class_embed.0` and
//! `bbox_embed.0.layers.{0,1,2}`. Without box refinement the reference shares one class and
//! one box head between all decoder layers and its state dict repeats them as
//! `class_embed.{0..5}`; only index 0 is a parameter here (a converted checkpoint drops the
//! copies).
//!
//! Boxes: `sigmoid(bbox_embed(hs) + [inverse_sigmoid(reference), 0, 0])`, the reference
//! point offsetting the centre only. Batches are same-size images: no padding mask, valid
//! ratios of 1.

use candle_core::{Module, Tensor, Var};
use candle_nn::{GroupNorm, Init, VarBuilder, VarMap};

use crate::backbone::Backbone;
use crate::config::{DeformableConfig, DetrConfig};
use crate::conv::{Conv2d, Conv2dConfig};
use crate::deformable::decoder::DeformableDecoder;
use crate::deformable::encoder::DeformableEncoder;
use crate::deformable::msda::{grid_init_bias, Levels, MsDeformAttnConfig};
use crate::detr::{per_layer, ClassHead, DetrOutput};
use crate::mlp::{linear, xavier, Linear, Mlp};
use crate::position_encoding::PositionEmbeddingSine;
use crate::query_selection::inverse_sigmoid;
use crate::transformer::TransformerConfig;
use crate::{ModelError, Result};

/// Groups of the input projections' `GroupNorm`.
const GROUPS: usize = 32;
/// PyTorch's `GroupNorm` epsilon.
const GN_EPS: f64 = 1e-5;
/// The focal-loss prior of the sigmoid class head: its bias starts at `-log((1 - p) / p)`.
const PRIOR_PROB: f64 = 0.01;

/// One level's input projection: a convolution and `GroupNorm(32, d)`.
#[derive(Debug, Clone)]
struct InputProj {
    conv: Conv2d,
    norm: GroupNorm,
}

impl InputProj {
    /// `input_proj.{l}`: a `k × k` convolution of stride `stride` (bias zero, weight
    /// xavier-uniform, as the reference initialises it) and its group norm.
    fn new(c_in: usize, d: usize, k: usize, stride: usize, vb: VarBuilder) -> Result<Self> {
        let cvb = vb.pp(0);
        let (fan_in, fan_out) = (c_in * k * k, d * k * k);
        let weight = cvb.get_with_hints((d, c_in, k, k), "weight", xavier(fan_in, fan_out))?;
        let bias = cvb.get_with_hints(d, "bias", Init::Const(0.0))?;
        let cfg = Conv2dConfig {
            stride,
            padding: k / 2,
            dilation: 1,
        };
        Ok(Self {
            conv: Conv2d::from_tensors(weight, Some(bias), cfg)?,
            norm: candle_nn::group_norm(GROUPS, d, GN_EPS, vb.pp(1))?,
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        Ok(self.norm.forward(&self.conv.forward(x)?)?)
    }
}

/// Deformable DETR.
#[derive(Debug, Clone)]
pub struct DeformableDetr {
    backbone: Backbone,
    /// Stages read from the backbone (the last ones).
    backbone_levels: usize,
    input_proj: Vec<InputProj>,
    position: PositionEmbeddingSine,
    level_embed: Tensor,
    encoder: DeformableEncoder,
    decoder: DeformableDecoder,
    reference_points: Linear,
    query_embed: Tensor,
    class_embed: Linear,
    bbox_embed: Mlp,
    class_head: ClassHead,
    hidden_dim: usize,
}

impl DeformableDetr {
    /// Validates `cfg` (which must have `deformable` set) and loads the detector under `vb`
    /// (the model root).
    pub fn new(cfg: &DetrConfig, vb: VarBuilder) -> Result<Self> {
        cfg.validate()?;
        let def = deformable_part(cfg)?;
        let d = cfg.hidden_dim;
        let backbone = Backbone::new(&cfg.backbone, vb.pp("backbone").pp(0).pp("body"))?;
        let stages = backbone.stage_shapes().to_vec();
        let backbone_levels = def.backbone_levels();
        let read = &stages[stages.len() - backbone_levels..];
        let pvb = vb.pp("input_proj");
        let mut input_proj = Vec::with_capacity(def.num_feature_levels);
        for (l, &(c, _)) in read.iter().enumerate() {
            input_proj.push(InputProj::new(c, d, 1, 1, pvb.pp(l))?);
        }
        let mut c_in = backbone.out_channels();
        for l in backbone_levels..def.num_feature_levels {
            input_proj.push(InputProj::new(c_in, d, 3, 2, pvb.pp(l))?);
            c_in = d;
        }
        let tcfg = TransformerConfig {
            d_model: d,
            nhead: cfg.nheads,
            num_encoder_layers: cfg.enc_layers,
            num_decoder_layers: cfg.dec_layers,
            dim_feedforward: cfg.dim_feedforward,
            dropout: cfg.dropout,
            pre_norm: false,
        };
        let msda = |n_points| MsDeformAttnConfig {
            d_model: d,
            n_levels: def.num_feature_levels,
            n_heads: cfg.nheads,
            n_points,
        };
        let tvb = vb.pp("transformer");
        let normal = Init::Randn {
            mean: 0.0,
            stdev: 1.0,
        };
        let level_embed = tvb.get_with_hints((def.num_feature_levels, d), "level_embed", normal)?;
        let encoder = DeformableEncoder::new(&tcfg, msda(def.enc_n_points), tvb.pp("encoder"))?;
        let decoder = DeformableDecoder::new(&tcfg, msda(def.dec_n_points), tvb.pp("decoder"))?;
        let reference_points = {
            let rvb = tvb.pp("reference_points");
            let w = rvb.get_with_hints((2, d), "weight", xavier(d, 2))?;
            let b = rvb.get_with_hints(2, "bias", Init::Const(0.0))?;
            Linear::new(w, Some(b))
        };
        let query_embed =
            vb.pp("query_embed")
                .get_with_hints((cfg.num_queries, 2 * d), "weight", normal)?;
        let (class_head, class_embed) = if def.sigmoid_classes {
            let cvb = vb.pp("class_embed").pp(0);
            let bound = 1.0 / (d as f64).sqrt();
            let w = cvb.get_with_hints(
                (cfg.num_classes, d),
                "weight",
                Init::Uniform {
                    lo: -bound,
                    up: bound,
                },
            )?;
            let prior = -((1.0 - PRIOR_PROB) / PRIOR_PROB).ln();
            let b = cvb.get_with_hints(cfg.num_classes, "bias", Init::Const(prior))?;
            (ClassHead::Sigmoid, Linear::new(w, Some(b)))
        } else {
            let head = linear(d, cfg.num_classes + 1, vb.pp("class_embed").pp(0))?;
            (ClassHead::Softmax, head)
        };
        Ok(Self {
            backbone,
            backbone_levels,
            input_proj,
            position: PositionEmbeddingSine::deformable(d),
            level_embed,
            encoder,
            decoder,
            reference_points,
            query_embed,
            class_embed,
            bbox_embed: Mlp::new(d, d, 4, 3, vb.pp("bbox_embed").pp(0))?,
            class_head,
            hidden_dim: d,
        })
    }

    /// The backbone.
    pub fn backbone(&self) -> &Backbone {
        &self.backbone
    }

    /// The query and key of every decoder layer's self-attention, `(B, Q, d)` each, first
    /// layer to last, as that layer computed them for the decoder outputs `hs` `(L, B, Q,
    /// d)` of [`DeformableDetr::forward`]: layer `l` projects `h_{l−1} + query_pos` (the
    /// content query `tgt` for the first layer, `hs[l − 2]` after it) with its
    /// `self_attn.in_proj_*`, without the `1/sqrt(d/h)` query scale. Recomputed from `hs`
    /// rather than kept by the decoder: the same values (the decoder's self-attention reads
    /// exactly these inputs, dropout acts after it), at two `Q × d × d` products per layer,
    /// and the decoder stays as it is. Gradients reach the in-projections, the query
    /// embedding and `hs`, as through the reference's by-products.
    pub fn self_attention_qk(&self, hs: &Tensor) -> Result<Vec<(Tensor, Tensor)>> {
        let (layers, b, q, d) = hs.dims4()?;
        let decoder_layers = self.decoder.layers();
        if layers != decoder_layers.len() || d != self.hidden_dim || q != self.query_embed.dim(0)? {
            return Err(ModelError::Input {
                what: "decoder outputs".into(),
                reason: format!(
                    "expected ({}, B, {}, {}), got {:?}",
                    decoder_layers.len(),
                    self.query_embed.dim(0)?,
                    self.hidden_dim,
                    hs.dims()
                ),
            });
        }
        let expand = |t: Tensor| t.unsqueeze(0)?.broadcast_as((b, q, d));
        let query_pos = expand(self.query_embed.narrow(1, 0, d)?)?;
        let mut input = expand(self.query_embed.narrow(1, d, d)?)?;
        let mut out = Vec::with_capacity(layers);
        for (l, layer) in decoder_layers.iter().enumerate() {
            let x = (&input + &query_pos)?;
            out.push(layer.self_attn().in_projections_qk(&x, &x)?);
            if l + 1 < layers {
                input = hs.get(l)?;
            }
        }
        Ok(out)
    }

    /// The projected feature levels `(B, d, H_l, W_l)`, finest first.
    fn levels(&self, images: &Tensor, train: bool) -> Result<Vec<Tensor>> {
        let stages = self.backbone.forward_stages(images, train)?;
        let read = &stages[stages.len() - self.backbone_levels..];
        let mut srcs = Vec::with_capacity(self.input_proj.len());
        for (proj, feat) in self.input_proj.iter().zip(read) {
            srcs.push(proj.forward(feat)?);
        }
        for proj in &self.input_proj[self.backbone_levels..] {
            let input = match srcs.len() == self.backbone_levels {
                true => &stages[stages.len() - 1],
                false => &srcs[srcs.len() - 1],
            };
            srcs.push(proj.forward(input)?);
        }
        Ok(srcs)
    }

    /// Runs the detector on normalized images `(B, C, H, W)`.
    pub fn forward(&self, images: &Tensor, train: bool) -> Result<DetrOutput> {
        let srcs = self.levels(images, train)?;
        let d = self.hidden_dim;
        let (b, _, _, _) = srcs[0].dims4()?;
        let mut shapes = Vec::with_capacity(srcs.len());
        let mut flat = Vec::with_capacity(srcs.len());
        let mut pos = Vec::with_capacity(srcs.len());
        for (l, src) in srcs.iter().enumerate() {
            let (_, _, h, w) = src.dims4()?;
            shapes.push((h, w));
            flat.push(src.reshape((b, d, h * w))?.transpose(1, 2)?);
            let sine = self
                .position
                .forward(h, w, src.dtype(), src.device())?
                .reshape((1, d, h * w))?
                .transpose(1, 2)?;
            let level = self.level_embed.get(l)?.reshape((1, 1, d))?;
            pos.push(sine.broadcast_add(&level)?);
        }
        let levels = Levels::new(shapes)?;
        let src = Tensor::cat(&flat, 1)?.contiguous()?;
        let pos = Tensor::cat(&pos, 1)?.contiguous()?;
        let memory = self.encoder.forward(&src, &pos, &levels, train)?;

        let q = self.query_embed.dim(0)?;
        let query_pos = self.query_embed.narrow(1, 0, d)?;
        let tgt = self.query_embed.narrow(1, d, d)?;
        let reference = candle_nn::ops::sigmoid(&self.reference_points.forward(&query_pos)?)?;
        let expand = |t: &Tensor, last: usize| t.unsqueeze(0)?.broadcast_as((b, q, last));
        let (query_pos, tgt) = (expand(&query_pos, d)?, expand(&tgt, d)?);
        let reference = expand(&reference, 2)?;
        let hs = self
            .decoder
            .forward(&tgt, &query_pos, &reference, &memory, &levels, train)?;

        let logits = self.class_embed.forward(&hs)?;
        let offset = Tensor::cat(
            &[
                inverse_sigmoid(&reference)?,
                Tensor::zeros((b, q, 2), reference.dtype(), reference.device())?,
            ],
            2,
        )?;
        let boxes =
            candle_nn::ops::sigmoid(&self.bbox_embed.forward(&hs)?.broadcast_add(&offset)?)?;
        let layers = hs.dim(0)?;
        let mut aux_outputs = per_layer(&logits, &boxes)?;
        aux_outputs.truncate(layers - 1);
        Ok(DetrOutput {
            pred_logits: logits.get(layers - 1)?,
            pred_boxes: boxes.get(layers - 1)?,
            aux_outputs,
            enc_outputs: None,
            enc_proposals: None,
            hs,
            denoising: Vec::new(),
            class_head: self.class_head,
        })
    }
}

fn deformable_part(cfg: &DetrConfig) -> Result<DeformableConfig> {
    cfg.deformable.ok_or_else(|| ModelError::Config {
        field: "detr.deformable".into(),
        reason: "a Deformable detector needs its `deformable` settings".into(),
    })
}

/// The initial values that a `VarBuilder` hint cannot give, as the reference's
/// `_reset_parameters` sets them: every `sampling_offsets.bias` to the grid of
/// [`grid_init_bias`], and the box head's last layer to weight 0 and bias `(0, 0, −2, −2)`
/// (boxes start at the reference point, with sides of `sigmoid(−2)` ≈ 0.12). Call it on the
/// `varmap` of a freshly built model (`d3g-train` does); loading weights makes it moot.
pub fn reset_parameters(cfg: &DetrConfig, varmap: &VarMap) -> Result<()> {
    let def = deformable_part(cfg)?;
    let data = varmap.data().lock().map_err(|_| ModelError::Input {
        what: "variable map".into(),
        reason: "its lock is poisoned".into(),
    })?;
    let set = |name: &str, values: Vec<f32>| -> Result<()> {
        let var: &Var = data.get(name).ok_or_else(|| ModelError::Input {
            what: "variable map".into(),
            reason: format!("it has no `{name}`: build the Deformable model on it first"),
        })?;
        let t = Tensor::from_vec(values, var.shape(), var.device())?.to_dtype(var.dtype())?;
        Ok(var.set(&t)?)
    };
    let attn = |n_points| MsDeformAttnConfig {
        d_model: cfg.hidden_dim,
        n_levels: def.num_feature_levels,
        n_heads: cfg.nheads,
        n_points,
    };
    for i in 0..cfg.enc_layers {
        let name = format!("transformer.encoder.layers.{i}.self_attn.sampling_offsets.bias");
        set(&name, grid_init_bias(attn(def.enc_n_points)))?;
    }
    for i in 0..cfg.dec_layers {
        let name = format!("transformer.decoder.layers.{i}.cross_attn.sampling_offsets.bias");
        set(&name, grid_init_bias(attn(def.dec_n_points)))?;
    }
    let d = cfg.hidden_dim;
    set("bbox_embed.0.layers.2.weight", vec![0.0; 4 * d])?;
    set("bbox_embed.0.layers.2.bias", vec![0.0, 0.0, -2.0, -2.0])?;
    Ok(())
}
