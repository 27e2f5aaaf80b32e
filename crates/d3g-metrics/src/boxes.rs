//! The IoU definitions the metrics use. The reference mixes four of them; each is
//! reproduced here bit for bit (in f32 where the reference computes in f32).
//!
//! | function | used by | intersection | areas | precision |
//! |---|---|---|---|---|
//! | [`iou`] | clean protocol (AP_rel, R@50, OR/OP/IA) | w = x2−x1 | w·h | f64 |
//! | [`iou_coco`] | COCO mAP (pycocotools `bbIou`) | on xywh | w·h | f64 |
//! | [`iou_torchvision`] | d3g OR/OP/IA | w = x2−x1 | w·h | f32 |
//! | [`iou_rel_d3g`] | d3g AP_rel / phrase AP (IoU′) | w = x2−x1+1 | w·h **without** +1 | f32 |
//! | [`iou_legacy`] | d3g R@50 (IoU″) | w = x2−x1+1 | (w+1)(h+1) | f32 |
//! | [`iou_voc`] | PascalVOC mAP | w = x2−x1+1 | (w+1)(h+1) | f64 |

/// A box `[x1, y1, x2, y2]` in absolute pixels.
pub type Box4 = [f64; 4];

/// Standard IoU: `inter / (area_a + area_b − inter)` with `w = x2 − x1`; 0 when the union
/// is empty (two zero-area boxes).
pub fn iou(a: &Box4, b: &Box4) -> f64 {
    let w = (a[2].min(b[2]) - a[0].max(b[0])).max(0.0);
    let h = (a[3].min(b[3]) - a[1].max(b[1])).max(0.0);
    let inter = w * h;
    let union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter;
    if union > 0.0 {
        inter / union
    } else {
        0.0
    }
}

/// pycocotools `bbIou` on `[x, y, w, h]` boxes: `w∩ = min(x_d+w_d, x_g+w_g) − max(x_d, x_g)`
/// (0 if ≤ 0; likewise h∩), `IoU = w∩h∩ / (w_d h_d + w_g h_g − w∩h∩)`.
pub fn iou_coco(d: &Box4, g: &Box4) -> f64 {
    let w = (d[2] + d[0]).min(g[2] + g[0]) - d[0].max(g[0]);
    if w <= 0.0 {
        return 0.0;
    }
    let h = (d[3] + d[1]).min(g[3] + g[1]) - d[1].max(g[1]);
    if h <= 0.0 {
        return 0.0;
    }
    let inter = w * h;
    inter / (d[2] * d[3] + g[2] * g[3] - inter)
}

/// Rounds a box to the f32 the reference tensors hold.
pub fn to_f32(b: &Box4) -> [f32; 4] {
    [b[0] as f32, b[1] as f32, b[2] as f32, b[3] as f32]
}

/// torchvision `box_iou` in f32: `inter / (area_a + area_b − inter)`, `w = clamp(x2 − x1, 0)`;
/// NaN for two zero-area boxes (0/0), as torchvision.
pub fn iou_torchvision(a: &[f32; 4], b: &[f32; 4]) -> f32 {
    let area_a = (a[2] - a[0]) * (a[3] - a[1]);
    let area_b = (b[2] - b[0]) * (b[3] - b[1]);
    let w = (a[2].min(b[2]) - a[0].max(b[0])).max(0.0);
    let h = (a[3].min(b[3]) - a[1].max(b[1])).max(0.0);
    let inter = w * h;
    inter / (area_a + area_b - inter)
}

/// D3G's relationship IoU′ (f32): `inter = max(0, min x2 − max x1 + 1)·max(0, min y2 − max y1 + 1)`
/// with the +1, but areas `(x2−x1)(y2−y1)` without it; `IoU′ = inter / (area_a + area_b − inter)`.
/// Inflated (identical 100×100 boxes: 1.0407) and degenerate for tiny boxes (identical 2×2:
/// −9, 3×2: +∞).
pub fn iou_rel_d3g(a: &[f32; 4], b: &[f32; 4]) -> f32 {
    let w = (a[2].min(b[2]) - a[0].max(b[0]) + 1.0).max(0.0);
    let h = (a[3].min(b[3]) - a[1].max(b[1]) + 1.0).max(0.0);
    let inter = w * h;
    let area_a = (a[2] - a[0]) * (a[3] - a[1]);
    let area_b = (b[2] - b[0]) * (b[3] - b[1]);
    inter / (area_a + area_b - inter)
}

