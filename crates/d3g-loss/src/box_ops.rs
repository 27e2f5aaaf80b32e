//! Box format conversions, IoU and generalized IoU, as differentiable candle tensor
//! functions and as plain `f32` helpers for the matching cost.
//!
//! Mirrors facebookresearch/detr `util/box_ops.py` (`box_cxcywh_to_xyxy`,
//! `box_xyxy_to_cxcywh`, `box_iou`, `generalized_box_iou`) and torchvision's `box_area`.
//! One deliberate difference: DETR asserts on degenerate boxes and divides by the raw union
//! and enclosing area, which gives NaN for zero-area boxes. Here both denominators are
//! clamped below at [`EPS`], so a degenerate box yields a finite IoU of 0 instead of a
//! panic or a NaN; for every box with a union above `EPS` the result is DETR's exactly.

use candle_core::{Result, Tensor, D};

/// Lower bound of the union and enclosing-box areas in the IoU denominators.
pub const EPS: f64 = 1e-7;

/// The four coordinates along the last dimension, each keeping a trailing size-1 dim.
fn coords(x: &Tensor) -> Result<[Tensor; 4]> {
    Ok([
        x.narrow(D::Minus1, 0, 1)?,
        x.narrow(D::Minus1, 1, 1)?,
        x.narrow(D::Minus1, 2, 1)?,
        x.narrow(D::Minus1, 3, 1)?,
    ])
}

/// `(cx, cy, w, h)` → `(x1, y1, x2, y2)` along the last dimension (`box_cxcywh_to_xyxy`).
pub fn box_cxcywh_to_xyxy(x: &Tensor) -> Result<Tensor> {
    let [cx, cy, w, h] = coords(x)?;
    let (hw, hh) = ((w * 0.5)?, (h * 0.5)?);
    Tensor::cat(
        &[(&cx - &hw)?, (&cy - &hh)?, (&cx + &hw)?, (&cy + &hh)?],
        D::Minus1,
    )
}

/// `(x1, y1, x2, y2)` → `(cx, cy, w, h)` along the last dimension (`box_xyxy_to_cxcywh`).
pub fn box_xyxy_to_cxcywh(x: &Tensor) -> Result<Tensor> {
    let [x1, y1, x2, y2] = coords(x)?;
    let cx = ((&x1 + &x2)? * 0.5)?;
    let cy = ((&y1 + &y2)? * 0.5)?;
    Tensor::cat(&[cx, cy, (&x2 - &x1)?, (&y2 - &y1)?], D::Minus1)
}

/// Area of `xyxy` boxes: shape `(..., 4)` → `(...)` (torchvision `box_area`).
pub fn box_area(x: &Tensor) -> Result<Tensor> {
    let [x1, y1, x2, y2] = coords(x)?;
    ((x2 - x1)? * (y2 - y1)?)?.squeeze(D::Minus1)
}

/// IoU and union of `xyxy` boxes `a` and `b` whose shapes broadcast to `(..., 4)`.
fn iou_union_broadcast(a: &Tensor, b: &Tensor) -> Result<(Tensor, Tensor)> {
    let lt = a
        .narrow(D::Minus1, 0, 2)?
        .broadcast_maximum(&b.narrow(D::Minus1, 0, 2)?)?;
    let rb = a
        .narrow(D::Minus1, 2, 2)?
        .broadcast_minimum(&b.narrow(D::Minus1, 2, 2)?)?;
    let wh = (rb - lt)?.maximum(0.0)?;
    let inter = (wh.narrow(D::Minus1, 0, 1)? * wh.narrow(D::Minus1, 1, 1)?)?.squeeze(D::Minus1)?;
    let union = box_area(a)?
        .broadcast_add(&box_area(b)?)?
        .broadcast_sub(&inter)?;
    let iou = (&inter / union.maximum(EPS)?)?;
    Ok((iou, union))
}

/// Generalized IoU of `xyxy` boxes `a` and `b` whose shapes broadcast to `(..., 4)`.
fn giou_broadcast(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    let (iou, union) = iou_union_broadcast(a, b)?;
    let lt = a
        .narrow(D::Minus1, 0, 2)?
        .broadcast_minimum(&b.narrow(D::Minus1, 0, 2)?)?;
    let rb = a
        .narrow(D::Minus1, 2, 2)?
        .broadcast_maximum(&b.narrow(D::Minus1, 2, 2)?)?;
    let wh = (rb - lt)?.maximum(0.0)?;
    let area = (wh.narrow(D::Minus1, 0, 1)? * wh.narrow(D::Minus1, 1, 1)?)?.squeeze(D::Minus1)?;
    let extra = ((&area - &union)? / area.maximum(EPS)?)?;
    iou - extra
}

