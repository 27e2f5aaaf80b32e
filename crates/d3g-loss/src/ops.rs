//! Differentiable, numerically stable log-softmax, binary cross-entropy with logits and the
//! sigmoid focal loss.
//!
//! candle 0.11's fused `candle_nn::ops::softmax_last_dim` / `log_softmax` paths drop
//! gradients; these are written with plain tensor ops (and `candle_nn::ops::sigmoid`, whose
//! backward is implemented) so autograd sees through them (proved by the finite-difference
//! tests in `tests/d3g_loss/gradients.rs`).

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

/// Element-wise sigmoid focal loss (Lin et al. 2017), torchvision's
/// `ops.sigmoid_focal_loss(x, t, alpha, gamma, reduction="none")` and Deformable DETR's
/// `sigmoid_focal_loss` before its reduction:
///
/// `p = σ(x)`, `ce = BCEWithLogits(x, t)`, `p_t = p·t + (1 − p)(1 − t)`,
/// `α_t = α·t + (1 − α)(1 − t)`, `loss = α_t · ce · (1 − p_t)^γ`.
///
/// `ce` is the stable form of [`binary_cross_entropy_with_logits`], so large logits stay
/// finite. `(1 − p_t)^γ` is a product for integral `γ ≤ 8` (exact, and its gradient is
/// finite where `1 − p_t = 0`), 1 for `γ = 0`, and otherwise `powf` of `1 − p_t` clamped to
/// the smallest normal `f32` (for `γ < 1` the derivative of `u^γ` is unbounded at 0).
pub fn sigmoid_focal_loss(x: &Tensor, t: &Tensor, alpha: f64, gamma: f64) -> Result<Tensor> {
    let p = candle_nn::ops::sigmoid(x)?;
    let ce = binary_cross_entropy_with_logits(x, t)?;
    let one_minus_t = t.affine(-1.0, 1.0)?;
    let p_t = ((&p * t)? + (p.affine(-1.0, 1.0)? * &one_minus_t)?)?;
    let modulating = pow_nonnegative(&p_t.affine(-1.0, 1.0)?, gamma)?;
    let alpha_t = (t.affine(alpha, 0.0)? + one_minus_t.affine(1.0 - alpha, 0.0)?)?;
    (alpha_t * ce)? * modulating
}

/// `u^gamma` of a non-negative `u`, with finite gradients (see [`sigmoid_focal_loss`]).
fn pow_nonnegative(u: &Tensor, gamma: f64) -> Result<Tensor> {
    if gamma == 0.0 {
        return u.ones_like();
    }
    if gamma.fract() == 0.0 && gamma <= 8.0 {
        let mut acc = u.clone();
        for _ in 1..gamma as usize {
            acc = (acc * u)?;
        }
        return Ok(acc);
    }
    u.maximum(f64::from(f32::MIN_POSITIVE))?.powf(gamma)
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
    fn focal_matches_definition_for_every_gamma_and_is_stable() -> Result<()> {
        let dev = Device::Cpu;
        let xs = [-3.0f64, -0.5, 0.0, 0.7, 4.0, 2.0];
        let ts = [0.0f64, 1.0, 1.0, 0.0, 1.0, 0.0];
        let x = Tensor::from_slice(&xs, 6, &dev)?;
        let t = Tensor::from_slice(&ts, 6, &dev)?;
        for (alpha, gamma) in [(0.25, 2.0), (0.5, 0.0), (1.0, 1.0), (0.0, 3.0), (0.3, 1.5)] {
            let got = sigmoid_focal_loss(&x, &t, alpha, gamma)?.to_vec1::<f64>()?;
            for k in 0..6 {
                let p = 1.0 / (1.0 + (-xs[k]).exp());
                let (pt, at) = if ts[k] == 1.0 {
                    (p, alpha)
                } else {
                    (1.0 - p, 1.0 - alpha)
                };
                let want = -at * (1.0 - pt).powf(gamma) * pt.ln();
                assert!(
                    (got[k] - want).abs() < 1e-12,
                    "α {alpha} γ {gamma}, {k}: {} vs {want}",
                    got[k]
                );
            }
        }
        // Saturated logits: finite values (≈ α_t·|x| for the wrong side, 0 for the right
        // side) and finite gradients, also for a fractional γ below 1.
        let x = candle_core::Var::from_slice(&[90.0f32, -90.0, 90.0, -90.0], 4, &dev)?;
        let t = Tensor::from_slice(&[0.0f32, 1.0, 1.0, 0.0], 4, &dev)?;
        for gamma in [2.0, 0.5] {
            let loss = sigmoid_focal_loss(x.as_tensor(), &t, 0.25, gamma)?;
            let v = loss.to_vec1::<f32>()?;
            assert!((v[0] - 0.75 * 90.0).abs() < 1e-3 && (v[1] - 0.25 * 90.0).abs() < 1e-3);
            assert!(v[2] == 0.0 && v[3] == 0.0, "{v:?}");
            let grad = loss.sum_all()?.backward()?;
            let g = grad.get(x.as_tensor()).unwrap().to_vec1::<f32>()?;
            assert!(g.iter().all(|v| v.is_finite()), "γ {gamma}: {g:?}");
        }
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
