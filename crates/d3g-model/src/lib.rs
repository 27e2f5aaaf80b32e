//! The D3G network in candle.
//!
//! Module map (mirrors facebookresearch/detr, one concept per file):
//! - [`ops`]: differentiable softmax / layer norm (candle 0.11's fused kernels drop gradients)
//!   and dropout; [`dtype`]: half-precision helpers (reductions in f32).
//! - [`fused`]: the fused CPU linear and layer-norm kernels; [`mlp`] and [`layer_norm`]: the
//!   `nn.Linear`, MLP and `nn.LayerNorm` layers over them.
//! - [`error`]: the crate's error type.
//! - [`conv`], [`batch_norm`], [`pool`], [`backbone`]: the convolutional backbone (fast CPU
//!   convolution, batch norm and max pool).
//! - [`position_encoding`], [`attention`], [`transformer`], [`detr`]: the detector;
//!   [`query_selection`]: two-stage queries with box refinement (CPU preset only);
//!   [`denoising`]: DN-DETR's noised ground-truth queries for training.
//! - [`deformable`]: Deformable DETR, the detector of D3G-Deformable: multi-scale
//!   deformable attention (a sampling core and the `MSDeformAttn` layer), its encoder and
//!   decoder, and the whole detector.
//! - [`graph_head`]: the dense graph transformer of D3G; [`egtr`]: EGTR's relation head
//!   on a Deformable decoder's self-attention (the EGTR baseline).
//! - [`config`], [`d3g`]: the whole model and its presets; [`limits`]: the largest model
//!   a configuration may describe, checked before anything is built.
//! - [`weights`]: all safetensors I/O and state-dict key checks; [`model_files`]: a trained
//!   model on disk (weights with their JSON card, checkpoint folders) and loading it.
//! - [`precision`]: mixed precision, a bf16 / f16 compute copy over f32 master weights.
//! - [`isa`]: which instruction set (baseline, AVX2, AVX-512) the CPU kernels run with.
//!
//! # Invariants
//!
//! - **Boxes are normalized `(cx, cy, w, h)` inside the model**, in `[0, 1]` of the input
//!   image ([`detr::DetrOutput::pred_boxes`], the pair geometry of the graph head);
//!   [`d3g::postprocess`] turns them into pixel `[x1, y1, x2, y2]` for callers.
//! - **Graph logits keep the reference orientation**: `logit[.., i, j]` scores "query i lies
//!   on query j", as `DenseGraphTransformerHead` of paolotron/D3G
//!   ([`d3g::D3gOutput::graph_logits`]). [`graph_head::blocked_by_logits`] is the one place
//!   that transposes them into this project's `blocked_by[i][j]` ("i is blocked by j").
//! - **Parameter names are the PyTorch state-dict keys** of facebookresearch/detr and
//!   paolotron/D3G (`backbone.0.body.layer1.0.conv1.weight`,
//!   `transformer.decoder.layers.0.multihead_attn.in_proj_weight`, `graph_embed.*`), so
//!   converted checkpoints load without a rename table. Parts the reference lacks (the small
//!   CNN backbone, two-stage query selection, pair features) are named in the same style.
//! - **Only [`weights`] and [`model_files`] do file I/O**: every safetensors read and write
//!   of the crate, [`graph_head::parity`]'s included, goes through [`weights`];
//!   [`model_files`] reads and writes the JSON card beside a weights file and finds the
//!   checkpoints of a run folder. Every write is atomic (`d3g_fsio`).
//! - **The custom CPU ops fall back off the CPU.** Fused linear, pairwise score, layer norm,
//!   edge stream, convolution, batch norm, max pool and deformable-attention sampling run
//!   their kernels on CPU f32 / f64 tensors; on other devices the same maths runs as candle
//!   ops. The one gap is max pooling with padding (the ResNet stem's), which exists on the
//!   CPU only. On the CPU, other dtypes fall back too, except in convolution and max pool,
//!   which reject them.
//! - **Kernel paths agree**: the baseline, AVX2 and AVX-512 compilations of a loop give the
//!   same bits ([`isa`]); only the `gemm` crate's micro-kernels round differently by CPU.
//!
//! # Example
//!
//! The smallest model ([`config::D3gConfig::tiny`]), freshly initialised, on one black
//! image:
//!
//! ```
//! use candle_core::{DType, Device, Tensor};
//! use candle_nn::{VarBuilder, VarMap};
//! use d3g_model::config::D3gConfig;
//! use d3g_model::d3g::{D3g, ForwardOptions};
//! use d3g_model::graph_head::blocked_by_logits;
//!
//! # fn main() -> d3g_model::Result<()> {
//! let cfg = D3gConfig::tiny();
//! let varmap = VarMap::new();
//! let model = D3g::new(&cfg, VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu))?;
//!
//! let (side, queries) = (cfg.detr.image_size, cfg.detr.num_queries);
//! let images = Tensor::zeros((1, cfg.input_channels(), side, side), DType::F32, &Device::Cpu)?;
//! let out = model.forward(&images, ForwardOptions::inference())?;
//!
//! assert_eq!(out.detr.pred_logits.dims(), [1, queries, cfg.detr.num_classes + 1]);
//! assert_eq!(out.detr.pred_boxes.dims(), [1, queries, 4]);
//! let graph = out.graph_logits.expect("the graph head ran");
//! assert_eq!(graph.dims(), [cfg.detr.dec_layers, 1, queries, queries]);
//! assert_eq!(blocked_by_logits(&graph)?.dims(), graph.dims());
//! # Ok(())
//! # }
//! ```

#![deny(missing_docs)]

pub mod attention;
pub mod backbone;
pub mod batch_norm;
pub mod config;
pub mod conv;
pub mod d3g;
pub mod deformable;
pub mod denoising;
pub mod detr;
pub mod dtype;
pub mod egtr;
pub mod error;
pub mod fused;
pub mod graph_head;
pub mod isa;
mod kernels;
pub mod layer_norm;
pub mod limits;
pub mod mlp;
pub mod model_files;
pub mod ops;
pub mod pool;
pub mod position_encoding;
pub mod precision;
pub mod query_selection;
pub mod transformer;
pub mod weights;

pub use error::{ModelError, Result};