/// Pairwise IoU and union of `xyxy` boxes: `(N, 4)`, `(M, 4)` → two `(N, M)` tensors
/// (`util/box_ops.py::box_iou`).
pub fn box_iou(boxes1: &Tensor, boxes2: &Tensor) -> Result<(Tensor, Tensor)> {
    iou_union_broadcast(&boxes1.unsqueeze(1)?, &boxes2.unsqueeze(0)?)
}

/// Pairwise generalized IoU of `xyxy` boxes: `(N, 4)`, `(M, 4)` → `(N, M)`
/// (`util/box_ops.py::generalized_box_iou`).
pub fn generalized_box_iou(boxes1: &Tensor, boxes2: &Tensor) -> Result<Tensor> {
    giou_broadcast(&boxes1.unsqueeze(1)?, &boxes2.unsqueeze(0)?)
}

/// Element-wise generalized IoU of matched `xyxy` boxes: `(M, 4)`, `(M, 4)` → `(M)`.
///
/// Equals `torch.diag(generalized_box_iou(a, b))` as used by DETR's `loss_boxes`, without
/// computing the `M × M` matrix.
pub fn generalized_box_iou_paired(boxes1: &Tensor, boxes2: &Tensor) -> Result<Tensor> {
    giou_broadcast(boxes1, boxes2)
}

/// The same functions on single boxes in plain `f32` (for the CPU matching cost).
pub mod plain {
    use super::EPS;

    /// `(cx, cy, w, h)` → `(x1, y1, x2, y2)`.
    pub fn box_cxcywh_to_xyxy([cx, cy, w, h]: [f32; 4]) -> [f32; 4] {
        [cx - 0.5 * w, cy - 0.5 * h, cx + 0.5 * w, cy + 0.5 * h]
    }

    /// `(x1, y1, x2, y2)` → `(cx, cy, w, h)`.
    pub fn box_xyxy_to_cxcywh([x1, y1, x2, y2]: [f32; 4]) -> [f32; 4] {
        [(x1 + x2) / 2.0, (y1 + y2) / 2.0, x2 - x1, y2 - y1]
    }

    /// Area of an `xyxy` box.
    pub fn box_area([x1, y1, x2, y2]: [f32; 4]) -> f32 {
        (x2 - x1) * (y2 - y1)
    }

    /// IoU and union of two `xyxy` boxes.
    pub fn box_iou(a: [f32; 4], b: [f32; 4]) -> (f32, f32) {
        let w = (a[2].min(b[2]) - a[0].max(b[0])).max(0.0);
        let h = (a[3].min(b[3]) - a[1].max(b[1])).max(0.0);
        let inter = w * h;
        let union = box_area(a) + box_area(b) - inter;
        (inter / union.max(EPS as f32), union)
    }

