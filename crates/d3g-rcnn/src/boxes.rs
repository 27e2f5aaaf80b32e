//! Plain box arithmetic of the R-CNN detector on `[x1, y1, x2, y2]` `f32` boxes, as
//! detectron2's `Boxes`: area, pairwise IoU, clipping to the image and the non-empty test.

/// An `[x1, y1, x2, y2]` box in pixels.
pub type Box4 = [f32; 4];

/// `(x2 - x1) * (y2 - y1)`, as detectron2's `Boxes.area` (no `+1`, negative for inverted
/// boxes).
pub fn area(b: &Box4) -> f32 {
    (b[2] - b[0]) * (b[3] - b[1])
}

/// The IoU of every box of `a` with every box of `b`, row-major `a.len() × b.len()`, as
/// detectron2's `pairwise_iou`: the intersection's sides clamped at 0, and 0 where the
/// intersection is empty (never NaN, even for boxes of zero area).
pub fn pairwise_iou(a: &[Box4], b: &[Box4]) -> Vec<f32> {
    let area_b: Vec<f32> = b.iter().map(area).collect();
    let mut out = Vec::with_capacity(a.len() * b.len());
    for p in a {
        let area_p = area(p);
        for (q, &area_q) in b.iter().zip(&area_b) {
            let w = (p[2].min(q[2]) - p[0].max(q[0])).max(0.0);
            let h = (p[3].min(q[3]) - p[1].max(q[1])).max(0.0);
            let inter = w * h;
            out.push(if inter > 0.0 {
                inter / (area_p + area_q - inter)
            } else {
                0.0
            });
        }
    }
    out
}

/// `b` clipped to an image of `(height, width)`: x to `[0, width]`, y to `[0, height]`, as
/// detectron2's `Boxes.clip`.
pub fn clip(b: &Box4, (height, width): (f32, f32)) -> Box4 {
    [
        b[0].clamp(0.0, width),
        b[1].clamp(0.0, height),
        b[2].clamp(0.0, width),
        b[3].clamp(0.0, height),
    ]
}

/// Whether both sides of `b` exceed `threshold` (detectron2's `Boxes.nonempty`).
pub fn nonempty(b: &Box4, threshold: f32) -> bool {
    b[2] - b[0] > threshold && b[3] - b[1] > threshold
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn iou_by_hand() {
        let a = [[0.0, 0.0, 2.0, 2.0], [0.0, 0.0, 0.0, 0.0]];
        let b = [
            [1.0, 1.0, 3.0, 3.0],
            [2.0, 0.0, 4.0, 2.0],
            [0.0, 0.0, 2.0, 2.0],
        ];
        let iou = pairwise_iou(&a, &b);
        assert_eq!(iou.len(), 6);
        assert!((iou[0] - 1.0 / 7.0).abs() < 1e-7);
        // Touching edges and zero-area boxes give 0, not NaN.
        assert_eq!(iou[1], 0.0);
        assert_eq!(iou[2], 1.0);
        assert!(iou[3..].iter().all(|&v| v == 0.0));
    }

    #[test]
    fn clip_and_nonempty() {
        let b = clip(&[-3.0, 2.0, 50.0, 9.0], (8.0, 40.0));
        assert_eq!(b, [0.0, 2.0, 40.0, 8.0]);
        assert!(nonempty(&b, 0.0));
        assert!(!nonempty(&[1.0, 1.0, 1.0, 5.0], 0.0));
        assert!(!nonempty(&[1.0, 1.0, 1.5, 5.0], 0.5));
    }
}
