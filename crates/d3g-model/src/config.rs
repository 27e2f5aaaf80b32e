//! Model configurations, presets and their validation.
//!
//! Field names follow DETR's command-line flags (`hidden_dim`, `nheads`, `enc_layers`,
//! `dec_layers`, `dim_feedforward`, `num_queries`, `pre_norm`) and D3G's `GRAPH_HEAD` config.
//! Presets are associated functions; there is deliberately no `Default`. `validate()` checks
//! every rule before anything is built and names the offending field.
//!
//! `num_classes` is DETR's "max id + 1" (98 for MetaGraspNetV2, whose category ids run to 97):
//! the class head has `num_classes + 1` outputs, the last one being "no object".

use serde::{Deserialize, Serialize};

use crate::backbone::{BackboneConfig, BackboneKind};
use crate::egtr::EgtrConfig;
use crate::graph_head::{EdgeInit, GraphHeadConfig, PairFeatures};
use crate::{ModelError, Result};

/// How the decoder's object queries are formed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum QuerySelection {
    /// DETR: `query_embed.weight` learned positional queries, zero content, boxes predicted
    /// from scratch at every layer. The paper's setting.
    Learned,
    /// Two-stage query selection (our CPU speed-up, not in the paper): an encoder proposal
    /// head scores every encoder token, the top `num_queries` give detached reference boxes,
    /// content queries are learned, the query position is an MLP of the box's sine embedding
    /// and boxes are refined at every decoder layer. See [`crate::query_selection`].
    TwoStage,
    /// [`QuerySelection::TwoStage`] whose content queries are the selected encoder tokens'
    /// proposal features (`enc_output_norm(enc_output(memory))`, detached) instead of a
    /// learned `tgt_embed`, as RT-DETR: each decoder query starts from its token's own
    /// features, so it does not have to find its object's class by dense cross-attention
    /// first. The default of the CPU preset.
    TwoStageMemory,
}

impl QuerySelection {
    /// Whether queries come from encoder proposals (either two-stage variant).
    pub fn is_two_stage(self) -> bool {
        matches!(self, Self::TwoStage | Self::TwoStageMemory)
    }
}

/// The DETR detector.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DetrConfig {
    /// Convolutional backbone.
    pub backbone: BackboneConfig,
    /// Transformer width `d`.
    pub hidden_dim: usize,
    /// Attention heads.
    pub nheads: usize,
    /// Encoder layers.
    pub enc_layers: usize,
    /// Decoder layers (= supervised layers).
    pub dec_layers: usize,
    /// Hidden size of the transformer feed-forward blocks.
    pub dim_feedforward: usize,
    /// Dropout in the transformer (training only).
    pub dropout: f32,
    /// Object queries per image.
    pub num_queries: usize,
    /// Max category id + 1; the class head has `num_classes + 1` outputs.
    pub num_classes: usize,
    /// Pre-norm transformer layers instead of DETR's post-norm.
    pub pre_norm: bool,
    /// Square input side in pixels.
    pub image_size: usize,
    /// How queries are formed.
    pub query_selection: QuerySelection,
    /// Denoising queries in training (DN-DETR; two-stage selection only). `None`, the
    /// default of every preset: none.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub denoising: Option<DenoisingConfig>,
    /// Two-stage selection only: a proposal whose box overlaps an already selected one at
    /// IoU above this is passed over (class-agnostic non-maximum suppression in score
    /// order), so that the queries start on different objects; the passed-over ones fill
    /// the queries left when too few remain. `None`: plain top-k.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub query_nms_iou: Option<f64>,
    /// Deformable DETR's multi-scale encoder and decoder in place of DETR's
    /// ([`crate::deformable`]); `None`: DETR. Absent from older configurations.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub deformable: Option<DeformableConfig>,
}

/// Deformable DETR (Zhu et al., 2021) as D3G configures it (`configs/def_detr_graphdense.yaml`
/// of paolotron/D3G): multi-scale deformable attention over several feature levels, learned
/// queries with predicted reference points, no two-stage and no box refinement.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DeformableConfig {
    /// Feature levels (`num_feature_levels`, 4 in the reference): the backbone's last three
    /// stages (strides 8, 16, 32 of a ResNet), then 3×3 stride-2 convolutions, the first on
    /// the last stage, each further one on the previous level. 1 reads the last stage only.
    pub num_feature_levels: usize,
    /// Sampling points per head and level in the encoder (`enc_n_points`, 4).
    pub enc_n_points: usize,
    /// Sampling points per head and level in the decoder's cross-attention (`dec_n_points`, 4).
    pub dec_n_points: usize,
    /// The reference's class head: `num_classes` sigmoid logits, no "no object" column,
    /// trained with a sigmoid focal loss. `false`: `num_classes + 1` softmax logits as DETR,
    /// so that a comparison with the DETR detector differs in the transformer only.
    pub sigmoid_classes: bool,
}

impl DeformableConfig {
    /// The reference's settings: 4 levels, 4 points in encoder and decoder, sigmoid classes.
    pub fn reference() -> Self {
        Self {
            num_feature_levels: 4,
            enc_n_points: 4,
            dec_n_points: 4,
            sigmoid_classes: true,
        }
    }

    /// Levels read from the backbone: the last three stages, or the last one with a single
    /// level.
    pub fn backbone_levels(&self) -> usize {
        if self.num_feature_levels == 1 {
            1
        } else {
            3
        }
    }
}

/// DN-DETR's denoising training: every step also decodes `groups` noised copies of the
/// ground-truth boxes and labels, each copy reconstructing its own objects
/// ([`crate::denoising`]). Training only; inference never sees them.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DenoisingConfig {
    /// Noised copies of the ground truth per image.
    pub groups: usize,
    /// Probability that a copy's label is replaced by a uniformly drawn class (DN-DETR: 0.2).
    pub label_noise: f64,
    /// Box noise λ (DN-DETR: 0.4): the centre moves by up to `λ·w/2`, `λ·h/2` and each side
    /// is scaled by a factor in `[1 − λ, 1 + λ]`.
    pub box_noise: f64,
}

