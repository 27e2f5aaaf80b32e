//! `torch.nn.LayerNorm` as a layer: its parameters, and the fused CPU op that computes it
//! (differentiable, unlike `candle_nn::LayerNorm`; see [`crate::ops`]).

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

/// `torch.nn.LayerNorm` with parameters `weight` and `bias`, differentiable.
#[derive(Debug, Clone)]
pub struct LayerNorm {
    weight: Tensor,
    bias: Tensor,
    eps: f64,
}

impl LayerNorm {
    /// Loads `weight` (init 1) and `bias` (init 0) of size `dim` under `vb`.
    pub fn new(dim: usize, eps: f64, vb: VarBuilder) -> Result<Self> {
        let weight = vb.get_with_hints(dim, "weight", candle_nn::Init::Const(1.0))?;
        let bias = vb.get_with_hints(dim, "bias", candle_nn::Init::Const(0.0))?;
        Ok(Self { weight, bias, eps })
    }
}

impl Module for LayerNorm {
    /// The fused CPU op ([`crate::fused::layer_norm`]), which falls back to
    /// [`crate::ops::layer_norm`] elsewhere.
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        crate::fused::layer_norm(x, &self.weight, &self.bias, self.eps)
    }
}
