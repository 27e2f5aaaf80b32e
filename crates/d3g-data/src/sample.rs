//! Per-view labels from the dense arrays: tight boxes of each object's visible pixels, its
//! majority category, and the graph restricted to the objects that are visible at all.
//!
//! Object k (1-based) is pixel value k in `instances_objects` and row/column k−1 of the order
//! matrix. Boxes are `[x1, y1, x2, y2]` in pixels with exclusive `x2 = max_x + 1`, so a one-pixel
//! object has width 1. Objects with no visible pixel are dropped from boxes, labels and graph.

use std::collections::HashMap;
use std::path::Path;

use ndarray::Array2;

use crate::categories;
use crate::error::{DataError, Result};
use crate::graph::{self, Graph};

/// Labels of one view, objects in increasing id order.
#[derive(Clone, Debug, PartialEq)]
pub struct ViewLabels {
    /// Pixel `[x1, y1, x2, y2]` of each visible object (x2, y2 exclusive).
    pub boxes: Vec<[f32; 4]>,
    /// Category id (labels.csv) of each visible object.
    pub labels: Vec<u32>,
    /// The object's id in `instances_objects` (1-based).
    pub object_ids: Vec<u32>,
    /// The order graph restricted to the visible objects.
    pub graph: Graph,
}

/// Derives boxes, labels and graph from the arrays of `npz_path` and the graph of `order_path`.
pub fn extract(
    instances: &Array2<i64>,
    semantic: &Array2<i64>,
    order: &Graph,
    npz_path: &Path,
    order_path: &Path,
) -> Result<ViewLabels> {
    if instances.dim() != semantic.dim() {
        return Err(DataError::SizeMismatch {
            path: npz_path.to_path_buf(),
            problem: format!(
                "instances_objects is {:?} but instances_semantic is {:?}",
                instances.dim(),
                semantic.dim()
            ),
        });
    }
    let n = order.len();
    // [min_x, min_y, max_x, max_y, count] per object, and category votes.
    let mut extents = vec![[u32::MAX, u32::MAX, 0, 0, 0]; n];
    let mut votes: Vec<HashMap<i64, u32>> = vec![HashMap::new(); n];
    for ((y, x), &id) in instances.indexed_iter() {
        if id == 0 {
            continue;
        }
        if id < 0 || id as usize > n {
            return Err(DataError::SizeMismatch {
                path: order_path.to_path_buf(),
                problem: format!(
                    "order matrix is {n}×{n} but {} has object id {id} at pixel ({x}, {y})",
                    npz_path.display()
                ),
            });
        }
        let k = id as usize - 1;
        let e = &mut extents[k];
        let (x, y) = (x as u32, y as u32);
        e[0] = e[0].min(x);
        e[1] = e[1].min(y);
        e[2] = e[2].max(x);
        e[3] = e[3].max(y);
        e[4] += 1;
        *votes[k]
            .entry(semantic[[y as usize, x as usize]])
            .or_insert(0) += 1;
    }
    let keep: Vec<bool> = extents.iter().map(|e| e[4] > 0).collect();
    let mut labels_out = ViewLabels {
        boxes: Vec::new(),
        labels: Vec::new(),
        object_ids: Vec::new(),
        graph: Vec::new(),
    };
    for k in (0..n).filter(|&k| keep[k]) {
        let e = extents[k];
        // Majority vote over non-background categories (ties → smaller id).
        let label = votes[k]
            .iter()
            .filter(|(&c, _)| c != 0)
            .max_by(|a, b| a.1.cmp(b.1).then(b.0.cmp(a.0)))
            .map(|(&c, _)| c)
            .unwrap_or(0);
        if u32::try_from(label)
            .ok()
            .and_then(categories::name)
            .is_none()
        {
            return Err(DataError::Npz {
                path: npz_path.to_path_buf(),
                problem: format!("object {} has category id {label} in instances_semantic, not an id of labels.csv", k + 1),
            });
        }
        labels_out.boxes.push([
            e[0] as f32,
            e[1] as f32,
            e[2] as f32 + 1.0,
            e[3] as f32 + 1.0,
        ]);
        labels_out.labels.push(label as u32);
        labels_out.object_ids.push(k as u32 + 1);
    }
    labels_out.graph = graph::retain(order, &keep);
    Ok(labels_out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use ndarray::array;

    #[test]
    fn boxes_labels_and_dropped_objects() {
        // Object 1: one pixel at (x=2, y=0). Object 2: rows 1-2, cols 0-1, mostly category 5.
        // Object 3: absent, so its row and column leave the graph.
        let inst = array![[0i64, 0, 1], [2, 2, 0], [2, 2, 0]];
        let sem = array![[0i64, 0, 60], [5, 5, 0], [5, 3, 0]];
        // 1 lies on 3, 3 lies on 2, 1 lies on 2.
        let order: Graph = vec![vec![0, 0, 0], vec![1, 0, 1], vec![1, 0, 0]];
        let v = extract(
            &inst,
            &sem,
            &order,
            Path::new("0.npz"),
            Path::new("0_order.csv"),
        )
        .unwrap();
        assert_eq!(v.boxes, vec![[2.0, 0.0, 3.0, 1.0], [0.0, 1.0, 2.0, 3.0]]);
        assert_eq!(v.labels, vec![60, 5]);
        assert_eq!(v.object_ids, vec![1, 2]);
        assert_eq!(v.graph, vec![vec![0, 0], vec![1, 0]]);
    }

    #[test]
    fn object_id_past_matrix_is_a_size_mismatch() {
        let inst = array![[1i64, 3]];
        let sem = array![[60i64, 60]];
        let order: Graph = vec![vec![0, 0], vec![0, 0]];
        let err = extract(
            &inst,
            &sem,
            &order,
            Path::new("s/0.npz"),
            Path::new("s/0_order.csv"),
        )
        .unwrap_err();
        let msg = err.to_string();
        assert!(
            msg.starts_with("s/0_order.csv: order matrix is 2×2 but s/0.npz has object id 3"),
            "{msg}"
        );
        assert_eq!(err.kind(), "size_mismatch");
    }

    #[test]
    fn unknown_category_is_an_error() {
        let err = extract(
            &array![[1i64]],
            &array![[33i64]],
            &vec![vec![0]],
            Path::new("0.npz"),
            Path::new("o"),
        )
        .unwrap_err()
        .to_string();
        assert!(err.contains("object 1 has category id 33"), "{err}");
    }
}