impl DenoisingConfig {
    /// DN-DETR's settings (label noise 0.2, box noise 0.4) with `groups` copies.
    pub fn dn_detr(groups: usize) -> Self {
        Self {
            groups,
            label_noise: 0.2,
            box_noise: 0.4,
        }
    }
}

/// Which head predicts the relations between the decoder queries.
///
/// JSON `"dense"` (the default: a model card without the field is D3G) or
/// `{"egtr": {…}}`; TOML `relation_head = "dense"` or a `[model.relation_head.egtr]` table.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RelationHead {
    /// D3G's dense graph transformer over the decoder outputs ([`crate::graph_head`],
    /// configured by [`D3gConfig::graph`]), on every decoder layer.
    #[default]
    Dense,
    /// EGTR's head on the self-attention of every decoder layer ([`crate::egtr`]), the
    /// final layer only. Needs a Deformable detector (`detr.deformable`); the `graph`
    /// settings are then not read.
    Egtr(EgtrConfig),
}

impl RelationHead {
    /// Whether this is D3G's dense head (the default, left out of a written card).
    pub fn is_dense(&self) -> bool {
        matches!(self, Self::Dense)
    }
}

/// The whole D3G model: detector plus relation head.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct D3gConfig {
    /// The detector.
    pub detr: DetrConfig,
    /// D3G's graph head (`graph.in_dim` must equal `detr.hidden_dim`); read only when
    /// `relation_head` is [`RelationHead::Dense`].
    pub graph: GraphHeadConfig,
    /// Which relation head the model has; absent from cards written before EGTR (dense).
    #[serde(default, skip_serializing_if = "RelationHead::is_dense")]
    pub relation_head: RelationHead,
}

fn bad(field: &str, reason: impl Into<String>) -> ModelError {
    ModelError::Config {
        field: field.to_string(),
        reason: reason.into(),
    }
}

/// Output stride of a backbone configuration, as [`crate::backbone::Backbone::stride`] will
/// report it once built: ResNets 32 (16 with `stride16`); the small CNN 2 for its stem, then
/// ×2 per stage until 8 (16 with `stride16`) is reached.
pub fn backbone_stride(cfg: &BackboneConfig) -> usize {
    match &cfg.kind {
        BackboneKind::Small { channels } => {
            let target = cfg.small_target_stride();
            channels
                .iter()
                .fold(2, |s, _| if s < target { s * 2 } else { s })
        }
        _ if cfg.stride16 => 16,
        _ => 32,
    }
}

/// Output stride of every backbone stage, first to last, as
/// [`crate::backbone::Backbone::stage_shapes`] will report it once built.
pub fn backbone_stage_strides(cfg: &BackboneConfig) -> Vec<usize> {
    match &cfg.kind {
        BackboneKind::Small { channels } => {
            let target = cfg.small_target_stride();
            let mut stride = 2;
            channels
                .iter()
                .map(|_| {
                    if stride < target {
                        stride *= 2;
                    }
                    stride
                })
                .collect()
        }
        _ if cfg.stride16 => vec![4, 8, 16],
        _ => vec![4, 8, 16, 32],
    }
}

impl DetrConfig {
    /// The paper's detector: ResNet-50 (frozen BN), d=256, 8 heads, 6+6 layers, FFN 2048,
    /// 100 learned queries, 98 classes, dropout 0.1, 512² input.
    pub fn detr_r50() -> Self {
        Self {
            backbone: BackboneConfig {
                kind: BackboneKind::ResNet50,
                stride16: false,
                frozen_bn: true,
                input_channels: 3,
                small_stride: None,
            },
            hidden_dim: 256,
            nheads: 8,
            enc_layers: 6,
            dec_layers: 6,
            dim_feedforward: 2048,
            dropout: 0.1,
            num_queries: 100,
            num_classes: 98,
            pre_norm: false,
            image_size: 512,
            query_selection: QuerySelection::Learned,
            denoising: None,
            query_nms_iou: None,
            deformable: None,
        }
    }

    /// D3G-Deformable's detector (`configs/def_detr_graphdense.yaml`): ResNet-50 (frozen BN)
    /// read at strides 8, 16, 32 plus one extra level at 64, d=256, 8 heads, 6+6 layers, FFN
    /// 1024, 4 sampling points, 100 learned queries, 98 sigmoid classes, dropout 0.1, 512²
    /// input.
    pub fn deformable_r50() -> Self {
        Self {
            dim_feedforward: 1024,
            deformable: Some(DeformableConfig::reference()),
            ..Self::detr_r50()
        }
    }

    /// The small CPU Deformable detector: [`DetrConfig::cpu_small`]'s CNN, d, heads, layers
    /// and FFN, its stages downsampled to stride 32 and read at strides 8, 16, 32 plus an
    /// extra level at 64 (16², 8², 4² and 2² tokens at 128²: 340 in all), 4 sampling points,
    /// 20 learned queries and the softmax class head of DETR (`sigmoid_classes` off), so
    /// that it differs from the default detector in the transformer only.
    pub fn cpu_small_deformable() -> Self {
        let mut cfg = Self::cpu_small();
        cfg.backbone.stride16 = false;
        cfg.backbone.small_stride = Some(32);
        cfg.query_selection = QuerySelection::Learned;
        cfg.query_nms_iou = None;
        cfg.deformable = Some(DeformableConfig {
            sigmoid_classes: false,
            ..DeformableConfig::reference()
        });
        cfg
    }

    /// The default CPU training detector: the small 32/48/96/160 CNN at stride 16 (8×8
    /// tokens), d=128, 8 heads, 2+2 layers, FFN 512, 20 two-stage queries selected with
    /// class-agnostic NMS at IoU 0.5, 98 classes, no dropout (deterministic training), 128²
    /// input.
    ///
    /// Stride 16 rather than 8: a 16 × 16 grid learns faster per step once the encoder loss
    /// supervises every token, but its step costs 2.8× an 8 × 8 one on the CPU, and at equal
    /// wall time the 8 × 8 grid is ahead (docs/experiments/2026-12-24-token-grid.md). The
    /// selection NMS keeps the queries on different objects: without it a third of the
    /// confident predictions duplicated another, and one seed in three did not learn
    /// within the budget (docs/experiments/2026-12-24-token-grid.md, "At full length").
    pub fn cpu_small() -> Self {
        Self {
            backbone: BackboneConfig {
                kind: BackboneKind::Small {
                    channels: vec![32, 48, 96, 160],
                },
                stride16: true,
                frozen_bn: false,
                input_channels: 3,
                small_stride: None,
            },
            hidden_dim: 128,
            nheads: 8,
            enc_layers: 2,
            dec_layers: 2,
            dim_feedforward: 512,
            dropout: 0.0,
            num_queries: 20,
            num_classes: 98,
            pre_norm: false,
            image_size: 128,
            query_selection: QuerySelection::TwoStageMemory,
            denoising: None,
            query_nms_iou: Some(0.5),
            deformable: None,
        }
    }

