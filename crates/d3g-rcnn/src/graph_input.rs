//! The input layout that the graph relation heads ([`GvmrnHead`](crate::GvmrnHead) and
//! [`GgnnHead`](crate::GgnnHead)) share.
//!
//! A batch holds `B` images; image `b` has `n_b` objects. The heads take two tensors:
//!
//! - `objects` `(Σ n_b, C, H, W)`: the pooled map of every object box, image after image;
//! - `unions` `(Σ n_b(n_b-1)/2, C, H', W')`: the pooled map of the union box of every
//!   [`triu_pairs`] pair, image after image ([`triu_union_boxes`] lists
//!   those boxes).
//!
//! Each union is pooled once although both orders of its pair use it: the heads gather rows
//! (`index_select`, whose backward sums), which gives the same values and gradients as pooling
//! the union once per ordered pair. Both heads average each map over space, so any positive
//! spatial size is accepted (the R-CNN pooler gives 7×7). Their outputs are one row per
//! [`ordered_pairs`](crate::ordered_pairs) node, image after image (`Σ n_b(n_b-1)` rows), the
//! order of the labels of [`ordered_pair_labels`](crate::ordered_pair_labels).

use candle_core::{Device, Tensor};
use candle_nn::BatchNormConfig;

use crate::error::{RcnnError, Result};
use crate::pairs::{triu_pairs, union_box, Box4, MAX_OBJECTS};

/// The union boxes of the [`triu_pairs`] of `boxes`, in triu order: the
/// boxes to pool for the `unions` input of the graph heads.
///
/// # Errors
/// [`RcnnError::TooManyObjects`].
pub fn triu_union_boxes(boxes: &[Box4]) -> Result<Vec<Box4>> {
    Ok(triu_pairs(boxes.len())?
        .into_iter()
        .map(|(i, j)| union_box(boxes[i], boxes[j]))
        .collect())
}

/// The row offsets of a batch's images in the `objects` and `unions` inputs.
#[derive(Debug, Clone)]
pub(crate) struct PairBatch {
    /// Objects per image.
    pub counts: Vec<usize>,
    /// First `objects` row of each image.
    pub obj_offsets: Vec<usize>,
    /// First `unions` row of each image.
    pub union_offsets: Vec<usize>,
    /// `Σ n_b`.
    pub n_objects: usize,
    /// `Σ n_b(n_b-1)/2`.
    pub n_unions: usize,
}

impl PairBatch {
    /// The layout of a batch with `counts[b]` objects in image `b`.
    pub fn new(counts: &[usize]) -> Result<Self> {
        let mut obj_offsets = Vec::with_capacity(counts.len());
        let mut union_offsets = Vec::with_capacity(counts.len());
        let (mut n_objects, mut n_unions) = (0, 0);
        for &n in counts {
            if n > MAX_OBJECTS {
                return Err(RcnnError::TooManyObjects {
                    n,
                    max: MAX_OBJECTS,
                });
            }
            obj_offsets.push(n_objects);
            union_offsets.push(n_unions);
            n_objects += n;
            n_unions += n * n.saturating_sub(1) / 2;
        }
        if 2 * n_unions + n_objects > u32::MAX as usize {
            return Err(RcnnError::Param(format!(
                "a batch of {n_objects} objects and {n_unions} pairs is too large"
            )));
        }
        Ok(Self {
            counts: counts.to_vec(),
            obj_offsets,
            union_offsets,
            n_objects,
            n_unions,
        })
    }

    /// The ordered-pair node count, `Σ n_b(n_b-1)`.
    pub fn n_pairs(&self) -> usize {
        2 * self.n_unions
    }

    /// Checks the shapes of `objects` and `unions` (see the [module docs](self)).
    pub fn check(&self, objects: &Tensor, unions: &Tensor, channels: usize) -> Result<()> {
        check_maps("objects", objects, self.n_objects, channels)?;
        check_maps("unions", unions, self.n_unions, channels)
    }
}

fn check_maps(what: &str, x: &Tensor, rows: usize, channels: usize) -> Result<()> {
    match *x.dims() {
        [r, c, h, w] if r == rows && c == channels && h > 0 && w > 0 => Ok(()),
        ref d => Err(RcnnError::Shape(format!(
            "{what} must be ({rows}, {channels}, H, W) with H, W > 0, got {d:?}"
        ))),
    }
}

/// The spatial mean `(R, C)` of maps `(R, C, H, W)`.
pub(crate) fn spatial_mean(x: &Tensor) -> Result<Tensor> {
    Ok(x.mean((2, 3))?)
}

/// A `u32` index tensor (the values are below `u32::MAX`, see [`PairBatch::new`]).
pub(crate) fn index_tensor(v: &[usize], dev: &Device) -> Result<Tensor> {
    let v: Vec<u32> = v.iter().map(|&i| i as u32).collect();
    let n = v.len();
    Ok(Tensor::from_vec(v, n, dev)?)
}

/// PyTorch's BatchNorm defaults (eps 1e-5, momentum 0.1, affine).
pub(crate) fn bn_config() -> BatchNormConfig {
    BatchNormConfig {
        eps: 1e-5,
        remove_mean: true,
        affine: true,
        momentum: 0.1,
    }
}
