//! Ground truth of one image as the criterion consumes it, and its validated host copy.
//!
//! Mirrors the target dicts of paolotron/D3G `GraphDetr.prepare_targets`
//! (`{"labels", "boxes", "graph"}`, boxes normalized `cx, cy, w, h`), with the graph in this
//! project's convention: `graph[i][j] = 1` when object i is blocked by object j.

use candle_core::{DType, Device, Tensor};

use crate::box_ops::plain;
use crate::error::{LossError, Result};

/// The targets of one image.
#[derive(Debug, Clone)]
pub struct Target {
    /// `(P, 4)` boxes, normalized `cx, cy, w, h` in `[0, 1]`.
    pub boxes: Tensor,
    /// `P` class labels, each below `num_classes` (`num_classes` itself is "no object").
    pub labels: Vec<u32>,
    /// `(P, P)` f32 adjacency: `graph[i][j] = 1` when object i is blocked by object j.
    pub graph: Tensor,
}

impl Target {
    /// Builds a target from normalized `cx, cy, w, h` boxes and a 0/1 adjacency list.
    ///
    /// The graph must be `P × P`; a ragged or mis-sized graph is a [`LossError::TargetShape`]
    /// (reported as image 0: the caller knows which sample it was building).
    pub fn from_cxcywh(
        boxes: &[[f32; 4]],
        labels: &[u32],
        graph: &[Vec<u8>],
        device: &Device,
    ) -> Result<Self> {
        let p = boxes.len();
        if labels.len() != p {
            return Err(LossError::TargetShape {
                image: 0,
                field: "labels",
                got: vec![labels.len()],
                expected: format!("[{p}] (one per box)"),
            });
        }
        if graph.len() != p || graph.iter().any(|row| row.len() != p) {
            return Err(LossError::TargetShape {
                image: 0,
                field: "graph",
                got: graph.iter().map(Vec::len).collect(),
                expected: format!("{p} rows of {p}"),
            });
        }
        let flat_boxes: Vec<f32> = boxes.iter().flatten().copied().collect();
        let flat_graph: Vec<f32> = graph.iter().flatten().map(|&v| f32::from(v)).collect();
        Ok(Self {
            boxes: Tensor::from_vec(flat_boxes, (p, 4), device)?,
            labels: labels.to_vec(),
            graph: Tensor::from_vec(flat_graph, (p, p), device)?,
        })
    }

    /// Builds a target from absolute pixel `x1, y1, x2, y2` boxes (the crate-boundary format)
    /// in an image of `width × height` pixels, normalizing and converting to `cx, cy, w, h`
    /// as `GraphDetr.prepare_targets` does.
    pub fn from_pixel_xyxy(
        boxes: &[[f32; 4]],
        (width, height): (usize, usize),
        labels: &[u32],
        graph: &[Vec<u8>],
        device: &Device,
    ) -> Result<Self> {
        let (w, h) = (width.max(1) as f32, height.max(1) as f32);
        let normalized: Vec<[f32; 4]> = boxes
            .iter()
            .map(|b| plain::box_xyxy_to_cxcywh([b[0] / w, b[1] / h, b[2] / w, b[3] / h]))
            .collect();
        Self::from_cxcywh(&normalized, labels, graph, device)
    }

    /// Number of objects `P`.
    pub fn len(&self) -> usize {
        self.labels.len()
    }

    /// Whether the image has no objects.
    pub fn is_empty(&self) -> bool {
        self.labels.is_empty()
    }
}

/// A validated CPU copy of one image's boxes and labels (the matcher and the node losses
/// work on these; [`crate::SetCriterion`] builds them once per call).
#[derive(Debug, Clone)]
pub struct HostTarget {
    /// Normalized `cx, cy, w, h`.
    pub boxes: Vec<[f32; 4]>,
    /// Labels, each below `num_classes`.
    pub labels: Vec<u32>,
}

impl HostTarget {
    /// The objects listed `copies` times over (object `j` of copy `c` is `c·P + j`): the
    /// targets of a one-to-many matching.
    pub fn repeated(&self, copies: usize) -> Self {
        Self {
            boxes: self.boxes.repeat(copies),
            labels: self.labels.repeat(copies),
        }
    }

    /// Checks shapes, labels, boxes and graph values of `target` (image `image` of the batch).
    pub fn new(target: &Target, image: usize, num_classes: usize) -> Result<Self> {
        let p = target.labels.len();
        let dims = target.boxes.dims();
        if dims != [p, 4] {
            return Err(LossError::TargetShape {
                image,
                field: "boxes",
                got: dims.to_vec(),
                expected: format!("[{p}, 4] (one cx, cy, w, h row per label)"),
            });
        }
        let gdims = target.graph.dims();
        if gdims != [p, p] {
            return Err(LossError::TargetShape {
                image,
                field: "graph",
                got: gdims.to_vec(),
                expected: format!("[{p}, {p}]"),
            });
        }
        for (object, &label) in target.labels.iter().enumerate() {
            if label as usize >= num_classes {
                return Err(LossError::LabelOutOfRange {
                    image,
                    object,
                    label,
                    num_classes,
                });
            }
        }
        let flat = target
            .boxes
            .to_dtype(DType::F32)?
            .flatten_all()?
            .to_vec1::<f32>()?;
        let boxes: Vec<[f32; 4]> = flat
            .chunks_exact(4)
            .map(|b| [b[0], b[1], b[2], b[3]])
            .collect();
        for (object, b) in boxes.iter().enumerate() {
            if b.iter().any(|v| !v.is_finite()) || b[2] < 0.0 || b[3] < 0.0 {
                return Err(LossError::InvalidBox {
                    image,
                    object,
                    value: *b,
                });
            }
        }
        let graph = target
            .graph
            .to_dtype(DType::F32)?
            .flatten_all()?
            .to_vec1::<f32>()?;
        if let Some(k) = graph.iter().position(|v| !(0.0..=1.0).contains(v)) {
            return Err(LossError::InvalidGraph {
                image,
                row: k / p,
                col: k % p,
                value: graph[k],
            });
        }
        Ok(Self {
            boxes,
            labels: target.labels.clone(),
        })
    }
}