    /// Test-only: the smallest detector that exercises every code path quickly
    /// (tiny CNN, d=32, 4 heads, 1+2 layers, FFN 64, 8 two-stage queries, 64² input).
    /// Not meant to learn anything.
    pub fn tiny() -> Self {
        Self {
            backbone: BackboneConfig {
                kind: BackboneKind::Small {
                    channels: vec![8, 8, 16, 16],
                },
                stride16: false,
                frozen_bn: false,
                input_channels: 3,
                small_stride: None,
            },
            hidden_dim: 32,
            nheads: 4,
            enc_layers: 1,
            dec_layers: 2,
            dim_feedforward: 64,
            dropout: 0.0,
            num_queries: 8,
            num_classes: 98,
            pre_norm: false,
            image_size: 64,
            query_selection: QuerySelection::TwoStage,
            denoising: None,
            query_nms_iou: None,
            deformable: None,
        }
    }

    /// Test-only: [`DetrConfig::tiny`] as a Deformable detector: its CNN downsampled to
    /// stride 32 and read at 8, 16, 32 plus one extra level (8², 4², 2² and 1² tokens at
    /// 64²), 2 sampling points, learned queries, softmax classes.
    pub fn tiny_deformable() -> Self {
        let mut cfg = Self::tiny();
        cfg.backbone.small_stride = Some(32);
        cfg.query_selection = QuerySelection::Learned;
        cfg.deformable = Some(DeformableConfig {
            num_feature_levels: 4,
            enc_n_points: 2,
            dec_n_points: 2,
            sigmoid_classes: false,
        });
        cfg
    }

    /// Feature-map side `image_size / stride`.
    pub fn feature_size(&self) -> usize {
        self.image_size / backbone_stride(&self.backbone)
    }

    /// Side of every feature level the transformer reads, first (finest) to last: DETR's one
    /// map of [`feature_size`](Self::feature_size); Deformable DETR's backbone levels
    /// (`image_size / stride`) then its extra stride-2 levels (`⌈side / 2⌉` each). Empty
    /// when the backbone has fewer stages than the levels need ([`DetrConfig::validate`]
    /// says so).
    pub fn level_sides(&self) -> Vec<usize> {
        let Some(def) = &self.deformable else {
            return vec![self.feature_size()];
        };
        let strides = backbone_stage_strides(&self.backbone);
        let from_backbone = def.backbone_levels().min(def.num_feature_levels);
        if strides.len() < from_backbone {
            return Vec::new();
        }
        let mut sides: Vec<usize> = strides[strides.len() - from_backbone..]
            .iter()
            .map(|&s| self.image_size / s)
            .collect();
        while sides.len() < def.num_feature_levels {
            let last = *sides.last().unwrap_or(&1);
            sides.push(last.div_ceil(2));
        }
        sides
    }

    /// Encoder tokens per image: the cells of every feature level.
    pub fn tokens(&self) -> usize {
        self.level_sides().iter().map(|s| s * s).sum()
    }

