//! Differentiable building blocks shared by the layers: those that candle 0.11 gets wrong
//! for training, and dropout.
//!
//! `candle_nn::ops::softmax_last_dim`, `candle_nn::ops::layer_norm` and the
//! `candle_nn::LayerNorm` module dispatch to fused kernels without a backward pass: the
//! gradient silently stops there. Everything in this crate uses the functions below instead
//! (and [`LayerNorm`](crate::layer_norm::LayerNorm) as the layer); they are written with
//! plain tensor ops, so autograd sees through them. [`dropout`] is the one train-mode switch
//! of every dropout in the model.

use candle_core::{DType, Result, Tensor, D};

/// Softmax over `dim`, differentiable: `exp(x - max) / sum(exp(x - max))` (in f32 for
/// half-precision inputs, cast back).
pub fn softmax(x: &Tensor, dim: D) -> Result<Tensor> {
    crate::dtype::in_f32(x, |x| {
        let max = x.max_keepdim(dim)?.detach();
        let e = x.broadcast_sub(&max)?.exp()?;
        let s = e.sum_keepdim(dim)?;
        e.broadcast_div(&s)
    })
}

/// Layer normalisation over the last dimension, differentiable.
///
/// `y = (x - mean) / sqrt(var + eps) * weight + bias`, with the biased variance as PyTorch
/// (in f32 for half-precision inputs, cast back).
pub fn layer_norm(x: &Tensor, weight: &Tensor, bias: &Tensor, eps: f64) -> Result<Tensor> {
    crate::dtype::in_f32(x, |x| {
        let mean = x.mean_keepdim(D::Minus1)?;
        let centered = x.broadcast_sub(&mean)?;
        let var = centered.sqr()?.mean_keepdim(D::Minus1)?;
        let normed = centered.broadcast_div(&(var + eps)?.sqrt()?)?;
        let (weight, bias) = (weight.to_dtype(x.dtype())?, bias.to_dtype(x.dtype())?);
        normed.broadcast_mul(&weight)?.broadcast_add(&bias)
    })
}

/// `torch.nn.Dropout(p)`: in training (`train`) each value is zeroed with probability `p`
/// and the rest scaled by `1 / (1 − p)`; otherwise, or with `p = 0`, `x` as it is.
pub fn dropout(x: &Tensor, p: f32, train: bool) -> Result<Tensor> {
    if train && p > 0.0 {
        candle_nn::ops::dropout(x, p)
    } else {
        Ok(x.clone())
    }
}

/// Numerically stable `log(sigmoid(x))`, differentiable: `min(x, 0) - log(1 + exp(-|x|))`.
pub fn log_sigmoid(x: &Tensor) -> Result<Tensor> {
    let neg_abs = x.abs()?.neg()?;
    let softplus = (neg_abs.exp()? + 1.0)?.log()?;
    x.minimum(&x.zeros_like()?)? - softplus
}

/// Casts to f32 if needed (helper for tests and I/O).
pub fn to_f32(x: &Tensor) -> Result<Tensor> {
    if x.dtype() == DType::F32 {
        Ok(x.clone())
    } else {
        x.to_dtype(DType::F32)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    #[test]
    fn softmax_matches_candle_and_has_gradient() -> Result<()> {
        let dev = Device::Cpu;
        let x = Var::from_slice(&[1.0f32, 2.0, 3.0, -1.0, 0.5, 0.0], (2, 3), &dev)?;
        let ours = softmax(x.as_tensor(), D::Minus1)?;
        let fused = candle_nn::ops::softmax_last_dim(x.as_tensor())?;
        let diff = (ours.clone() - fused)?
            .abs()?
            .max_all()?
            .to_scalar::<f32>()?;
        assert!(diff < 1e-6);
        let w = Tensor::new(&[[1.0f32, 0.0, 2.0], [0.0, 3.0, 1.0]], &dev)?;
        let grads = (ours * w)?.sum_all()?.backward()?;
        let g = grads.get(x.as_tensor()).expect("gradient reaches x");
        assert!(g.abs()?.sum_all()?.to_scalar::<f32>()? > 1e-3);
        Ok(())
    }

    #[test]
    fn layer_norm_matches_candle_and_has_gradient() -> Result<()> {
        let dev = Device::Cpu;
        let x = Var::from_slice(&[1.0f32, 2.0, 4.0, -1.0, 0.5, 0.0], (2, 3), &dev)?;
        let w = Tensor::new(&[1.5f32, 0.5, 1.0], &dev)?;
        let b = Tensor::new(&[0.1f32, 0.0, -0.2], &dev)?;
        let ours = layer_norm(x.as_tensor(), &w, &b, 1e-5)?;
        let fused = candle_nn::ops::layer_norm(x.as_tensor(), &w, &b, 1e-5)?;
        let diff = (ours.clone() - fused)?
            .abs()?
            .max_all()?
            .to_scalar::<f32>()?;
        assert!(diff < 1e-5, "{diff}");
        let m = Tensor::new(&[[1.0f32, 0.0, 2.0], [0.0, 3.0, 1.0]], &dev)?;
        let grads = (ours * m)?.sum_all()?.backward()?;
        let g = grads.get(x.as_tensor()).expect("gradient reaches x");
        assert!(g.abs()?.sum_all()?.to_scalar::<f32>()? > 1e-3);
        Ok(())
    }

    #[test]
    fn log_sigmoid_is_stable() -> Result<()> {
        let dev = Device::Cpu;
        let x = Tensor::new(&[-100f32, 0.0, 100.0], &dev)?;
        let y = log_sigmoid(&x)?.to_vec1::<f32>()?;
        assert!((y[0] + 100.0).abs() < 1e-4);
        assert!((y[1] - 0.5f32.ln()).abs() < 1e-6);
        assert!(y[2].abs() < 1e-6);
        Ok(())
    }
}
