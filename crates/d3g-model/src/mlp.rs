//! Linear layers with PyTorch's initialisations and DETR's `MLP` (box head).
//!
//! Upstream: facebookresearch/detr `models/detr.py::MLP` — `num_layers` linear layers
//! `input_dim → hidden_dim → … → output_dim` with ReLU between them, stored as
//! `layers.{0,1,…}` so `bbox_embed.layers.0.weight` loads without renaming.

use candle_core::{Module, Result, Tensor};
use candle_nn::{Init, VarBuilder};

use crate::fused;

/// `nn.Linear`: `y = x·Wᵀ + b`, computed by the fused CPU op ([`fused::linear`]: one gemm
/// with the bias, a backward without broadcast reductions) and by plain candle ops on
/// other devices.
#[derive(Debug, Clone)]
pub struct Linear {
    weight: Tensor,
    bias: Option<Tensor>,
}

impl Linear {
    /// `weight` `(out, in)`, `bias` `(out)`.
    pub fn new(weight: Tensor, bias: Option<Tensor>) -> Self {
        Self { weight, bias }
    }

    /// The weight `(out, in)`.
    pub fn weight(&self) -> &Tensor {
        &self.weight
    }

    /// The bias, if any.
    pub fn bias(&self) -> Option<&Tensor> {
        self.bias.as_ref()
    }

    /// `relu(self(x))`, fused.
    pub fn forward_relu(&self, x: &Tensor) -> Result<Tensor> {
        fused::linear(x, &self.weight, self.bias.as_ref(), None, true)
    }

    /// `residual + self(x)`, fused.
    pub fn forward_residual(&self, x: &Tensor, residual: &Tensor) -> Result<Tensor> {
        fused::linear(x, &self.weight, self.bias.as_ref(), Some(residual), false)
    }
}

impl Module for Linear {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        fused::linear(x, &self.weight, self.bias.as_ref(), None, false)
    }
}

/// `nn.Linear(in_dim, out_dim)` with PyTorch's default initialisation
/// (weight and bias uniform in `±1/sqrt(in_dim)`).
pub fn linear(in_dim: usize, out_dim: usize, vb: VarBuilder) -> Result<Linear> {
    linear_with(in_dim, out_dim, true, vb)
}

/// [`linear`], with a bias only if `bias` (`nn.Linear(in_dim, out_dim, bias=bias)`).
pub fn linear_with(in_dim: usize, out_dim: usize, bias: bool, vb: VarBuilder) -> Result<Linear> {
    let bound = 1.0 / (in_dim.max(1) as f64).sqrt();
    let init = Init::Uniform {
        lo: -bound,
        up: bound,
    };
    let weight = vb.get_with_hints((out_dim, in_dim), "weight", init)?;
    let bias = bias
        .then(|| vb.get_with_hints(out_dim, "bias", init))
        .transpose()?;
    Ok(Linear::new(weight, bias))
}

/// Xavier-uniform bound `sqrt(6 / (fan_in + fan_out))` (DETR's transformer `_reset_parameters`).
pub fn xavier(fan_in: usize, fan_out: usize) -> Init {
    let a = (6.0 / (fan_in + fan_out) as f64).sqrt();
    Init::Uniform { lo: -a, up: a }
}

/// `nn.Linear` whose weight DETR re-initialises with xavier-uniform (bias keeps torch's default).
pub fn linear_xavier(in_dim: usize, out_dim: usize, vb: VarBuilder) -> Result<Linear> {
    let weight = vb.get_with_hints((out_dim, in_dim), "weight", xavier(in_dim, out_dim))?;
    let bound = 1.0 / (in_dim as f64).sqrt();
    let bias = vb.get_with_hints(
        out_dim,
        "bias",
        Init::Uniform {
            lo: -bound,
            up: bound,
        },
    )?;
    Ok(Linear::new(weight, Some(bias)))
}

/// DETR's `MLP`: a stack of linear layers with ReLU on all but the last.
#[derive(Debug, Clone)]
pub struct Mlp {
    layers: Vec<Linear>,
}

impl Mlp {
    /// Builds `num_layers` linear layers under `vb.pp("layers")`.
    pub fn new(
        input_dim: usize,
        hidden_dim: usize,
        output_dim: usize,
        num_layers: usize,
        vb: VarBuilder,
    ) -> Result<Self> {
        if num_layers == 0 {
            candle_core::bail!("Mlp needs at least one layer");
        }
        let vb = vb.pp("layers");
        let layers = (0..num_layers)
            .map(|i| {
                let n = if i == 0 { input_dim } else { hidden_dim };
                let k = if i + 1 == num_layers {
                    output_dim
                } else {
                    hidden_dim
                };
                linear(n, k, vb.pp(i))
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Self { layers })
    }

    /// Number of linear layers.
    pub fn num_layers(&self) -> usize {
        self.layers.len()
    }
}

impl Module for Mlp {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mut x = x.clone();
        for (i, layer) in self.layers.iter().enumerate() {
            x = layer.forward(&x)?;
            if i + 1 < self.layers.len() {
                x = x.relu()?;
            }
        }
        Ok(x)
    }
}