    /// Checks every rule; the first broken one is returned.
    ///
    /// Sizes also have upper bounds, far above every preset, so that an absurd number in a
    /// model card is an error naming its field instead of an allocation that fails
    /// ([`crate::limits`]): `image_size` ≤ 4096, `hidden_dim` ≤ 4096, `dim_feedforward` ≤
    /// 16384, `enc_layers` and `dec_layers` ≤ 64, `num_queries` ≤ 1000, `num_classes` ≤
    /// 100000, at most 16 stages of at most 4096 channels in the small CNN, at most 16384
    /// encoder tokens (a 128×128 token grid), at most 2³⁰ transformer weights (4 GiB in f32)
    /// and at most 100 denoising groups.
    pub fn validate(&self) -> Result<()> {
        use crate::limits::{
            MAX_CLASSES, MAX_DENOISING_GROUPS, MAX_FEEDFORWARD, MAX_IMAGE_SIZE, MAX_LAYERS,
            MAX_LAYER_WEIGHTS as MAX_WEIGHTS, MAX_QUERIES, MAX_STAGES, MAX_TOKENS, MAX_WIDTH,
        };
        let at_most = |field: &str, value: usize, max: usize| {
            if value > max {
                Err(bad(field, format!("must be at most {max}, got {value}")))
            } else {
                Ok(())
            }
        };
        self.backbone.validate()?;
        if let BackboneKind::Small { channels } = &self.backbone.kind {
            if channels.len() > MAX_STAGES {
                return Err(bad(
                    "detr.backbone.kind.Small.channels",
                    format!("at most {MAX_STAGES} stages, got {}", channels.len()),
                ));
            }
            for (i, &c) in channels.iter().enumerate() {
                at_most(
                    &format!("detr.backbone.kind.Small.channels[{i}]"),
                    c,
                    MAX_WIDTH,
                )?;
            }
        }
        if self.hidden_dim == 0 || !self.hidden_dim.is_multiple_of(2) {
            return Err(bad("detr.hidden_dim", format!("must be a positive even number (sine encoding uses hidden_dim / 2 per axis), got {}", self.hidden_dim)));
        }
        at_most("detr.hidden_dim", self.hidden_dim, MAX_WIDTH)?;
        if self.nheads == 0 || !self.hidden_dim.is_multiple_of(self.nheads) {
            return Err(bad(
                "detr.nheads",
                format!(
                    "must be positive and divide hidden_dim {}, got {}",
                    self.hidden_dim, self.nheads
                ),
            ));
        }
        at_most("detr.enc_layers", self.enc_layers, MAX_LAYERS)?;
        if self.dec_layers == 0 {
            return Err(bad("detr.dec_layers", "must be at least 1"));
        }
        at_most("detr.dec_layers", self.dec_layers, MAX_LAYERS)?;
        if self.dim_feedforward == 0 {
            return Err(bad("detr.dim_feedforward", "must be positive"));
        }
        at_most(
            "detr.dim_feedforward",
            self.dim_feedforward,
            MAX_FEEDFORWARD,
        )?;
        // Encoder layers: self-attention (4 d²) and the feed-forward block (2 d·ffn);
        // decoder layers add cross-attention (4 d²).
        let (d, ffn) = (self.hidden_dim as u64, self.dim_feedforward as u64);
        let weights = self.enc_layers as u64 * (4 * d * d + 2 * d * ffn)
            + self.dec_layers as u64 * (8 * d * d + 2 * d * ffn);
        if weights > MAX_WEIGHTS {
            return Err(bad(
                "detr",
                format!(
                    "hidden_dim {d}, dim_feedforward {ffn} and {} + {} layers make {weights} transformer weights, more than {MAX_WEIGHTS}",
                    self.enc_layers, self.dec_layers
                ),
            ));
        }
        if !(0.0..1.0).contains(&self.dropout) {
            return Err(bad(
                "detr.dropout",
                format!("must be in [0, 1), got {}", self.dropout),
            ));
        }
        if self.num_queries == 0 {
            return Err(bad("detr.num_queries", "must be at least 1"));
        }
        at_most("detr.num_queries", self.num_queries, MAX_QUERIES)?;
        if self.num_classes == 0 {
            return Err(bad("detr.num_classes", "must be at least 1"));
        }
        at_most("detr.num_classes", self.num_classes, MAX_CLASSES)?;
        let stride = backbone_stride(&self.backbone);
        if self.image_size == 0 || !self.image_size.is_multiple_of(stride) {
            return Err(bad(
                "detr.image_size",
                format!(
                    "must be a positive multiple of the backbone stride {stride}, got {}",
                    self.image_size
                ),
            ));
        }
        at_most("detr.image_size", self.image_size, MAX_IMAGE_SIZE)?;
        if let Some(def) = &self.deformable {
            self.validate_deformable(def)?;
        }
        let tokens = self.tokens();
        if self.deformable.is_some() && tokens > MAX_TOKENS {
            return Err(bad(
                "detr.image_size",
                format!(
                    "{} gives feature levels of sides {:?}, {tokens} encoder tokens, more than {MAX_TOKENS}",
                    self.image_size,
                    self.level_sides()
                ),
            ));
        }
        if tokens > MAX_TOKENS {
            return Err(bad(
                "detr.image_size",
                format!(
                    "{} gives a {side}×{side} token grid, {tokens} encoder tokens, more than {MAX_TOKENS} (128×128)",
                    self.image_size,
                    side = self.feature_size()
                ),
            ));
        }
        if let Some(dn) = &self.denoising {
            if !self.query_selection.is_two_stage() {
                return Err(bad(
                    "detr.denoising",
                    "denoising queries need two-stage query selection (their boxes are refined like the proposals)",
                ));
            }
            if dn.groups == 0 {
                return Err(bad("detr.denoising.groups", "must be at least 1"));
            }
            at_most("detr.denoising.groups", dn.groups, MAX_DENOISING_GROUPS)?;
            if !(0.0..=1.0).contains(&dn.label_noise) {
                return Err(bad(
                    "detr.denoising.label_noise",
                    format!("must be a probability in [0, 1], got {}", dn.label_noise),
                ));
            }
            if !(0.0..=1.0).contains(&dn.box_noise) {
                return Err(bad(
                    "detr.denoising.box_noise",
                    format!("must be in [0, 1], got {}", dn.box_noise),
                ));
            }
        }
        if let Some(iou) = self.query_nms_iou {
            if !self.query_selection.is_two_stage() {
                return Err(bad(
                    "detr.query_nms_iou",
                    "needs two-stage query selection (it filters the encoder's proposals)",
                ));
            }
            if !(iou > 0.0 && iou <= 1.0) {
                return Err(bad(
                    "detr.query_nms_iou",
                    format!("must be in (0, 1], got {iou}"),
                ));
            }
        }
        if self.query_selection.is_two_stage() && self.num_queries > tokens {
            return Err(bad(
                "detr.num_queries",
                format!(
                    "two-stage selection picks queries among the {tokens} encoder tokens, got {}",
                    self.num_queries
                ),
            ));
        }
        Ok(())
    }
}

impl DetrConfig {
    /// The rules of a Deformable detector ([`DetrConfig::validate`] runs them).
    fn validate_deformable(&self, def: &DeformableConfig) -> Result<()> {
        use crate::limits::{MAX_FEATURE_LEVELS, MAX_SAMPLING_POINTS};
        if self.query_selection != QuerySelection::Learned {
            return Err(bad(
                "detr.query_selection",
                "a Deformable detector uses learned queries (the reference runs without two-stage)",
            ));
        }
        if self.denoising.is_some() {
            return Err(bad(
                "detr.denoising",
                "denoising queries need two-stage query selection, which a Deformable detector does not use",
            ));
        }
        if self.pre_norm {
            return Err(bad(
                "detr.pre_norm",
                "the Deformable transformer is post-norm only",
            ));
        }
        if !self.hidden_dim.is_multiple_of(32) {
            return Err(bad(
                "detr.hidden_dim",
                format!(
                    "a Deformable detector's input projections end in GroupNorm(32, hidden_dim): must be a multiple of 32, got {}",
                    self.hidden_dim
                ),
            ));
        }
        let levels = def.num_feature_levels;
        if levels == 0 || levels == 2 || levels > MAX_FEATURE_LEVELS {
            return Err(bad(
                "detr.deformable.num_feature_levels",
                format!("must be 1 or 3 to {MAX_FEATURE_LEVELS} (the backbone gives the last stage, or the last three), got {levels}"),
            ));
        }
        let stages = backbone_stage_strides(&self.backbone).len();
        if stages < def.backbone_levels() {
            return Err(bad(
                "detr.backbone",
                format!(
                    "{levels} feature levels read the last {} backbone stages; it has {stages}",
                    def.backbone_levels()
                ),
            ));
        }
        for (field, points) in [
            ("detr.deformable.enc_n_points", def.enc_n_points),
            ("detr.deformable.dec_n_points", def.dec_n_points),
        ] {
            if points == 0 || points > MAX_SAMPLING_POINTS {
                return Err(bad(
                    field,
                    format!("must be 1 to {MAX_SAMPLING_POINTS}, got {points}"),
                ));
            }
        }
        Ok(())
    }
}

