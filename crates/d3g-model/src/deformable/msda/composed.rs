//! The MSDA core from candle ops only, for every device and float dtype.

use candle_core::{DType, Tensor};

use super::{core_dims, CoreDims, Levels};
use crate::Result;

/// [`ms_deform_attn_core`](super::ms_deform_attn_core) built from candle ops only (any device and float dtype): the four
/// bilinear corners of every sample become rows of one `index_select` on `value` viewed as a
/// `(B·S·M, Dh)` table, reduced against their weights by one batched `matmul`.
///
/// The floor of each coordinate is detached and corners outside their level get weight 0
/// (their row index is clamped into the level), so the gradient is `grid_sample`'s. Row
/// indices are I64 (f32 counts exactly only up to 2^24). The gathered `(B·Lq·M·L·P·4, Dh)`
/// table is kept for the backward pass.
pub fn ms_deform_attn_core_composed(
    value: &Tensor,
    levels: &Levels,
    sampling_locations: &Tensor,
    attention_weights: &Tensor,
) -> Result<Tensor> {
    let CoreDims {
        b,
        s,
        m,
        dh,
        lq,
        l,
        p,
    } = core_dims(value, levels, sampling_locations, attention_weights)?;
    let (dev, dt) = (value.device(), value.dtype());
    let per_level = |f: &dyn Fn(usize) -> f64| -> Result<Tensor> {
        let v: Vec<f64> = (0..l).map(f).collect();
        Ok(Tensor::from_vec(v, (1, 1, 1, l, 1), dev)?.to_dtype(dt)?)
    };
    let w_l = per_level(&|i| levels.shapes[i].1 as f64)?;
    let h_l = per_level(&|i| levels.shapes[i].0 as f64)?;
    let (w_max, h_max) = ((&w_l - 1.0)?, (&h_l - 1.0)?);
    let i64_of = |v: Vec<i64>, shape: &[usize]| Tensor::from_vec(v, shape, dev);
    let w_i = i64_of(
        levels.shapes.iter().map(|&(_, w)| w as i64).collect(),
        &[1, 1, 1, l, 1],
    )?;
    let start_i = i64_of(
        levels.starts.iter().map(|&s| s as i64).collect(),
        &[1, 1, 1, l, 1],
    )?;
    let batch_i = i64_of((0..b).map(|i| (i * s) as i64).collect(), &[b, 1, 1, 1, 1])?;
    let head_i = i64_of((0..m).map(|i| i as i64).collect(), &[1, 1, m, 1, 1])?;
    let heads_i = Tensor::new(m as i64, dev)?;
    // Position of the level's first row, per (b, level): (b·S + start_l).
    let base = batch_i.broadcast_add(&start_i)?;

    let loc_x = sampling_locations.narrow(5, 0, 1)?.squeeze(5)?;
    let loc_y = sampling_locations.narrow(5, 1, 1)?.squeeze(5)?;
    let x = (loc_x.broadcast_mul(&w_l)? - 0.5)?;
    let y = (loc_y.broadcast_mul(&h_l)? - 0.5)?;
    let (x0, y0) = (x.floor()?.detach(), y.floor()?.detach());
    let (fx, fy) = ((&x - &x0)?, (&y - &y0)?);
    let (gx, gy) = (fx.affine(-1.0, 1.0)?, fy.affine(-1.0, 1.0)?);

    let mut rows = Vec::with_capacity(4);
    let mut weights = Vec::with_capacity(4);
    for (dy, wy) in [(0.0, &gy), (1.0, &fy)] {
        for (dx, wx) in [(0.0, &gx), (1.0, &fx)] {
            let cx = (&x0 + dx)?;
            let cy = (&y0 + dy)?;
            let valid = cx
                .ge(0.0)?
                .mul(&cx.broadcast_le(&w_max)?)?
                .mul(&cy.ge(0.0)?)?
                .mul(&cy.broadcast_le(&h_max)?)?
                .to_dtype(dt)?;
            let cx = cx
                .maximum(0.0)?
                .broadcast_minimum(&w_max)?
                .to_dtype(DType::I64)?;
            let cy = cy
                .maximum(0.0)?
                .broadcast_minimum(&h_max)?
                .to_dtype(DType::I64)?;
            let pos = cy.broadcast_mul(&w_i)?.add(&cx)?.broadcast_add(&base)?;
            rows.push(pos.broadcast_mul(&heads_i)?.broadcast_add(&head_i)?);
            weights.push(wx.mul(wy)?.mul(&valid)?.mul(attention_weights)?);
        }
    }
    let corners = l * p * 4;
    let rows = Tensor::stack(&rows, 5)?.flatten_all()?;
    let weights = Tensor::stack(&weights, 5)?.reshape((b * lq * m, 1, corners))?;
    let table = value.contiguous()?.reshape((b * s * m, dh))?;
    let gathered = table
        .index_select(&rows, 0)?
        .reshape((b * lq * m, corners, dh))?;
    Ok(weights.matmul(&gathered)?.reshape((b, lq, m * dh))?)
}
