//! The whole D3G model (detector + relation head) and its inference post-processing.
//!
//! Upstream: paolotron/D3G `models/detr_graph.py::GRAPHDETR` — the graph head
//! (`graph_embed.*`) runs on the decoder output of every layer (`hs`, `(L, B, Q, d)`), so
//! every layer's graph is supervised. [`ForwardOptions::without_graph`] skips it (phase-1
//! detector training); its parameters exist either way so checkpoints keep one layout.
//! With [`RelationHead::Egtr`] EGTR's head ([`crate::egtr`]) takes its place: it reads the
//! self-attention of every decoder layer and predicts the final layer's relations only.
//!
//! [`postprocess`] turns one image's outputs into plain Rust data for the CLI and the
//! evaluator: pixel xyxy boxes, labels = argmax over real classes, score = max softmax
//! probability over real classes (as D3G's `inference`; a sigmoid class head's score is its
//! largest sigmoid, see [`ClassHead`]), and `blocked_by[i][j]` =
//! sigmoid of [`crate::graph_head::blocked_by_logits`] with the diagonal zeroed.

use candle_core::{DType, Device, Tensor, D};
use candle_nn::VarBuilder;

use crate::backbone::Backbone;
use crate::config::{D3gConfig, RelationHead};
use crate::deformable::detector::DeformableDetr;
use crate::denoising::DenoisingQueries;
use crate::detr::{ClassHead, Detr, DetrOutput};
use crate::egtr::{EgtrHead, RelationLogits};
use crate::graph_head::{blocked_by_logits, GraphHead, PairInputs};
use crate::{ops, ModelError, Result};

/// What [`D3g::forward`] runs, and in which mode.
///
/// ```
/// use d3g_model::d3g::ForwardOptions;
///
/// let phase1 = ForwardOptions::training().without_graph();
/// assert_eq!(phase1, ForwardOptions { graph: false, train: true });
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ForwardOptions {
    /// Run the graph head on every decoder layer; `false` runs the detector alone and
    /// leaves [`D3gOutput::graph_logits`] `None`.
    pub graph: bool,
    /// Training mode (candle's `ModuleT` flag): dropout on, batch norm on batch statistics
    /// with a running-statistics update. Off, the model is deterministic.
    pub train: bool,
}

impl ForwardOptions {
    /// Evaluation mode with the graph head: what prediction and evaluation run.
    pub const fn inference() -> Self {
        Self {
            graph: true,
            train: false,
        }
    }

    /// Training mode with the graph head.
    pub const fn training() -> Self {
        Self {
            graph: true,
            train: true,
        }
    }

    /// The same mode without the graph head (the detector alone).
    pub const fn without_graph(self) -> Self {
        Self {
            graph: false,
            ..self
        }
    }
}

/// What [`D3g::forward`] returns.
#[derive(Debug, Clone)]
pub struct D3gOutput {
    /// The detector's outputs.
    pub detr: DetrOutput,
    /// Raw graph logits of every decoder layer `(L, B, Q, Q)`, reference orientation
    /// (`[i][j]`: query i lies on query j); `None` when run without the graph head. With
    /// EGTR's head, the final layer only (`L = 1`): the logit of its edge probability
    /// ([`crate::egtr::EdgeProbability`]).
    pub graph_logits: Option<Tensor>,
    /// EGTR's relation and connectivity logits of the final layer, which its loss reads;
    /// `None` with D3G's head or without the graph head.
    pub relation: Option<RelationLogits>,
}

impl D3gOutput {
    /// Every output cast to `dtype` (differentiably): the loss of a half-precision compute
    /// copy is taken in f32.
    pub fn to_dtype(&self, dtype: DType) -> Result<Self> {
        let cast = |t: &Tensor| t.to_dtype(dtype);
        let pair = |(a, b): &(Tensor, Tensor)| -> candle_core::Result<(Tensor, Tensor)> {
            Ok((cast(a)?, cast(b)?))
        };
        let d = &self.detr;
        Ok(Self {
            detr: DetrOutput {
                pred_logits: cast(&d.pred_logits)?,
                pred_boxes: cast(&d.pred_boxes)?,
                aux_outputs: d
                    .aux_outputs
                    .iter()
                    .map(pair)
                    .collect::<candle_core::Result<_>>()?,
                enc_outputs: d.enc_outputs.as_ref().map(pair).transpose()?,
                enc_proposals: d.enc_proposals.as_ref().map(pair).transpose()?,
                hs: cast(&d.hs)?,
                denoising: d
                    .denoising
                    .iter()
                    .map(pair)
                    .collect::<candle_core::Result<_>>()?,
                class_head: d.class_head,
            },
            graph_logits: self.graph_logits.as_ref().map(cast).transpose()?,
            relation: self
                .relation
                .as_ref()
                .map(|r| r.to_dtype(dtype))
                .transpose()?,
        })
    }
}

/// The detector whose decoder queries the graph head reads.
#[derive(Debug, Clone)]
pub enum Detector {
    /// DETR (`detr.deformable` absent).
    Detr(Detr),
    /// Deformable DETR (`detr.deformable` set).
    Deformable(DeformableDetr),
}