impl D3gConfig {
    /// The paper's model: [`DetrConfig::detr_r50`] plus the graph head of D3G's
    /// `configs/detr_graphdense.yaml` (F=256, S=2 heads, L=2 layers, concat edges, layer norm,
    /// no dropout).
    pub fn detr_r50() -> Self {
        let detr = DetrConfig::detr_r50();
        let graph = Self::graph_for(&detr, 256, 2, 2);
        Self {
            detr,
            graph,
            relation_head: RelationHead::Dense,
        }
    }

    /// D3G-Deformable, the paper's best model: [`DetrConfig::deformable_r50`] plus the same
    /// graph head as [`D3gConfig::detr_r50`] (`configs/def_detr_graphdense.yaml`).
    pub fn deformable_r50() -> Self {
        let detr = DetrConfig::deformable_r50();
        let graph = Self::graph_for(&detr, 256, 2, 2);
        Self {
            detr,
            graph,
            relation_head: RelationHead::Dense,
        }
    }

    /// The small CPU D3G-Deformable: [`DetrConfig::cpu_small_deformable`] plus
    /// [`D3gConfig::cpu_small`]'s graph head (box pair features).
    pub fn cpu_small_deformable() -> Self {
        Self {
            detr: DetrConfig::cpu_small_deformable(),
            ..Self::cpu_small()
        }
    }

    /// [`D3gConfig::cpu_small_deformable`] with RGB-D input and depth in the pair features:
    /// [`D3gConfig::cpu_small_rgbd`] on the Deformable detector.
    pub fn cpu_small_deformable_rgbd() -> Self {
        Self {
            detr: DetrConfig::cpu_small_deformable(),
            ..Self::cpu_small_rgbd()
        }
        .with_input_channels(4)
    }

    /// The default CPU training model: [`DetrConfig::cpu_small`] plus a graph head with
    /// F=128, S=2, L=2, concat edges and the box pair features
    /// ([`PairFeatures::Boxes`]; the paper's head has none).
    pub fn cpu_small() -> Self {
        let detr = DetrConfig::cpu_small();
        let mut graph = Self::graph_for(&detr, 128, 2, 2);
        graph.pair_features = PairFeatures::Boxes;
        Self {
            detr,
            graph,
            relation_head: RelationHead::Dense,
        }
    }

    /// [`D3gConfig::cpu_small`] with depth as the fourth input plane and depth in the pair
    /// features too ([`PairFeatures::BoxesDepth`]).
    pub fn cpu_small_rgbd() -> Self {
        let mut cfg = Self::cpu_small().with_input_channels(4);
        cfg.graph.pair_features = PairFeatures::BoxesDepth;
        cfg
    }

    /// [`D3gConfig::detr_r50`] with an RGB-D stem (depth as the fourth input plane); every
    /// other layer, and every parameter name, is the paper's.
    pub fn detr_r50_rgbd() -> Self {
        Self::detr_r50().with_input_channels(4)
    }

    /// The EGTR baseline as the D3G paper's Table III compares it: D3G-Deformable's detector
    /// ([`DetrConfig::deformable_r50`]) with EGTR's relation head ([`crate::egtr`]) in place
    /// of the graph transformer.
    ///
    /// *Unverified* query count: 100, D3G-Deformable's, where EGTR's own default is 200. EGTR
    /// starts from a Deformable DETR pretrained for detection on the target data, and the
    /// D3GD one is D3G's (`defdetr_pretrain`), whose query embedding has 100 rows; D3GD
    /// scenes hold far fewer objects than 100.
    pub fn egtr_r50() -> Self {
        Self {
            relation_head: RelationHead::Egtr(EgtrConfig::default()),
            ..Self::deformable_r50()
        }
    }

    /// The small CPU EGTR: [`D3gConfig::cpu_small_deformable`]'s detector (softmax classes
    /// included, so that it differs from the CPU D3G-Deformable in the relation head only)
    /// with EGTR's relation head.
    pub fn cpu_small_egtr() -> Self {
        Self {
            relation_head: RelationHead::Egtr(EgtrConfig::default()),
            ..Self::cpu_small_deformable()
        }
    }

    /// Test-only: [`D3gConfig::tiny_deformable`] with EGTR's relation head.
    pub fn tiny_egtr() -> Self {
        Self {
            relation_head: RelationHead::Egtr(EgtrConfig::default()),
            ..Self::tiny_deformable()
        }
    }

