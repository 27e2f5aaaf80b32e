//! The DETR detector: backbone, 1×1 input projection, sine positions, transformer, heads.
//!
//! Upstream: facebookresearch/detr `models/detr.py::DETR`. Keys: `backbone.0.body.*`,
//! `input_proj.{weight (d, C, 1, 1), bias}`, `transformer.*`, `query_embed.weight`
//! (learned queries only), `class_embed.{weight, bias}` (`num_classes + 1` outputs, the last
//! is "no object"), `bbox_embed.layers.{0,1,2}.*` (boxes = sigmoid, normalized cxcywh).
//! Differences: no padding masks (batches are same-size), the 1×1 `input_proj` is computed
//! as one matmul over the flattened feature map (same parameters), and
//! [`QuerySelection::TwoStage`] replaces learned queries by encoder proposals with per-layer
//! box refinement ([`crate::query_selection`]).

use candle_core::{Module, Result as CResult, Tensor};
use candle_nn::{Init, VarBuilder};

use crate::backbone::Backbone;
use crate::config::{DetrConfig, QuerySelection};
use crate::denoising::DenoisingQueries;
use crate::mlp::{linear, Linear, Mlp};
use crate::position_encoding::PositionEmbeddingSine;
use crate::query_selection::{DenoisingInputs, TwoStageQueries};
use crate::transformer::{Transformer, TransformerConfig};
use crate::{ModelError, Result};

/// How the class logits turn into probabilities.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ClassHead {
    /// DETR: `C + 1` logits, a softmax over them, the last being "no object".
    #[default]
    Softmax,
    /// Deformable DETR: `C` independent sigmoid logits, no "no object" column (trained with
    /// a sigmoid focal loss).
    Sigmoid,
}

/// What the detector returns (shapes for batch `B`, `Q` queries, `C` classes, `L` decoder layers).
#[derive(Debug, Clone)]
pub struct DetrOutput {
    /// Final-layer class logits `(B, Q, C + 1)`.
    pub pred_logits: Tensor,
    /// Final-layer boxes `(B, Q, 4)`, normalized cxcywh in `[0, 1]`.
    pub pred_boxes: Tensor,
    /// `(logits, boxes)` of decoder layers `0..L-1` (deep supervision), first to last-but-one.
    pub aux_outputs: Vec<(Tensor, Tensor)>,
    /// Two-stage encoder proposals `(logits (B, Q, C + 1), boxes (B, Q, 4))`; `None` with
    /// learned queries.
    pub enc_outputs: Option<(Tensor, Tensor)>,
    /// Two-stage proposals of every encoder token `(logits (B, h*w, C + 1), boxes (B, h*w,
    /// 4))`, of which `enc_outputs` are the selected rows; `None` with learned queries.
    pub enc_proposals: Option<(Tensor, Tensor)>,
    /// Normed decoder outputs of every layer `(L, B, Q, d)` (the graph head's input).
    pub hs: Tensor,
    /// `(logits (B, N, C + 1), boxes (B, N, 4))` of the denoising queries at every decoder
    /// layer, first to last; empty unless run by [`Detr::forward_denoising`].
    pub denoising: Vec<(Tensor, Tensor)>,
    /// How the logits read: with [`ClassHead::Sigmoid`] every `C + 1` above is `C`.
    pub class_head: ClassHead,
}

#[derive(Debug, Clone)]
enum Queries {
    Learned { query_embed: Tensor },
    TwoStage(TwoStageQueries),
}

/// DETR.
#[derive(Debug, Clone)]
pub struct Detr {
    backbone: Backbone,
    input_proj: Linear,
    position: PositionEmbeddingSine,
    transformer: Transformer,
    queries: Queries,
    class_embed: Linear,
    bbox_embed: Mlp,
    /// Content embedding of the denoising queries' labels, `(C, d)`; only with
    /// `denoising` configured.
    label_enc: Option<candle_nn::Embedding>,
    hidden_dim: usize,
}

impl Detr {
    /// Validates `cfg` and loads the detector under `vb` (the model root).
    pub fn new(cfg: &DetrConfig, vb: VarBuilder) -> Result<Self> {
        cfg.validate()?;
        let d = cfg.hidden_dim;
        let backbone = Backbone::new(&cfg.backbone, vb.pp("backbone").pp(0).pp("body"))?;
        let c = backbone.out_channels();
        let input_proj = {
            let vb = vb.pp("input_proj");
            let bound = 1.0 / (c as f64).sqrt();
            let w = vb.get_with_hints(
                (d, c, 1, 1),
                "weight",
                Init::Uniform {
                    lo: -bound,
                    up: bound,
                },
            )?;
            let b = vb.get_with_hints(
                d,
                "bias",
                Init::Uniform {
                    lo: -bound,
                    up: bound,
                },
            )?;
            Linear::new(w.reshape((d, c))?, Some(b))
        };
        let tcfg = TransformerConfig {
            d_model: d,
            nhead: cfg.nheads,
            num_encoder_layers: cfg.enc_layers,
            num_decoder_layers: cfg.dec_layers,
            dim_feedforward: cfg.dim_feedforward,
            dropout: cfg.dropout,
            pre_norm: cfg.pre_norm,
        };
        let transformer = Transformer::new(&tcfg, vb.pp("transformer"))?;
        let queries = match cfg.query_selection {
            QuerySelection::Learned => Queries::Learned {
                query_embed: vb.pp("query_embed").get_with_hints(
                    (cfg.num_queries, d),
                    "weight",
                    Init::Randn {
                        mean: 0.0,
                        stdev: 1.0,
                    },
                )?,
            },
            QuerySelection::TwoStage => Queries::TwoStage(
                TwoStageQueries::new(d, cfg.num_queries, cfg.num_classes, vb.pp("transformer"))?
                    .with_nms(cfg.query_nms_iou),
            ),
            QuerySelection::TwoStageMemory => Queries::TwoStage(
                TwoStageQueries::with_memory_content(
                    d,
                    cfg.num_queries,
                    cfg.num_classes,
                    vb.pp("transformer"),
                )?
                .with_nms(cfg.query_nms_iou),
            ),
        };
        let label_enc = match cfg.denoising {
            Some(_) => {
                let init = Init::Randn {
                    mean: 0.0,
                    stdev: 1.0,
                };
                let w = vb
                    .pp("label_enc")
                    .get_with_hints((cfg.num_classes, d), "weight", init)?;
                Some(candle_nn::Embedding::new(w, d))
            }
            None => None,
        };
        Ok(Self {
            backbone,
            input_proj,
            label_enc,
            position: PositionEmbeddingSine::detr(d),
            transformer,
            queries,
            class_embed: linear(d, cfg.num_classes + 1, vb.pp("class_embed"))?,
            bbox_embed: Mlp::new(d, d, 4, 3, vb.pp("bbox_embed"))?,
            hidden_dim: d,
        })
    }