/// The legacy IoU″ of `sg_eval` (f32), +1 everywhere: `iw = min x2 − max x1 + 1`,
/// `ih = min y2 − max y1 + 1` (0 if either ≤ 0),
/// `IoU″ = iw·ih / ((w_a+1)(h_a+1) + (w_b+1)(h_b+1) − iw·ih)`.
pub fn iou_legacy(a: &[f32; 4], b: &[f32; 4]) -> f32 {
    let iw = a[2].min(b[2]) - a[0].max(b[0]) + 1.0;
    if iw <= 0.0 {
        return 0.0;
    }
    let ih = a[3].min(b[3]) - a[1].max(b[1]) + 1.0;
    if ih <= 0.0 {
        return 0.0;
    }
    let inter = iw * ih;
    let ua = (a[2] - a[0] + 1.0) * (a[3] - a[1] + 1.0) + (b[2] - b[0] + 1.0) * (b[3] - b[1] + 1.0)
        - inter;
    inter / ua
}

/// PascalVOC IoU (f64, +1 pixel convention everywhere, as `voc_eval.py`).
pub fn iou_voc(a: &Box4, b: &Box4) -> f64 {
    let iw = (a[2].min(b[2]) - a[0].max(b[0]) + 1.0).max(0.0);
    let ih = (a[3].min(b[3]) - a[1].max(b[1]) + 1.0).max(0.0);
    let inter = iw * ih;
    let uni = (a[2] - a[0] + 1.0) * (a[3] - a[1] + 1.0) + (b[2] - b[0] + 1.0) * (b[3] - b[1] + 1.0)
        - inter;
    inter / uni
}

/// The smallest box holding both: `(min x1, min y1, max x2, max y2)`.
pub fn union_box<T: Copy + PartialOrd>(a: &[T; 4], b: &[T; 4]) -> [T; 4] {
    let lo = |x: T, y: T| if y < x { y } else { x };
    let hi = |x: T, y: T| if y > x { y } else { x };
    [
        lo(a[0], b[0]),
        lo(a[1], b[1]),
        hi(a[2], b[2]),
        hi(a[3], b[3]),
    ]
}

#[cfg(test)]
mod tests {
    use super::*;

    const A: Box4 = [0.0, 0.0, 100.0, 100.0];
    const B: Box4 = [50.0, 50.0, 150.0, 150.0];

    #[test]
    fn standard_iou_by_hand() {
        // 50·50 / (2·100² − 50²)
        assert_eq!(iou(&A, &B), 2500.0 / 17500.0);
        assert_eq!(iou(&A, &A), 1.0);
        assert_eq!(iou(&A, &[200.0, 0.0, 300.0, 100.0]), 0.0);
        assert_eq!(iou(&[1.0, 1.0, 1.0, 1.0], &[1.0, 1.0, 1.0, 1.0]), 0.0);
        let xywh = |b: Box4| [b[0], b[1], b[2] - b[0], b[3] - b[1]];
        assert_eq!(iou_coco(&xywh(A), &xywh(B)), iou(&A, &B));
        let t = iou_torchvision(&to_f32(&A), &to_f32(&B));
        assert_eq!(t, (2500.0f32 / 17500.0f32));
    }

    #[test]
    fn d3g_rel_iou_is_inflated_and_degenerate() {
        let f = |b: Box4| to_f32(&b);
        // 101² / (100² + 100² − 101²)
        assert_eq!(iou_rel_d3g(&f(A), &f(A)), 10201.0 / 9799.0);
        // spec 7.1: p2 = [110,110,210,210] against C = [100,100,200,200]: 91² / (2·100² − 91²)
        let c = f([100.0, 100.0, 200.0, 200.0]);
        let p2 = f([110.0, 110.0, 210.0, 210.0]);
        assert_eq!(iou_rel_d3g(&p2, &c), 8281.0 / 11719.0);
        let t2 = f([0.0, 0.0, 2.0, 2.0]);
        assert_eq!(iou_rel_d3g(&t2, &t2), -9.0);
        let t3 = f([0.0, 0.0, 3.0, 3.0]);
        assert_eq!(iou_rel_d3g(&t3, &t3), 8.0);
        let t32 = f([0.0, 0.0, 3.0, 2.0]);
        assert_eq!(iou_rel_d3g(&t32, &t32), f32::INFINITY);
    }

    #[test]
    fn plus_one_ious_by_hand() {
        // 51·51 / (2·101² − 51²)
        let want = 2601.0 / (2.0 * 10201.0 - 2601.0);
        assert_eq!(iou_voc(&A, &B), want);
        assert_eq!(iou_legacy(&to_f32(&A), &to_f32(&B)), want as f32);
        assert_eq!(
            iou_legacy(&to_f32(&A), &to_f32(&[102.0, 0.0, 200.0, 9.0])),
            0.0
        );
        assert_eq!(union_box(&A, &B), [0.0, 0.0, 150.0, 150.0]);
    }
}