    /// The state-dict prefixes of the relation head's parameters (each ending in `.`):
    /// `graph_embed.` for D3G's head, EGTR's names ([`crate::egtr::PARAMETER_PREFIXES`])
    /// otherwise. The training schedule gives these their own learning rate.
    pub fn relation_head_prefixes(&self) -> Vec<&'static str> {
        match self.relation_head {
            RelationHead::Dense => vec!["graph_embed."],
            RelationHead::Egtr(_) => crate::egtr::PARAMETER_PREFIXES.to_vec(),
        }
    }

    /// The same model with `input_channels` input planes (3: RGB, 4: RGB-D).
    pub fn with_input_channels(mut self, input_channels: usize) -> Self {
        self.detr.backbone.input_channels = input_channels;
        self
    }

    /// Planes of the model input: 3 (RGB) or 4 (RGB-D).
    pub fn input_channels(&self) -> usize {
        self.detr.backbone.input_channels
    }

    /// Full key of the stem convolution's weight, the one parameter whose shape depends on
    /// [`input_channels`](Self::input_channels).
    pub fn stem_weight_key(&self) -> String {
        format!("backbone.0.body.{}", self.detr.backbone.stem_weight_key())
    }

    /// Test-only: [`DetrConfig::tiny`] plus a graph head with F=16, S=2, L=1.
    pub fn tiny() -> Self {
        let detr = DetrConfig::tiny();
        let graph = Self::graph_for(&detr, 16, 2, 1);
        Self {
            detr,
            graph,
            relation_head: RelationHead::Dense,
        }
    }

    /// Test-only: [`DetrConfig::tiny_deformable`] plus [`D3gConfig::tiny`]'s graph head.
    pub fn tiny_deformable() -> Self {
        let detr = DetrConfig::tiny_deformable();
        let graph = Self::graph_for(&detr, 16, 2, 1);
        Self {
            detr,
            graph,
            relation_head: RelationHead::Dense,
        }
    }

    fn graph_for(
        detr: &DetrConfig,
        hidden_dim: usize,
        num_heads: usize,
        num_layers: usize,
    ) -> GraphHeadConfig {
        GraphHeadConfig {
            in_dim: detr.hidden_dim,
            hidden_dim,
            num_heads,
            num_layers,
            edge_init: EdgeInit::Concat,
            layer_norm: true,
            dropout: 0.0,
            pair_features: PairFeatures::None,
        }
    }

    /// Checks the detector, the relation head and that they fit together.
    ///
    /// Beyond [`DetrConfig::validate`]'s bounds D3G's graph head has its own, far above every
    /// preset: `graph.hidden_dim` ≤ 4096, `graph.num_layers` ≤ 64, at most 2³⁰ weights in
    /// its layers and at most 2³⁰ edge features (`num_queries² · graph.hidden_dim`) per
    /// image. EGTR's head needs a Deformable detector and at most 2³⁰ pair features
    /// (`num_queries² · 2 · hidden_dim`) per image; `graph` is not checked then. Last, the whole model's [`parameter_count`](Self::parameter_count) must be at
    /// most [`MAX_PARAMETERS`](crate::limits::MAX_PARAMETERS) (2²⁸).
    pub fn validate(&self) -> Result<()> {
        use crate::limits::MAX_PARAMETERS;
        self.detr.validate()?;
        if let RelationHead::Egtr(_) = self.relation_head {
            self.validate_egtr()?;
        } else {
            self.validate_dense()?;
        }
        let count = self.parameter_counts();
        if count.total() > MAX_PARAMETERS {
            return Err(bad(
                "parameters",
                format!(
                    "the model would have {} parameters (backbone {}, transformer {}, heads {}, \
                     relation head {}), more than the limit of {MAX_PARAMETERS} (MAX_PARAMETERS)",
                    count.total(),
                    count.backbone,
                    count.transformer,
                    count.heads,
                    count.graph
                ),
            ));
        }
        Ok(())
    }

    /// The rules of an EGTR relation head: a Deformable detector, and at most
    /// [`MAX_EDGE_FEATURES`](crate::limits::MAX_EDGE_FEATURES) first-layer pair features
    /// (`num_queries² · 2 · hidden_dim`) per image.
    fn validate_egtr(&self) -> Result<()> {
        use crate::limits::MAX_EDGE_FEATURES;
        if self.detr.deformable.is_none() {
            return Err(bad(
                "relation_head",
                "the EGTR head reads the self-attention of a Deformable decoder: set detr.deformable",
            ));
        }
        let (q, d) = (self.detr.num_queries as u64, self.detr.hidden_dim as u64);
        if q * q * 2 * d > MAX_EDGE_FEATURES {
            return Err(bad(
                "relation_head",
                format!(
                    "{} features on each of the {q}×{q} query pairs make {} pair features per image, more than {MAX_EDGE_FEATURES}",
                    2 * d,
                    q * q * 2 * d
                ),
            ));
        }
        Ok(())
    }

    /// The rules of D3G's dense graph head ([`D3gConfig::validate`]).
    fn validate_dense(&self) -> Result<()> {
        use crate::limits::{
            MAX_EDGE_FEATURES, MAX_LAYERS, MAX_LAYER_WEIGHTS as MAX_WEIGHTS, MAX_WIDTH,
        };
        self.graph.validate()?;
        if self.graph.hidden_dim > MAX_WIDTH {
            return Err(bad(
                "graph.hidden_dim",
                format!("must be at most {MAX_WIDTH}, got {}", self.graph.hidden_dim),
            ));
        }
        if self.graph.num_layers > MAX_LAYERS {
            return Err(bad(
                "graph.num_layers",
                format!(
                    "must be at most {MAX_LAYERS}, got {}",
                    self.graph.num_layers
                ),
            ));
        }
        // A graph layer: Q, K, V, proj_e, O_h, O_e (F² each) and two feed-forward blocks
        // (4 F² each).
        let f = self.graph.hidden_dim as u64;
        let weights = self.graph.num_layers as u64 * 14 * f * f;
        if weights > MAX_WEIGHTS {
            return Err(bad(
                "graph",
                format!(
                    "hidden_dim {f} and {} layers make {weights} graph-layer weights, more than {MAX_WEIGHTS}",
                    self.graph.num_layers
                ),
            ));
        }
        let q = self.detr.num_queries as u64;
        if q * q * f > MAX_EDGE_FEATURES {
            return Err(bad(
                "graph.hidden_dim",
                format!(
                    "{f} features on each of the {q}×{q} query pairs make {} edge features per image, more than {MAX_EDGE_FEATURES}",
                    q * q * f
                ),
            ));
        }
        if self.graph.in_dim != self.detr.hidden_dim {
            return Err(bad(
                "graph.in_dim",
                format!(
                    "must equal detr.hidden_dim {} (the head reads decoder outputs), got {}",
                    self.detr.hidden_dim, self.graph.in_dim
                ),
            ));
        }
        if self.graph.pair_features.uses_depth() && self.input_channels() < 4 {
            return Err(bad(
                "graph.pair_features",
                format!(
                    "boxes_depth reads the depth plane, but the model has {} input channels (RGB-D has 4)",
                    self.input_channels()
                ),
            ));
        }
        Ok(())
    }

    /// The number of values in the model's variables (parameters and batch-norm
    /// statistics, exactly what [`crate::d3g::D3g::new`] creates and a checkpoint holds),
    /// computed from the configuration alone: nothing is built. Saturates at `u64::MAX`.
    pub fn parameter_count(&self) -> u64 {
        self.parameter_counts().total()
    }

    /// [`parameter_count`](Self::parameter_count) by part.
    pub fn parameter_counts(&self) -> ParameterCounts {
        params::counts(self)
    }
}

