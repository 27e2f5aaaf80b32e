//! Differentiable, numerically stable log-softmax and binary cross-entropy with logits.
//!
//! candle 0.11's fused `candle_nn::ops::softmax_last_dim` / `log_softmax` paths drop
//! gradients; these are written with plain tensor ops so autograd sees through them
//! (proved by the finite-difference tests in `tests/d3g_loss/gradients.rs`).

use candle_core::{Result, Tensor, D};

/// `log_softmax(x)` over the last dimension: `x − m − log Σ exp(x − m)` with `m = max(x)`.
///
/// `m` is detached: the result does not depend on it mathematically, so the gradient is
/// exact and the exponentials never overflow.
pub fn log_softmax_last_dim(x: &Tensor) -> Result<Tensor> {
    let max = x.max_keepdim(D::Minus1)?.detach();
    let shifted = x.broadcast_sub(&max)?;
    let lse = shifted.exp()?.sum_keepdim(D::Minus1)?.log()?;
    shifted.broadcast_sub(&lse)
}

/// Element-wise `BCEWithLogits(x, y) = −[y·log σ(x) + (1 − y)·log σ(−x)]`, computed as
/// `max(x, 0) − x·y + log(1 + exp(−|x|))` (PyTorch's stable form; no reduction).
pub fn binary_cross_entropy_with_logits(x: &Tensor, y: &Tensor) -> Result<Tensor> {
    softplus(x)? - (x * y)?
}

/// [`binary_cross_entropy_with_logits`] with the positive term weighted by `pos_weight`
/// (PyTorch's `pos_weight`): `−[w·y·log σ(x) + (1 − y)·log σ(−x)]`, computed as
/// `(1 − y)·x + (1 + (w − 1)·y)·(log(1 + exp(−|x|)) + max(−x, 0))`. `w = 1` is the plain
/// loss.
pub fn binary_cross_entropy_with_logits_weighted(
    x: &Tensor,
    y: &Tensor,
    pos_weight: f64,
) -> Result<Tensor> {
    if pos_weight == 1.0 {
        return binary_cross_entropy_with_logits(x, y);
    }
    let log_weight = y.affine(pos_weight - 1.0, 1.0)?;
    (y.affine(-1.0, 1.0)? * x)? + (log_weight * softplus(&x.neg()?)?)?
}