    /// Generalized IoU of two `xyxy` boxes, in `[-1, 1]` for valid boxes.
    pub fn generalized_box_iou(a: [f32; 4], b: [f32; 4]) -> f32 {
        let (iou, union) = box_iou(a, b);
        let w = (a[2].max(b[2]) - a[0].min(b[0])).max(0.0);
        let h = (a[3].max(b[3]) - a[1].min(b[1])).max(0.0);
        let area = w * h;
        iou - (area - union) / area.max(EPS as f32)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn random_cxcywh(rng: &mut ChaCha8Rng, n: usize) -> Vec<f32> {
        (0..n)
            .flat_map(|_| {
                let (w, h) = (
                    rng.random_range(0.05..0.5f32),
                    rng.random_range(0.05..0.5f32),
                );
                [
                    rng.random_range(0.2..0.8f32),
                    rng.random_range(0.2..0.8f32),
                    w,
                    h,
                ]
            })
            .collect()
    }

    #[test]
    fn cxcywh_xyxy_round_trip_tensor_and_plain() -> Result<()> {
        // DETR test_all.py::test_box_cxcywh_to_xyxy.
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let data = random_cxcywh(&mut rng, 10);
        let t = Tensor::from_vec(data.clone(), (10, 4), &Device::Cpu)?;
        let back = box_xyxy_to_cxcywh(&box_cxcywh_to_xyxy(&t)?)?;
        let err = (back - &t)?.abs()?.max_all()?.to_scalar::<f32>()?;
        assert!(err < 1e-5, "tensor round trip error {err}");
        for b in data.chunks(4) {
            let b = [b[0], b[1], b[2], b[3]];
            let r = plain::box_xyxy_to_cxcywh(plain::box_cxcywh_to_xyxy(b));
            for k in 0..4 {
                assert!((r[k] - b[k]).abs() < 1e-6);
            }
        }
        // Known values: a 0.2 × 0.4 box centred at (0.6, 0.5).
        let got = plain::box_cxcywh_to_xyxy([0.6, 0.5, 0.2, 0.4]);
        let want = [0.5, 0.3, 0.7, 0.7];
        assert!((0..4).all(|k| (got[k] - want[k]).abs() < 1e-6), "{got:?}");
        Ok(())
    }

    #[test]
    fn giou_hand_computed() {
        // a = [0.4, 0.4, 0.6, 0.6] (area 0.04), b = [0.5, 0.3, 0.7, 0.7] (area 0.08).
        // inter = 0.1 × 0.2 = 0.02; union = 0.04 + 0.08 − 0.02 = 0.10; IoU = 0.2.
        // enclosing = 0.3 × 0.4 = 0.12; GIoU = 0.2 − (0.12 − 0.10) / 0.12 = 1/30.
        let a = [0.4, 0.4, 0.6, 0.6];
        let b = [0.5, 0.3, 0.7, 0.7];
        let (iou, union) = plain::box_iou(a, b);
        assert!((iou - 0.2).abs() < 1e-6 && (union - 0.1).abs() < 1e-6);
        assert!((plain::generalized_box_iou(a, b) - 1.0 / 30.0).abs() < 1e-6);
        // Identical boxes: GIoU 1. Far apart unit boxes [0,0,1,1], [2,0,3,1]:
        // IoU 0, union 2, enclosing 3 → GIoU = −1/3.
        assert!((plain::generalized_box_iou(a, a) - 1.0).abs() < 1e-6);
        let g = plain::generalized_box_iou([0.0, 0.0, 1.0, 1.0], [2.0, 0.0, 3.0, 1.0]);
        assert!((g + 1.0 / 3.0).abs() < 1e-6);
    }

    #[test]
    fn tensor_giou_matches_plain_pairwise_and_paired() -> Result<()> {
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let (n, m) = (5, 7);
        let a = random_cxcywh(&mut rng, n);
        let b = random_cxcywh(&mut rng, m);
        let dev = Device::Cpu;
        let ta = box_cxcywh_to_xyxy(&Tensor::from_vec(a.clone(), (n, 4), &dev)?)?;
        let tb = box_cxcywh_to_xyxy(&Tensor::from_vec(b.clone(), (m, 4), &dev)?)?;
        let g = generalized_box_iou(&ta, &tb)?.to_vec2::<f32>()?;
        let (iou, _) = box_iou(&ta, &tb)?;
        let iou = iou.to_vec2::<f32>()?;
        let xyxy = |v: &[f32], i: usize| {
            plain::box_cxcywh_to_xyxy([v[4 * i], v[4 * i + 1], v[4 * i + 2], v[4 * i + 3]])
        };
        for i in 0..n {
            for j in 0..m {
                let want = plain::generalized_box_iou(xyxy(&a, i), xyxy(&b, j));
                assert!((g[i][j] - want).abs() < 1e-5, "giou[{i}][{j}]");
                assert!((iou[i][j] - plain::box_iou(xyxy(&a, i), xyxy(&b, j)).0).abs() < 1e-5);
            }
        }
        let paired = generalized_box_iou_paired(&ta, &tb.narrow(0, 0, n)?)?.to_vec1::<f32>()?;
        for (i, p) in paired.iter().enumerate() {
            assert!((p - g[i][i]).abs() < 1e-6);
        }
        Ok(())
    }

    #[test]
    fn degenerate_boxes_give_finite_values_and_gradients() -> Result<()> {
        // Two zero-area boxes at the same point: union 0 and enclosing area 0 in DETR (NaN).
        let dev = Device::Cpu;
        let a = Var::from_slice(&[0.5f32, 0.5, 0.0, 0.0, 0.2, 0.2, 0.0, 0.1], (2, 4), &dev)?;
        let b = Tensor::from_slice(&[0.5f32, 0.5, 0.0, 0.0, 0.7, 0.7, 0.1, 0.1], (2, 4), &dev)?;
        let g = generalized_box_iou_paired(
            &box_cxcywh_to_xyxy(a.as_tensor())?,
            &box_cxcywh_to_xyxy(&b)?,
        )?;
        let vals = g.to_vec1::<f32>()?;
        assert!(vals.iter().all(|v| v.is_finite()), "{vals:?}");
        assert_eq!(vals[0], 0.0);
        let grads = g.sum_all()?.backward()?;
        let ga = grads
            .get(a.as_tensor())
            .unwrap()
            .flatten_all()?
            .to_vec1::<f32>()?;
        assert!(ga.iter().all(|v| v.is_finite()));
        assert!(plain::generalized_box_iou([0.5; 4], [0.5; 4]).is_finite());
        Ok(())
    }
}