/// The parameters of a model by part ([`D3gConfig::parameter_counts`]); every count
/// saturates at `u64::MAX`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ParameterCounts {
    /// The convolutional backbone (`backbone.*`), batch-norm statistics included.
    pub backbone: u64,
    /// The encoder and decoder (`transformer.encoder.*`, `transformer.decoder.layers.*`,
    /// `transformer.decoder.norm.*`).
    pub transformer: u64,
    /// Everything else of the detector: input projection, queries (or the two-stage
    /// proposal heads), class and box heads, the denoising label embedding.
    pub heads: u64,
    /// The relation head: D3G's graph head (`graph_embed.*`) or EGTR's
    /// ([`crate::egtr::PARAMETER_PREFIXES`]).
    pub graph: u64,
}

impl ParameterCounts {
    /// All parts together.
    pub fn total(&self) -> u64 {
        self.backbone
            .saturating_add(self.transformer)
            .saturating_add(self.heads)
            .saturating_add(self.graph)
    }
}

/// Parameter counts of each building block, mirroring the constructors (in saturating
/// arithmetic, so that any configuration that deserializes can be counted).
mod params {
    use super::{D3gConfig, ParameterCounts, QuerySelection};
    use crate::backbone::BackboneKind;
    use crate::graph_head::EdgeInit;

    fn mul(a: u64, b: u64) -> u64 {
        a.saturating_mul(b)
    }

    fn sum<const N: usize>(parts: [u64; N]) -> u64 {
        parts.into_iter().fold(0, u64::saturating_add)
    }

    fn n(v: usize) -> u64 {
        v as u64
    }

    /// `nn.Linear(i, o)`.
    fn linear(i: u64, o: u64, bias: bool) -> u64 {
        sum([mul(i, o), if bias { o } else { 0 }])
    }

    /// DETR's `MLP(input, hidden, output, layers)`.
    fn mlp(input: u64, hidden: u64, output: u64, layers: u64) -> u64 {
        (0..layers)
            .map(|i| {
                let a = if i == 0 { input } else { hidden };
                let b = if i + 1 == layers { output } else { hidden };
                linear(a, b, true)
            })
            .fold(0, u64::saturating_add)
    }

    /// A bias-free `k × k` convolution.
    fn conv(c_in: u64, c_out: u64, k: u64) -> u64 {
        mul(mul(c_in, c_out), k * k)
    }

    /// Batch norm: weight, bias and the two running statistics.
    fn norm2d(c: u64) -> u64 {
        mul(4, c)
    }

    fn downsample(c_in: u64, c_out: u64, stride: u64) -> u64 {
        if stride != 1 || c_in != c_out {
            sum([conv(c_in, c_out, 1), norm2d(c_out)])
        } else {
            0
        }
    }

    fn basic(c_in: u64, c_out: u64, stride: u64) -> u64 {
        sum([
            conv(c_in, c_out, 3),
            norm2d(c_out),
            conv(c_out, c_out, 3),
            norm2d(c_out),
            downsample(c_in, c_out, stride),
        ])
    }

    fn bottleneck(c_in: u64, width: u64, stride: u64) -> u64 {
        let c_out = mul(width, 4);
        sum([
            conv(c_in, width, 1),
            norm2d(width),
            conv(width, width, 3),
            norm2d(width),
            conv(width, c_out, 1),
            norm2d(c_out),
            downsample(c_in, c_out, stride),
        ])
    }

    /// The backbone's parameters and output channels.
    fn backbone(cfg: &crate::backbone::BackboneConfig) -> (u64, u64) {
        let input = n(cfg.input_channels);
        let resnet = |depths: [u64; 4], bottlenecks: bool| {
            let mut total = sum([conv(input, 64, 7), norm2d(64)]);
            let stages = if cfg.stride16 { 3 } else { 4 };
            let expansion = if bottlenecks { 4 } else { 1 };
            let mut c_in = 64;
            for (i, &depth) in depths.iter().take(stages).enumerate() {
                let width = 64u64 << i;
                for j in 0..depth {
                    let stride = if i > 0 && j == 0 { 2 } else { 1 };
                    let block = match bottlenecks {
                        true => bottleneck(c_in, width, stride),
                        false => basic(c_in, width, stride),
                    };
                    total = total.saturating_add(block);
                    c_in = width * expansion;
                }
            }
            (total, c_in)
        };
        match &cfg.kind {
            BackboneKind::ResNet18 => resnet([2, 2, 2, 2], false),
            BackboneKind::ResNet34 => resnet([3, 4, 6, 3], false),
            BackboneKind::ResNet50 => resnet([3, 4, 6, 3], true),
            BackboneKind::Small { channels } => {
                let Some(&first) = channels.first() else {
                    return (0, 0);
                };
                let target = n(cfg.small_target_stride());
                let mut total = sum([conv(input, n(first), 3), norm2d(n(first))]);
                let (mut stride, mut c_in) = (2, n(first));
                for &c in channels {
                    let s = if stride < target { 2 } else { 1 };
                    stride *= s;
                    let c = n(c);
                    total = sum([total, basic(c_in, c, s), basic(c, c, 1)]);
                    c_in = c;
                }
                (total, c_in)
            }
        }
    }

    /// `nn.MultiheadAttention(d)`: packed in-projection and the out-projection.
    fn attention(d: u64) -> u64 {
        sum([linear(d, mul(3, d), true), linear(d, d, true)])
    }

    /// Output channels of every backbone stage, first to last.
    fn stage_channels(cfg: &crate::backbone::BackboneConfig) -> Vec<u64> {
        let stages = if cfg.stride16 { 3 } else { 4 };
        match &cfg.kind {
            BackboneKind::ResNet18 | BackboneKind::ResNet34 => {
                [64, 128, 256, 512].into_iter().take(stages).collect()
            }
            BackboneKind::ResNet50 => [256, 512, 1024, 2048].into_iter().take(stages).collect(),
            BackboneKind::Small { channels } => channels.iter().map(|&c| n(c)).collect(),
        }
    }