/// `softplus(x) = log(1 + exp(x)) = max(x, 0) + log(1 + exp(−|x|))`, stable, with the exact
/// gradient `σ(x)` everywhere.
///
/// `max(x, 0)` and `|x|` are written as `m·x` and `(2m − 1)·x` with the detached mask
/// `m = [x ≥ 0]`, so that both pieces take the same side at `x = 0`: candle's own `maximum`
/// splits a tie's gradient in halves while `abs` takes the positive side, which would give
/// 0 instead of `σ(0) = 1/2` there. The values are those of `max` and `abs`, bit for bit.
fn softplus(x: &Tensor) -> Result<Tensor> {
    let m = x.ge(0.0)?.to_dtype(x.dtype())?;
    let abs = (x * m.affine(2.0, -1.0)?)?;
    (x * m)? + (abs.neg()?.exp()? + 1.0)?.log()?
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn log_softmax_hand_computed_and_stable() -> Result<()> {
        // log_softmax([0, ln 3]) = [ln(1/4), ln(3/4)]; huge logits stay finite.
        let x = Tensor::from_slice(&[0.0f64, 3f64.ln(), 1000.0, 0.0], (2, 2), &Device::Cpu)?;
        let v = log_softmax_last_dim(&x)?.to_vec2::<f64>()?;
        assert!((v[0][0] - 0.25f64.ln()).abs() < 1e-12 && (v[0][1] - 0.75f64.ln()).abs() < 1e-12);
        assert!(v[1][0].abs() < 1e-12 && (v[1][1] + 1000.0).abs() < 1e-9);
        Ok(())
    }

    #[test]
    fn weighted_bce_matches_definition_and_is_stable() -> Result<()> {
        let dev = Device::Cpu;
        let xs = [-3.0f64, -0.5, 0.0, 0.7, 4.0];
        let ys = [0.0f64, 1.0, 1.0, 0.0, 0.3];
        let x = Tensor::from_slice(&xs, 5, &dev)?;
        let y = Tensor::from_slice(&ys, 5, &dev)?;
        for w in [1.0, 2.5, 0.4] {
            let got = binary_cross_entropy_with_logits_weighted(&x, &y, w)?.to_vec1::<f64>()?;
            for k in 0..5 {
                let s = 1.0 / (1.0 + (-xs[k]).exp());
                let want = -(w * ys[k] * s.ln() + (1.0 - ys[k]) * (1.0 - s).ln());
                assert!(
                    (got[k] - want).abs() < 1e-12,
                    "w {w}, {k}: {} vs {want}",
                    got[k]
                );
            }
        }
        let big = Tensor::from_slice(&[800.0f32, -800.0], 2, &dev)?;
        let ys = Tensor::from_slice(&[0.0f32, 1.0], 2, &dev)?;
        let v = binary_cross_entropy_with_logits_weighted(&big, &ys, 3.0)?.to_vec1::<f32>()?;
        assert!(
            (v[0] - 800.0).abs() < 1e-3 && (v[1] - 2400.0).abs() < 1e-2,
            "{v:?}"
        );
        Ok(())
    }

    #[test]
    fn bce_gradient_is_sigmoid_minus_target_at_zero_too() -> Result<()> {
        // d/dx BCE(x, y) = σ(x) − y; at x = 0 that is 1/2 − y (and w·(σ − 1)·y + (1 − y)·σ
        // with pos_weight w).
        let dev = Device::Cpu;
        let x = candle_core::Var::from_slice(&[0.0f64, 0.0, 0.0, 1.5, -2.0], 5, &dev)?;
        let y = Tensor::from_slice(&[0.0f64, 1.0, 0.25, 1.0, 0.0], 5, &dev)?;
        for w in [1.0, 3.0] {
            let loss = binary_cross_entropy_with_logits_weighted(x.as_tensor(), &y, w)?;
            let grads = loss.sum_all()?.backward()?;
            let g = grads.get(x.as_tensor()).unwrap().to_vec1::<f64>()?;
            let (xs, ys) = (x.as_tensor().to_vec1::<f64>()?, y.to_vec1::<f64>()?);
            for k in 0..5 {
                let s = 1.0 / (1.0 + (-xs[k]).exp());
                let want = w * (s - 1.0) * ys[k] + (1.0 - ys[k]) * s;
                assert!(
                    (g[k] - want).abs() < 1e-12,
                    "w {w}, {k}: {} vs {want}",
                    g[k]
                );
            }
        }
        Ok(())
    }

    #[test]
    fn bce_matches_definition_and_is_stable() -> Result<()> {
        let dev = Device::Cpu;
        let xs = [-3.0f64, -0.5, 0.0, 0.7, 4.0];
        let ys = [0.0f64, 1.0, 1.0, 0.0, 0.3];
        let x = Tensor::from_slice(&xs, 5, &dev)?;
        let y = Tensor::from_slice(&ys, 5, &dev)?;
        let got = binary_cross_entropy_with_logits(&x, &y)?.to_vec1::<f64>()?;
        for k in 0..5 {
            let s = 1.0 / (1.0 + (-xs[k]).exp());
            let want = -(ys[k] * s.ln() + (1.0 - ys[k]) * (1.0 - s).ln());
            assert!((got[k] - want).abs() < 1e-12, "{k}: {} vs {want}", got[k]);
        }
        let big = Tensor::from_slice(&[800.0f32, -800.0], 2, &dev)?;
        let ones = Tensor::from_slice(&[0.0f32, 1.0], 2, &dev)?;
        let v = binary_cross_entropy_with_logits(&big, &ones)?.to_vec1::<f32>()?;
        assert!(
            (v[0] - 800.0).abs() < 1e-3 && (v[1] - 800.0).abs() < 1e-3,
            "{v:?}"
        );
        Ok(())
    }
}
