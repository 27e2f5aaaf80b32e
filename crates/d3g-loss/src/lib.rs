//! Hungarian matching and the D3G training objective, in candle.
//!
//! D3G ("A Modern Take on Visual Relationship Reasoning for Grasp Planning", Rabino &
//! Tommasi 2024) trains a DETR detector and a dense graph head end to end. This crate holds
//! its objective, following the reference code (facebookresearch/detr, paolotron/D3G):
//!
//! - [`box_ops`]: box conversions, IoU and GIoU, as tensors and as plain `f32`.
//! - [`matcher`]: [`HungarianMatcher`], the CPU Kuhn–Munkres matching of queries to targets.
//! - [`losses`]: the terms of one layer: `loss_ce` (DETR's softmax cross-entropy or,
//!   for Deformable DETR's sigmoid head, the focal loss), `loss_bbox`, `loss_giou` and the
//!   relation loss `loss_graph` through the selection matrix `Tᵀ·E·T`.
//! - [`criterion`]: [`SetCriterion`], every decoder layer (auxiliary losses, per-layer
//!   matching) and the two-stage proposals, weighted into one scalar.
//! - [`egtr`]: the EGTR baseline's relation and connectivity losses (relation smoothing,
//!   hard-negative sampling), through [`SetCriterion::egtr_loss`].
//! - [`ops`]: differentiable log-softmax, BCE-with-logits and sigmoid focal loss.
//! - [`config`], [`target`], [`error`]: configuration presets (the class loss among them,
//!   [`ClassLoss`]), targets, the error type.
//!
//! Conventions: boxes are normalized `cx, cy, w, h`; graphs and relation logits use the
//! project's blocked-by orientation (`[i][j] = 1`: i is blocked by j).
//!
//! # Example
//!
//! ```
//! use candle_core::{Device, Tensor, Var};
//! use d3g_loss::{LayerPrediction, LossConfig, SetCriterion, Target};
//!
//! # fn main() -> Result<(), Box<dyn std::error::Error>> {
//! let dev = Device::Cpu;
//! // One image, 3 queries, 2 classes (+ no-object); two objects, object 0 blocked by 1.
//! let target = Target::from_cxcywh(
//!     &[[0.3, 0.3, 0.2, 0.2], [0.7, 0.6, 0.3, 0.2]],
//!     &[0, 1],
//!     &[vec![0, 1], vec![0, 0]],
//!     &dev,
//! )?;
//! let logits = Var::zeros((1, 3, 3), candle_core::DType::F32, &dev)?;
//! let boxes = Tensor::from_slice(
//!     &[0.3f32, 0.3, 0.2, 0.2, 0.5, 0.5, 0.1, 0.1, 0.7, 0.6, 0.3, 0.2],
//!     (1, 3, 4),
//!     &dev,
//! )?;
//! let graph = Tensor::zeros((1, 3, 3), candle_core::DType::F32, &dev)?;
//! let criterion = SetCriterion::new(2, LossConfig::d3g())?;
//! let layer = LayerPrediction { logits: &logits, boxes: &boxes, blocked_by_logits: Some(&graph) };
//! let out = criterion.loss(&[layer], None, &[target])?;
//! assert_eq!(out.indices[0], vec![(0, 0), (2, 1)]);
//! assert!(out.term("loss_bbox").unwrap() < 1e-6);
//! // Ĝ is all zeros: BCE = ln 2 per entry, mean × P = 2 ln 2.
//! assert!((out.term("loss_graph").unwrap() - 2.0 * 2f32.ln()).abs() < 1e-5);
//! let grads = out.total.backward()?;
//! assert!(grads.get(logits.as_tensor()).is_some());
//! # Ok(())
//! # }
//! ```
#![deny(missing_docs)]

pub mod box_ops;
pub mod config;
pub mod criterion;
pub mod egtr;
pub mod error;
pub mod losses;
pub mod matcher;
pub mod ops;
pub mod target;

pub use config::{
    ClassLoss, EgtrLossConfig, EncoderLoss, EncoderTokens, LossConfig, MatcherConfig, RelationLoss,
};
pub use criterion::{LayerPrediction, LossOutput, SetCriterion};
pub use egtr::RelationPrediction;
pub use error::{LossError, Result};
pub use matcher::{linear_sum_assignment, HungarianMatcher};
pub use target::{HostTarget, Target};