    /// `MSDeformAttn(d, levels, heads, points)`: offsets, attention weights, value and
    /// output projections.
    fn msda(d: u64, levels: u64, heads: u64, points: u64) -> u64 {
        let samples = mul(mul(heads, levels), points);
        sum([
            linear(d, mul(2, samples), true),
            linear(d, samples, true),
            mul(2, linear(d, d, true)),
        ])
    }

    /// The transformer and heads of a Deformable detector (`transformer`, `heads`).
    fn deformable(cfg: &super::DetrConfig, def: &super::DeformableConfig) -> (u64, u64) {
        let (d, ffn) = (n(cfg.hidden_dim), n(cfg.dim_feedforward));
        let (levels, heads) = (n(def.num_feature_levels), n(cfg.nheads));
        let feed_forward = sum([linear(d, ffn, true), linear(ffn, d, true)]);
        let layer_norm = mul(2, d);
        let encoder_layer = sum([
            msda(d, levels, heads, n(def.enc_n_points)),
            feed_forward,
            mul(2, layer_norm),
        ]);
        let decoder_layer = sum([
            attention(d),
            msda(d, levels, heads, n(def.dec_n_points)),
            feed_forward,
            mul(3, layer_norm),
        ]);
        let transformer = sum([
            mul(n(cfg.enc_layers), encoder_layer),
            mul(n(cfg.dec_layers), decoder_layer),
            mul(levels, d),
            linear(d, 2, true),
        ]);
        let stages = stage_channels(&cfg.backbone);
        let read = def.backbone_levels().min(stages.len());
        let mut input_proj = 0;
        for &c in &stages[stages.len() - read..] {
            input_proj = sum([input_proj, conv(c, d, 1), d, mul(2, d)]);
        }
        let mut c_in = stages.last().copied().unwrap_or(0);
        for _ in read..def.num_feature_levels {
            input_proj = sum([input_proj, conv(c_in, d, 3), d, mul(2, d)]);
            c_in = d;
        }
        let classes = n(cfg.num_classes) + u64::from(!def.sigmoid_classes);
        let heads = sum([
            input_proj,
            mul(n(cfg.num_queries), mul(2, d)),
            linear(d, classes, true),
            mlp(d, d, 4, 3),
        ]);
        (transformer, heads)
    }

    pub(super) fn counts(cfg: &D3gConfig) -> ParameterCounts {
        let detr = &cfg.detr;
        let (d, ffn) = (n(detr.hidden_dim), n(detr.dim_feedforward));
        let (q, classes) = (n(detr.num_queries), n(detr.num_classes));
        let (backbone, c) = backbone(&detr.backbone);
        let feed_forward = sum([linear(d, ffn, true), linear(ffn, d, true)]);
        let layer_norm = mul(2, d);
        let encoder_layer = sum([attention(d), feed_forward, mul(2, layer_norm)]);
        let decoder_layer = sum([mul(2, attention(d)), feed_forward, mul(3, layer_norm)]);
        let transformer = sum([
            mul(n(detr.enc_layers), encoder_layer),
            if detr.pre_norm { layer_norm } else { 0 },
            mul(n(detr.dec_layers), decoder_layer),
            layer_norm,
        ]);
        let two_stage = |learned_content: bool| {
            sum([
                if learned_content { mul(q, d) } else { 0 },
                linear(d, d, true),
                layer_norm,
                linear(d, classes + 1, true),
                mlp(d, d, 4, 3),
                mlp(mul(2, d), d, d, 2),
            ])
        };
        let queries = match detr.query_selection {
            QuerySelection::Learned => mul(q, d),
            QuerySelection::TwoStage => two_stage(true),
            QuerySelection::TwoStageMemory => two_stage(false),
        };
        let (transformer, heads) = match &detr.deformable {
            Some(def) => deformable(detr, def),
            None => (transformer, sum([linear(c, d, true), queries])),
        };
        let heads = sum([
            heads,
            if detr.denoising.is_some() {
                mul(classes, d)
            } else {
                0
            },
            if detr.deformable.is_some() {
                0
            } else {
                sum([linear(d, classes + 1, true), mlp(d, d, 4, 3)])
            },
        ]);
        let graph = match cfg.relation_head {
            crate::config::RelationHead::Dense => dense_graph(cfg),
            crate::config::RelationHead::Egtr(_) => egtr(d, n(detr.dec_layers)),
        };
        ParameterCounts {
            backbone,
            transformer,
            heads,
            graph,
        }
    }

    /// EGTR's head: `proj_q`, `proj_k` per layer, the two final projections, the gate and
    /// two MLPs `2d → d → d → 1`.
    fn egtr(d: u64, layers: u64) -> u64 {
        sum([
            mul(mul(2, layers), linear(d, d, true)),
            mul(2, linear(d, d, true)),
            linear(mul(2, d), 1, true),
            mul(2, mlp(mul(2, d), d, 1, 3)),
        ])
    }

    /// D3G's dense graph head (`graph_embed.*`).
    fn dense_graph(cfg: &D3gConfig) -> u64 {
        let g = &cfg.graph;
        let (f0, f) = (n(g.in_dim), n(g.hidden_dim));
        let fe = match g.edge_init {
            EdgeInit::Concat => f / 2,
            _ => f,
        };
        let norm = if g.layer_norm { mul(2, f) } else { 0 };
        let graph_layer = sum([
            mul(4, linear(f, f, false)),
            mul(2, linear(f, f, true)),
            mul(4, norm),
            mul(
                2,
                sum([linear(f, mul(2, f), true), linear(mul(2, f), f, true)]),
            ),
        ]);
        let pair = match n(g.pair_features.dim()) {
            0 => 0,
            p => sum([linear(p, f, true), linear(f, f, true)]),
        };
        sum([
            mul(2, linear(f0, fe, true)),
            linear(f0, f, true),
            mul(n(g.num_layers), graph_layer),
            linear(f, f / 2, true),
            linear(f / 2, f / 2, true),
            linear(f / 2, 1, true),
            pair,
        ])
    }
}
