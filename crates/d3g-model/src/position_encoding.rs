//! Sine positional encodings: DETR's `PositionEmbeddingSine` for the image feature map and
//! the sine embedding of boxes used by two-stage query selection.
//!
//! Upstream: facebookresearch/detr `models/position_encoding.py` (normalize=True, scale 2π,
//! temperature 10000, `num_pos_feats = d / 2`). Differences: batches here are always
//! same-size images, so there is no padding mask and the cumulative sums of the mask reduce
//! to the 1-based row / column index; the map is a constant computed once per shape on the
//! host. The box embedding follows DAB-/DINO-DETR's `gen_sineembed_for_position` (order
//! `cy, cx, w, h`, same frequencies), written with tensor ops so it is differentiable.

use candle_core::{DType, Device, Result, Tensor, D};

/// `PositionEmbeddingSine(num_pos_feats, temperature, normalize=True, scale=2π)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PositionEmbeddingSine {
    /// Channels per axis; the embedding has `2 * num_pos_feats` channels (y first, then x).
    pub num_pos_feats: usize,
    /// Frequency base (10000 in DETR).
    pub temperature: f64,
    /// Divide positions by the map extent before scaling (DETR: true).
    pub normalize: bool,
    /// Scale applied to normalized positions (DETR: 2π).
    pub scale: f64,
    /// Subtracted from the 1-based index before normalizing: 0 in DETR, 0.5 in Deformable
    /// DETR (`cumsum − 0.5`, so that positions are cell centres).
    pub offset: f64,
}

impl PositionEmbeddingSine {
    /// DETR's configuration for a model of width `hidden_dim` (`num_pos_feats = hidden_dim / 2`).
    pub fn detr(hidden_dim: usize) -> Self {
        Self {
            num_pos_feats: hidden_dim / 2,
            temperature: 10000.0,
            normalize: true,
            scale: 2.0 * std::f64::consts::PI,
            offset: 0.0,
        }
    }

    /// Deformable DETR's configuration: [`PositionEmbeddingSine::detr`] with positions at
    /// cell centres (`offset` 0.5).
    pub fn deformable(hidden_dim: usize) -> Self {
        Self {
            offset: 0.5,
            ..Self::detr(hidden_dim)
        }
    }

    /// `dim_t[k] = temperature^(2 * (k div 2) / num_pos_feats)`.
    fn dim_t(&self) -> Vec<f64> {
        let n = self.num_pos_feats as f64;
        (0..self.num_pos_feats)
            .map(|k| self.temperature.powf(2.0 * (k / 2) as f64 / n))
            .collect()
    }

    /// Host-side values of the `(2 * num_pos_feats, h, w)` embedding, channel-major.
    ///
    /// Channel `k < num_pos_feats` encodes the row, `num_pos_feats + k` the column; within an
    /// axis even channels are `sin(p / dim_t[k])`, odd ones `cos(p / dim_t[k])`, where `p` is
    /// the 1-based index (DETR's `cumsum` of an all-valid mask) minus `offset`, optionally
    /// normalized by the last index (+1e-6) and scaled.
    pub fn values(&self, h: usize, w: usize) -> Vec<f32> {
        let eps = 1e-6;
        let dim_t = self.dim_t();
        let npf = self.num_pos_feats;
        let pos = |i: usize, extent: usize| {
            let p = (i + 1) as f64 - self.offset;
            if self.normalize {
                p / (extent as f64 + eps) * self.scale
            } else {
                p
            }
        };
        let mut out = vec![0f32; 2 * npf * h * w];
        for k in 0..npf {
            let f = |p: f64| {
                let v = p / dim_t[k];
                if k % 2 == 0 {
                    v.sin()
                } else {
                    v.cos()
                }
            };
            for y in 0..h {
                let vy = f(pos(y, h)) as f32;
                for x in 0..w {
                    out[(k * h + y) * w + x] = vy;
                    out[((npf + k) * h + y) * w + x] = f(pos(x, w)) as f32;
                }
            }
        }
        out
    }

    /// The embedding as a `(1, 2 * num_pos_feats, h, w)` tensor (broadcast over the batch).
    pub fn forward(&self, h: usize, w: usize, dtype: DType, device: &Device) -> Result<Tensor> {
        Tensor::from_vec(self.values(h, w), (1, 2 * self.num_pos_feats, h, w), device)?
            .to_dtype(dtype)
    }
}

