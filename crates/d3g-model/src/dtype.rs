//! Half-precision helpers of the layers: which dtypes are half precision, and running a
//! reduction in f32 for them (as PyTorch's autocast does for softmax and the norms).

use candle_core::{DType, Result, Tensor};

/// Whether `dtype` is a half-precision type that computes its reductions in f32.
pub fn is_half(dtype: DType) -> bool {
    matches!(dtype, DType::BF16 | DType::F16)
}

/// `f(x)` in f32 when `x` is half precision, cast back to `x`'s dtype; `f(x)` otherwise.
pub fn in_f32(x: &Tensor, f: impl FnOnce(&Tensor) -> Result<Tensor>) -> Result<Tensor> {
    if is_half(x.dtype()) {
        f(&x.to_dtype(DType::F32)?)?.to_dtype(x.dtype())
    } else {
        f(x)
    }
}
