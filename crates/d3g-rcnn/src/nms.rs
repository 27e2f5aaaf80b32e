//! Greedy non-maximum suppression, as `torchvision.ops.nms` and `batched_nms` (CPU kernel).
//!
//! - Boxes are `[x1, y1, x2, y2]`; the area is `(x2 - x1) * (y2 - y1)` (no `+1`), the
//!   intersection's sides are clamped at 0, and the IoU is `inter / (area_i + area_j - inter)`,
//!   all in `f32` in torchvision's order of operations (so two boxes of zero area have a NaN
//!   IoU, which suppresses nothing).
//! - The boxes are visited by score, descending; equal scores keep their input order (a
//!   stable sort, as torchvision's kernel).
//! - A box is suppressed when its IoU with a kept box is **greater** than the threshold (an
//!   IoU equal to the threshold keeps it); the comparison is in `f64`, as the kernel compares
//!   its `float` IoU with a `double` threshold.
//! - The kept indices come back in the order they were visited (descending score).

use crate::error::{RcnnError, Result};

/// At most this many boxes take torchvision's coordinate-offset path in [`batched_nms`]
/// (`boxes.numel() > 4000` on the CPU takes the per-class path).
const COORDINATE_TRICK_MAX_BOXES: usize = 1000;

fn check(boxes: &[[f32; 4]], scores: &[f32]) -> Result<()> {
    if scores.len() != boxes.len() {
        return Err(RcnnError::LengthMismatch {
            what: "scores",
            got: scores.len(),
            expected: boxes.len(),
        });
    }
    if let Some(index) = boxes.iter().position(|b| b.iter().any(|v| v.is_nan())) {
        return Err(RcnnError::NaN { what: "box", index });
    }
    if let Some(index) = scores.iter().position(|s| s.is_nan()) {
        return Err(RcnnError::NaN {
            what: "score",
            index,
        });
    }
    Ok(())
}

/// The indices of `scores` by descending score, equal scores in input order (no NaN).
fn order_desc(scores: &[f32]) -> Vec<usize> {
    let mut order: Vec<usize> = (0..scores.len()).collect();
    // `sort_by` is stable; `partial_cmp` keeps -0.0 and 0.0 equal, as torch does.
    order.sort_by(|&a, &b| {
        let (sa, sb) = (scores[a], scores[b]);
        sb.partial_cmp(&sa).expect("no NaN (checked)")
    });
    order
}

/// The greedy loop of torchvision's CPU kernel, on checked inputs.
fn nms_unchecked(boxes: &[[f32; 4]], scores: &[f32], iou_threshold: f64) -> Vec<usize> {
    let areas: Vec<f32> = boxes
        .iter()
        .map(|b| (b[2] - b[0]) * (b[3] - b[1]))
        .collect();
    let order = order_desc(scores);
    let mut suppressed = vec![false; boxes.len()];
    let mut keep = Vec::new();
    for (pos, &i) in order.iter().enumerate() {
        if suppressed[i] {
            continue;
        }
        keep.push(i);
        let [ix1, iy1, ix2, iy2] = boxes[i];
        let iarea = areas[i];
        for &j in &order[pos + 1..] {
            if suppressed[j] {
                continue;
            }
            let xx1 = ix1.max(boxes[j][0]);
            let yy1 = iy1.max(boxes[j][1]);
            let xx2 = ix2.min(boxes[j][2]);
            let yy2 = iy2.min(boxes[j][3]);
            let w = (xx2 - xx1).max(0.0);
            let h = (yy2 - yy1).max(0.0);
            let inter = w * h;
            let ovr = inter / (iarea + areas[j] - inter);
            if f64::from(ovr) > iou_threshold {
                suppressed[j] = true;
            }
        }
    }
    keep
}

/// Greedy NMS of `boxes` (`[x1, y1, x2, y2]`) by `scores`, as `torchvision.ops.nms`: the
/// indices of the kept boxes, by descending score (ties in input order).
///
/// Errors: `scores` not one per box, or a NaN coordinate or score.
///
/// ```
/// let boxes = [[0.0, 0.0, 2.0, 2.0], [0.0, 0.0, 2.0, 1.9], [5.0, 5.0, 6.0, 6.0]];
/// let keep = d3g_rcnn::nms(&boxes, &[0.5, 0.9, 0.1], 0.5).unwrap();
/// assert_eq!(keep, vec![1, 2]);
/// ```
pub fn nms(boxes: &[[f32; 4]], scores: &[f32], iou_threshold: f64) -> Result<Vec<usize>> {
    check(boxes, scores)?;
    Ok(nms_unchecked(boxes, scores, iou_threshold))
}

/// NMS within each class (`class_ids`, one per box), as `torchvision.ops.batched_nms`: the
/// kept indices of all classes together, by descending score.
///
/// Up to 1000 boxes this is torchvision's coordinate trick, to the bit: every box is shifted
/// by `class * (max coordinate + 1)` (in `f32`) so that boxes of different classes never
/// overlap, then one [`nms()`] runs. Above that, NMS runs per class and the kept boxes are merged
/// by descending score, ties in input order (torchvision's per-class path).
///
/// Errors: `scores` or `class_ids` not one per box, or a NaN coordinate or score.
pub fn batched_nms(
    boxes: &[[f32; 4]],
    scores: &[f32],
    class_ids: &[i64],
    iou_threshold: f64,
) -> Result<Vec<usize>> {
    check(boxes, scores)?;
    if class_ids.len() != boxes.len() {
        return Err(RcnnError::LengthMismatch {
            what: "class_ids",
            got: class_ids.len(),
            expected: boxes.len(),
        });
    }
    if boxes.is_empty() {
        return Ok(Vec::new());
    }
    if boxes.len() <= COORDINATE_TRICK_MAX_BOXES {
        let max = boxes
            .iter()
            .flatten()
            .copied()
            .fold(f32::NEG_INFINITY, f32::max);
        let shifted: Vec<[f32; 4]> = boxes
            .iter()
            .zip(class_ids)
            .map(|(b, &c)| {
                let off = c as f32 * (max + 1.0);
                [b[0] + off, b[1] + off, b[2] + off, b[3] + off]
            })
            .collect();
        return Ok(nms_unchecked(&shifted, scores, iou_threshold));
    }
    let mut classes: Vec<i64> = class_ids.to_vec();
    classes.sort_unstable();
    classes.dedup();
    let mut kept = Vec::new();
    for c in classes {
        let members: Vec<usize> = (0..boxes.len()).filter(|&i| class_ids[i] == c).collect();
        let b: Vec<[f32; 4]> = members.iter().map(|&i| boxes[i]).collect();
        let s: Vec<f32> = members.iter().map(|&i| scores[i]).collect();
        kept.extend(
            nms_unchecked(&b, &s, iou_threshold)
                .into_iter()
                .map(|k| members[k]),
        );
    }
    kept.sort_unstable();
    let kept_scores: Vec<f32> = kept.iter().map(|&i| scores[i]).collect();
    Ok(order_desc(&kept_scores)
        .into_iter()
        .map(|k| kept[k])
        .collect())
}
