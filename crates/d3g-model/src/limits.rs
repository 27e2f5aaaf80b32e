//! The largest models `d3g-model` builds. A model card is a file a user hands over, and
//! every size in it is checked against these in [`D3gConfig::validate`] before a parameter
//! is allocated: an absurd card is an error naming the field (or the total) and the limit,
//! not an allocation that aborts the process.
//!
//! Each bound sits far above every preset (the paper's DETR-R50 model has 43.7 M
//! parameters); the values and reasons are repeated in docs/ARCHITECTURE.md ("Limits").
//!
//! [`D3gConfig::validate`]: crate::config::D3gConfig::validate

/// Largest square input side (`detr.image_size`), pixels.
pub const MAX_IMAGE_SIZE: usize = 4096;

/// Largest width of the transformer (`detr.hidden_dim`), of a small-CNN stage
/// (`detr.backbone.kind.Small.channels[i]`) and of the graph head (`graph.hidden_dim`).
pub const MAX_WIDTH: usize = 4096;

/// Largest hidden size of the transformer's feed-forward blocks (`detr.dim_feedforward`).
pub const MAX_FEEDFORWARD: usize = 16384;

/// Most layers of the encoder, of the decoder (`detr.enc_layers`, `detr.dec_layers`) and
/// of the graph head (`graph.num_layers`).
pub const MAX_LAYERS: usize = 64;

/// Most object queries (`detr.num_queries`).
pub const MAX_QUERIES: usize = 1000;

/// Most classes (`detr.num_classes`).
pub const MAX_CLASSES: usize = 100_000;

/// Most stages of the small CNN.
pub const MAX_STAGES: usize = 16;

/// Most encoder tokens, a 128 × 128 token grid: attention holds `tokens²` scores per head.
pub const MAX_TOKENS: usize = 128 * 128;

/// Most weights in the transformer's layers, and in the graph head's layers: 2³⁰ (4 GiB
/// in f32).
pub const MAX_LAYER_WEIGHTS: u64 = 1 << 30;

/// Most edge features per image, `num_queries² · graph.hidden_dim`: 2³⁰ (4 GiB in f32),
/// held for every decoder layer in training.
pub const MAX_EDGE_FEATURES: u64 = 1 << 30;

/// Most denoising groups (`detr.denoising.groups`).
pub const MAX_DENOISING_GROUPS: usize = 100;

/// Most parameters of a whole model ([`D3gConfig::parameter_count`]): 2²⁸ = 268,435,456,
/// 1 GiB in f32 and 4 GiB with the gradients and AdamW's two moments of training; six
/// times the paper's model. The per-field bounds alone allow far more (four 4096-channel
/// stages of the small CNN are 2.5 G parameters, 9.9 GB in f32), so the total is bounded
/// too, from the configuration alone, before anything is built.
///
/// [`D3gConfig::parameter_count`]: crate::config::D3gConfig::parameter_count
pub const MAX_PARAMETERS: u64 = 1 << 28;

/// Most feature levels of a Deformable detector (`detr.deformable.num_feature_levels`; the
/// reference uses 4).
pub const MAX_FEATURE_LEVELS: usize = 8;

/// Most sampling points per head and level of deformable attention
/// (`detr.deformable.enc_n_points`, `dec_n_points`; the reference uses 4).
pub const MAX_SAMPLING_POINTS: usize = 32;