    /// The backbone (e.g. to read its stride).
    pub fn backbone(&self) -> &Backbone {
        &self.backbone
    }

    /// Feature map `(B, C, h, w)` → projected tokens `(B, h*w, d)`.
    fn project(&self, feat: &Tensor) -> CResult<Tensor> {
        let (b, c, h, w) = feat.dims4()?;
        let x = feat.reshape((b, c, h * w))?.transpose(1, 2)?.contiguous()?;
        self.input_proj.forward(&x)
    }

    /// Runs the detector on normalized images `(B, 3, H, W)`.
    pub fn forward(&self, images: &Tensor, train: bool) -> Result<DetrOutput> {
        self.run(images, None, train)
    }

    /// A training forward pass that also decodes `denoising` queries
    /// ([`crate::denoising`]); the matching queries' outputs are those of
    /// [`Detr::forward`], and the denoising ones come in [`DetrOutput::denoising`].
    /// The model must have been built with `denoising` in its configuration.
    pub fn forward_denoising(
        &self,
        images: &Tensor,
        denoising: &DenoisingQueries,
    ) -> Result<DetrOutput> {
        let Some(label_enc) = &self.label_enc else {
            return Err(ModelError::Input {
                what: "denoising queries".into(),
                reason: "the model has no label embedding: its configuration has no `denoising`"
                    .into(),
            });
        };
        let content = label_enc.forward(&denoising.labels)?;
        let inputs = DenoisingInputs {
            content: &content,
            reference: &denoising.boxes,
            attn_mask: &denoising.attn_mask,
        };
        self.run(images, Some(inputs), true)
    }

    fn run(
        &self,
        images: &Tensor,
        denoising: Option<DenoisingInputs>,
        train: bool,
    ) -> Result<DetrOutput> {
        let feat = self.backbone.forward(images, train)?;
        let (b, _, h, w) = feat.dims4()?;
        let src = self.project(&feat)?;
        let pos = self
            .position
            .forward(h, w, src.dtype(), src.device())?
            .reshape((1, self.hidden_dim, h * w))?
            .transpose(1, 2)?
            .contiguous()?;
        let memory = self.transformer.encoder.forward(&src, Some(&pos), train)?;
        let decoder = &self.transformer.decoder;
        let (hs, boxes, enc_outputs, enc_proposals, dn) = match &self.queries {
            Queries::Learned { query_embed } => {
                let (q, d) = query_embed.dims2()?;
                let tgt = Tensor::zeros((b, q, d), src.dtype(), src.device())?;
                let query_pos = query_embed.unsqueeze(0)?;
                let hs = decoder.forward(&tgt, &memory, Some(&pos), Some(&query_pos), train)?;
                let boxes = candle_nn::ops::sigmoid(&self.bbox_embed.forward(&hs)?)?;
                (hs, boxes, None, None, None)
            }
            Queries::TwoStage(two) => {
                let bbox = &self.bbox_embed;
                let out = two.forward(&memory, &pos, (h, w), decoder, bbox, denoising, train)?;
                let (selected, every) = (Some(out.enc_outputs), Some(out.proposals));
                (out.hs, out.boxes, selected, every, out.denoising)
            }
        };
        let denoising = match dn {
            Some((dn_hs, dn_boxes)) => per_layer(&self.class_embed.forward(&dn_hs)?, &dn_boxes)?,
            None => Vec::new(),
        };
        let logits = self.class_embed.forward(&hs)?;
        let layers = hs.dim(0)?;
        let mut aux_outputs = per_layer(&logits, &boxes)?;
        aux_outputs.truncate(layers - 1);
        Ok(DetrOutput {
            pred_logits: logits.get(layers - 1)?,
            pred_boxes: boxes.get(layers - 1)?,
            aux_outputs,
            enc_outputs,
            enc_proposals,
            hs,
            denoising,
            class_head: ClassHead::Softmax,
        })
    }
}

/// `(logits, boxes)` of every decoder layer from the stacked `(L, B, Q, ·)` tensors.
pub(crate) fn per_layer(logits: &Tensor, boxes: &Tensor) -> CResult<Vec<(Tensor, Tensor)>> {
    (0..logits.dim(0)?)
        .map(|i| Ok((logits.get(i)?, boxes.get(i)?)))
        .collect()
}