/// Sine embedding of normalized `cx, cy, w, h` boxes: `(B, Q, 4)` → `(B, Q, 4 * num_pos_feats)`.
///
/// Each coordinate `c ∈ [0, 1]` becomes `[sin(2πc / t_0), cos(2πc / t_1), sin(2πc / t_2), …]`
/// with `t_k = temperature^(2 (k div 2) / num_pos_feats)`; the four blocks are concatenated in
/// the order `cy, cx, w, h` (as DAB-DETR). Differentiable in `boxes`.
pub fn box_sine_embed(boxes: &Tensor, num_pos_feats: usize, temperature: f64) -> Result<Tensor> {
    let (b, q, four) = boxes.dims3()?;
    if four != 4 {
        candle_core::bail!(
            "box_sine_embed expects (B, Q, 4) boxes, got {:?}",
            boxes.dims()
        );
    }
    let scale = 2.0 * std::f64::consts::PI;
    let n = num_pos_feats as f64;
    let inv_dim_t: Vec<f64> = (0..num_pos_feats)
        .map(|k| scale / temperature.powf(2.0 * (k / 2) as f64 / n))
        .collect();
    let even: Vec<f64> = (0..num_pos_feats).map(|k| ((k + 1) % 2) as f64).collect();
    let dev = boxes.device();
    let dtype = boxes.dtype();
    let inv_dim_t = Tensor::from_vec(inv_dim_t, (1, 1, 1, num_pos_feats), dev)?.to_dtype(dtype)?;
    let even = Tensor::from_vec(even, (1, 1, 1, num_pos_feats), dev)?.to_dtype(dtype)?;
    let odd = (1.0 - &even)?;
    // (B, Q, 4, 1) * (1, 1, 1, F) -> (B, Q, 4, F)
    let p = boxes.unsqueeze(D::Minus1)?.broadcast_mul(&inv_dim_t)?;
    let emb = (p.sin()?.broadcast_mul(&even)? + p.cos()?.broadcast_mul(&odd)?)?;
    // reorder coordinates to cy, cx, w, h
    let idx = Tensor::new(&[1u32, 0, 2, 3], dev)?;
    let emb = emb.index_select(&idx, 2)?;
    emb.reshape((b, q, 4 * num_pos_feats))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sine_matches_hand_computed_entries() {
        // d = 8 -> num_pos_feats = 4, dim_t = [1, 1, 100, 100]
        let pe = PositionEmbeddingSine::detr(8);
        let (h, w) = (2usize, 3usize);
        let v = pe.values(h, w);
        let at = |c: usize, y: usize, x: usize| v[(c * h + y) * w + x] as f64;
        let s = 2.0 * std::f64::consts::PI;
        let py = |y: usize| (y + 1) as f64 / (h as f64 + 1e-6) * s;
        let px = |x: usize| (x + 1) as f64 / (w as f64 + 1e-6) * s;
        assert!((at(0, 1, 2) - py(1).sin()).abs() < 1e-6);
        assert!((at(1, 0, 1) - py(0).cos()).abs() < 1e-6);
        assert!((at(2, 1, 0) - (py(1) / 100.0).sin()).abs() < 1e-6);
        assert!((at(3, 0, 0) - (py(0) / 100.0).cos()).abs() < 1e-6);
        assert!((at(4, 0, 2) - px(2).sin()).abs() < 1e-6);
        assert!((at(7, 1, 1) - (px(1) / 100.0).cos()).abs() < 1e-6);
    }

    #[test]
    fn box_embedding_orders_cy_cx_w_h() -> Result<()> {
        let boxes = Tensor::new(&[[[0.1f32, 0.2, 0.3, 0.4]]], &Device::Cpu)?;
        let e = box_sine_embed(&boxes, 2, 10000.0)?
            .flatten_all()?
            .to_vec1::<f32>()?;
        let s = 2.0 * std::f32::consts::PI;
        let want = [
            (0.2 * s).sin(),
            (0.2 * s).cos(),
            (0.1 * s).sin(),
            (0.1 * s).cos(),
            (0.3 * s).sin(),
            (0.3 * s).cos(),
            (0.4 * s).sin(),
            (0.4 * s).cos(),
        ];
        for (a, b) in e.iter().zip(want) {
            assert!((a - b).abs() < 1e-5, "{e:?}");
        }
        Ok(())
    }
}