impl Detector {
    /// Builds the detector that `cfg.detr` describes under `vb` (the model root).
    pub fn new(cfg: &D3gConfig, vb: VarBuilder) -> Result<Self> {
        Ok(match cfg.detr.deformable {
            Some(_) => Self::Deformable(DeformableDetr::new(&cfg.detr, vb)?),
            None => Self::Detr(Detr::new(&cfg.detr, vb)?),
        })
    }

    /// Runs the detector on normalized images `(B, C, H, W)`.
    pub fn forward(&self, images: &Tensor, train: bool) -> Result<DetrOutput> {
        match self {
            Self::Detr(d) => d.forward(images, train),
            Self::Deformable(d) => d.forward(images, train),
        }
    }

    /// The backbone.
    pub fn backbone(&self) -> &Backbone {
        match self {
            Self::Detr(d) => d.backbone(),
            Self::Deformable(d) => d.backbone(),
        }
    }
}

/// The head that relates the decoder queries.
#[derive(Debug, Clone)]
enum Relations {
    /// D3G's dense graph transformer (`graph_embed.*`).
    Dense(GraphHead),
    /// EGTR's head (parameters at the root).
    Egtr(EgtrHead),
}

/// A detector + relation head: D3G (the dense graph transformer) on DETR or on Deformable
/// DETR, or the EGTR baseline on Deformable DETR.
#[derive(Debug, Clone)]
pub struct D3g {
    detector: Detector,
    relations: Relations,
    device: Device,
    config: D3gConfig,
}

impl D3g {
    /// Validates `cfg` and loads the model under `vb` (the root: `backbone.0.body.*`,
    /// `transformer.*`, …, `graph_embed.*` or EGTR's `proj_q.*`, …).
    pub fn new(cfg: &D3gConfig, vb: VarBuilder) -> Result<Self> {
        cfg.validate()?;
        let relations = match &cfg.relation_head {
            RelationHead::Dense => {
                Relations::Dense(GraphHead::new(&cfg.graph, vb.pp("graph_embed"))?)
            }
            RelationHead::Egtr(egtr) => Relations::Egtr(EgtrHead::new(
                egtr,
                cfg.detr.hidden_dim,
                cfg.detr.dec_layers,
                vb.clone(),
            )?),
        };
        Ok(Self {
            detector: Detector::new(cfg, vb.clone())?,
            relations,
            device: vb.device().clone(),
            config: cfg.clone(),
        })
    }

    /// The configuration the model was built from.
    pub fn config(&self) -> &D3gConfig {
        &self.config
    }

    /// The device the parameters live on (inputs go there).
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// The detector alone.
    pub fn detector(&self) -> &Detector {
        &self.detector
    }

    /// Runs the model on normalized images `(B, C, S, S)` (C = 3, or 4 with the depth plane
    /// last), with or without the graph head, in training or evaluation mode (`options`).
    pub fn forward(&self, images: &Tensor, options: ForwardOptions) -> Result<D3gOutput> {
        let ForwardOptions { graph, train } = options;
        let detr = self.detector.forward(images, train)?;
        if !graph {
            return Ok(D3gOutput {
                detr,
                graph_logits: None,
                relation: None,
            });
        }
        if let Relations::Egtr(head) = &self.relations {
            let Detector::Deformable(detector) = &self.detector else {
                return Err(ModelError::Config {
                    field: "relation_head".into(),
                    reason: "the EGTR head needs a Deformable detector".into(),
                });
            };
            let qk = detector.self_attention_qk(&detr.hs)?;
            let last = detr.hs.get(detr.hs.dim(0)? - 1)?;
            let relation = head.forward(&qk, &last)?;
            let edges = relation.edge_logits(head.config().edge_probability)?;
            return Ok(D3gOutput {
                detr,
                graph_logits: Some(edges.unsqueeze(0)?),
                relation: Some(relation),
            });
        }
        let graph_logits = Some(self.graph_logits(images, &detr, train)?);
        Ok(D3gOutput {
            detr,
            graph_logits,
            relation: None,
        })
    }

    /// [`D3g::forward`] in training mode with DN-DETR's `denoising` queries decoded beside the
    /// matching ones ([`Detr::forward_denoising`]); the graph head sees the matching
    /// queries only.
    pub fn forward_denoising(
        &self,
        images: &Tensor,
        with_graph: bool,
        denoising: &DenoisingQueries,
    ) -> Result<D3gOutput> {
        let Detector::Detr(detector) = &self.detector else {
            return Err(ModelError::Input {
                what: "denoising queries".into(),
                reason: "a Deformable detector has no denoising queries".into(),
            });
        };
        let detr = detector.forward_denoising(images, denoising)?;
        let graph_logits = if with_graph {
            Some(self.graph_logits(images, &detr, true)?)
        } else {
            None
        };
        Ok(D3gOutput {
            detr,
            graph_logits,
            relation: None,
        })
    }

