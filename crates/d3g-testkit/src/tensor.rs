//! Helpers on candle tensors (the `candle` feature).

use candle_core::{DType, Tensor};

/// `max |a − b|` over every element, computed in the tensors' dtype and on their device,
/// returned as f64. Panics when the shapes differ or an operation fails, as a test should.
pub fn max_abs_diff(a: &Tensor, b: &Tensor) -> f64 {
    assert_eq!(
        a.dims(),
        b.dims(),
        "max_abs_diff of tensors of different shapes"
    );
    (a - b)
        .and_then(|d| d.abs())
        .and_then(|d| d.flatten_all())
        .and_then(|d| d.max(0))
        .and_then(|d| d.to_dtype(DType::F64))
        .and_then(|d| d.to_scalar::<f64>())
        .unwrap_or_else(|e| panic!("max_abs_diff: {e}"))
}
