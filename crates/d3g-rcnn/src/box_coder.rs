//! detectron2's `Box2BoxTransform`: the `(dx, dy, dw, dh)` deltas between a source box
//! (an anchor or a proposal) and a target box, and their inverse.
//!
//! `dx = wx · (tx − sx) / sw`, `dy = wy · (ty − sy) / sh`, `dw = ww · ln(tw / sw)`,
//! `dh = wh · ln(th / sh)` over centres `(x, y)` and sides `(w, h)`; decoding clamps `dw / ww`
//! and `dh / wh` at `ln(1000 / 16)` before the exponential. All in `f32`, in detectron2's
//! order of operations. The RPN uses weights `(1, 1, 1, 1)`, the box head `(10, 10, 5, 5)`.

use crate::boxes::Box4;
use crate::error::{RcnnError, Result};

/// A box coder with its four weights.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BoxCoder {
    /// `(wx, wy, ww, wh)`.
    pub weights: [f32; 4],
    /// The largest `dw / ww` and `dh / wh` decoding accepts (`ln(1000 / 16)`).
    pub scale_clamp: f32,
}

impl BoxCoder {
    /// A coder with `weights` and detectron2's default clamp `ln(1000 / 16)`.
    pub fn new(weights: [f32; 4]) -> Self {
        Self {
            weights,
            scale_clamp: (1000.0f64 / 16.0).ln() as f32,
        }
    }

    /// The RPN's coder, weights `(1, 1, 1, 1)`.
    pub fn rpn() -> Self {
        Self::new([1.0; 4])
    }

    /// The box head's coder, weights `(10, 10, 5, 5)`.
    pub fn roi_heads() -> Self {
        Self::new([10.0, 10.0, 5.0, 5.0])
    }

    /// The deltas that take `src` to `target`.
    ///
    /// # Errors
    /// [`RcnnError::Param`] if `src` has a side that is not positive (the deltas would be
    /// infinite).
    pub fn encode(&self, src: &Box4, target: &Box4) -> Result<[f32; 4]> {
        let (sw, sh) = (src[2] - src[0], src[3] - src[1]);
        // Written so that NaN sides fail too.
        if !(sw > 0.0 && sh > 0.0) {
            return Err(RcnnError::Param(format!(
                "box coder source {src:?} has a side that is not positive"
            )));
        }
        let (sx, sy) = (src[0] + 0.5 * sw, src[1] + 0.5 * sh);
        let (tw, th) = (target[2] - target[0], target[3] - target[1]);
        let (tx, ty) = (target[0] + 0.5 * tw, target[1] + 0.5 * th);
        let [wx, wy, ww, wh] = self.weights;
        Ok([
            wx * (tx - sx) / sw,
            wy * (ty - sy) / sh,
            ww * (tw / sw).ln(),
            wh * (th / sh).ln(),
        ])
    }

    /// The box that `deltas` take `src` to (no clipping).
    pub fn decode(&self, src: &Box4, deltas: &[f32; 4]) -> Box4 {
        let (w, h) = (src[2] - src[0], src[3] - src[1]);
        let (cx, cy) = (src[0] + 0.5 * w, src[1] + 0.5 * h);
        let [wx, wy, ww, wh] = self.weights;
        let dx = deltas[0] / wx;
        let dy = deltas[1] / wy;
        let dw = (deltas[2] / ww).min(self.scale_clamp);
        let dh = (deltas[3] / wh).min(self.scale_clamp);
        let (px, py) = (dx * w + cx, dy * h + cy);
        let (pw, ph) = (dw.exp() * w, dh.exp() * h);
        [px - 0.5 * pw, py - 0.5 * ph, px + 0.5 * pw, py + 0.5 * ph]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn encode_by_hand() {
        let c = BoxCoder::roi_heads();
        // Source centre (5, 10), size 10 × 20; target centre (7, 8), size 20 × 10.
        let d = c
            .encode(&[0.0, 0.0, 10.0, 20.0], &[-3.0, 3.0, 17.0, 13.0])
            .unwrap();
        let want = [
            10.0 * 2.0 / 10.0,
            10.0 * -2.0 / 20.0,
            5.0 * 2f32.ln(),
            5.0 * 0.5f32.ln(),
        ];
        for (g, w) in d.iter().zip(want) {
            assert!((g - w).abs() < 1e-6, "{d:?} vs {want:?}");
        }
    }

    #[test]
    fn decode_inverts_encode_and_clamps() {
        let c = BoxCoder::rpn();
        let src = [3.0, 4.0, 35.0, 20.0];
        let target = [10.0, -2.0, 30.0, 50.0];
        let back = c.decode(&src, &c.encode(&src, &target).unwrap());
        for (g, w) in back.iter().zip(target) {
            assert!((g - w).abs() < 1e-4, "{back:?} vs {target:?}");
        }
        // A huge dw is clamped at ln(1000/16): the width grows by at most 62.5×.
        let wide = c.decode(&[0.0, 0.0, 2.0, 2.0], &[0.0, 0.0, 50.0, 0.0]);
        assert!((wide[2] - wide[0] - 125.0).abs() < 1e-3, "{wide:?}");
    }

    #[test]
    fn degenerate_source_is_an_error() {
        let c = BoxCoder::rpn();
        assert!(c
            .encode(&[1.0, 1.0, 1.0, 4.0], &[0.0, 0.0, 1.0, 1.0])
            .is_err());
        assert!(c
            .encode(&[f32::NAN, 1.0, 1.0, 4.0], &[0.0, 0.0, 1.0, 1.0])
            .is_err());
    }
}