    /// D3G's graph head on every decoder layer.
    fn graph_logits(&self, images: &Tensor, detr: &DetrOutput, train: bool) -> Result<Tensor> {
        let Relations::Dense(graph_embed) = &self.relations else {
            return Err(ModelError::Config {
                field: "relation_head".into(),
                reason: "the EGTR head runs with a Deformable detector only".into(),
            });
        };
        let kind = self.config.graph.pair_features;
        if kind.dim() == 0 {
            return graph_embed.forward(&detr.hs, train);
        }
        // Every decoder layer's boxes, first to last, as the head's deep supervision sees them.
        let mut layers: Vec<&Tensor> = detr.aux_outputs.iter().map(|(_, b)| b).collect();
        layers.push(&detr.pred_boxes);
        let boxes = Tensor::stack(&layers, 0)?;
        let depth = match kind.uses_depth() {
            true => Some(images.narrow(1, 3, 1)?.squeeze(1)?),
            false => None,
        };
        let pairs = PairInputs {
            boxes: &boxes,
            depth: depth.as_ref(),
        };
        graph_embed.forward_with_pairs(&detr.hs, Some(&pairs), train)
    }
}

/// One image's predictions as plain data (all `Q` queries, unfiltered).
#[derive(Debug, Clone, PartialEq)]
pub struct Detections {
    /// Pixel `[x1, y1, x2, y2]` in the frame of the given image size.
    pub boxes: Vec<[f64; 4]>,
    /// Argmax over the real classes (the "no object" logit excluded).
    pub labels: Vec<u32>,
    /// Max softmax probability over the real classes (max sigmoid with a sigmoid class
    /// head).
    pub scores: Vec<f64>,
    /// `blocked_by[i][j]`: probability that query i is blocked by query j (j lies on i);
    /// diagonal 0. Empty when the model ran without its graph head.
    pub blocked_by: Vec<Vec<f64>>,
}

fn rows(t: &Tensor) -> Result<Vec<Vec<f64>>> {
    Ok(t.to_dtype(DType::F64)?.to_vec2::<f64>()?)
}

/// Post-processes image `index` of a batch into [`Detections`], boxes scaled to
/// `width × height` pixels. Uses the final decoder layer.
pub fn postprocess(out: &D3gOutput, index: usize, width: f64, height: f64) -> Result<Detections> {
    let logits = &out.detr.pred_logits;
    let (b, _, c1) = logits.dims3()?;
    if index >= b {
        return Err(ModelError::Input {
            what: "postprocess index".into(),
            reason: format!("image {index} is out of range for a batch of {b}"),
        });
    }
    // Broken weights or a broken input give NaN, which no threshold keeps: an error naming
    // the output, never an empty answer.
    let finite = |output: &str, t: &Tensor| -> Result<()> {
        let values = t.flatten_all()?.to_dtype(DType::F64)?.to_vec1::<f64>()?;
        match values.iter().filter(|v| !v.is_finite()).count() {
            0 => Ok(()),
            count => Err(ModelError::NonFiniteOutput {
                output: output.to_string(),
                index,
                count,
            }),
        }
    };
    let image_logits = logits.get(index)?;
    finite("class logits", &image_logits)?;
    let image_boxes = out.detr.pred_boxes.get(index)?;
    finite("boxes", &image_boxes)?;
    let probs = match out.detr.class_head {
        ClassHead::Softmax => ops::softmax(&image_logits, D::Minus1)?.narrow(1, 0, c1 - 1)?,
        ClassHead::Sigmoid => candle_nn::ops::sigmoid(&image_logits)?,
    };
    let probs = rows(&probs)?;
    let mut labels = Vec::with_capacity(probs.len());
    let mut scores = Vec::with_capacity(probs.len());
    for p in &probs {
        let (arg, best) = p
            .iter()
            .enumerate()
            .fold((0usize, f64::NEG_INFINITY), |acc, (i, &v)| {
                if v > acc.1 {
                    (i, v)
                } else {
                    acc
                }
            });
        labels.push(arg as u32);
        scores.push(best);
    }
    let boxes = rows(&image_boxes)?
        .into_iter()
        .map(|r| {
            let (cx, cy, w, h) = (r[0], r[1], r[2], r[3]);
            [
                (cx - w / 2.0) * width,
                (cy - h / 2.0) * height,
                (cx + w / 2.0) * width,
                (cy + h / 2.0) * height,
            ]
        })
        .collect();
    let blocked_by = match &out.graph_logits {
        Some(g) => {
            let layers = g.dim(0)?;
            let last = g.get(layers - 1)?.narrow(0, index, 1)?;
            finite("graph logits", &last)?;
            let p = candle_nn::ops::sigmoid(&blocked_by_logits(&last)?)?.squeeze(0)?;
            let mut m = rows(&p)?;
            for (i, row) in m.iter_mut().enumerate() {
                row[i] = 0.0;
            }
            m
        }
        None => Vec::new(),
    };
    Ok(Detections {
        boxes,
        labels,
        scores,
        blocked_by,
    })
}
