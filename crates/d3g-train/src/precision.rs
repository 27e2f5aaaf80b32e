//! Mixed-precision training (`--dtype`): f32 master weights and optimizer state, the
//! forward and backward passes in bf16 or f16, the loss in f32.
//!
//! Every step builds a compute copy of the model over the master weights
//! (`d3g_model::precision::compute_copy`); its gradients land on the f32 masters, where
//! AdamW works. f16 has too few exponent bits for small gradients, so its loss is scaled
//! before the backward pass and the gradients unscaled after it, with PyTorch `GradScaler`'s
//! dynamic rule: a step whose gradients overflow (or whose loss does) is skipped and halves
//! the scale; every [`GROWTH_INTERVAL`] good steps in a row double it. An overflow at scale
//! 1 is no longer a matter of scale: the run stops as diverged. The scaler's state is part
//! of the checkpoint, so a resumed run scales as the uninterrupted one.

use candle_core::backprop::GradStore;
use candle_core::{DType, Device, Var};
use candle_nn::VarMap;
use d3g_model::d3g::D3g;
use d3g_model::precision::compute_copy;
use serde::{Deserialize, Serialize};

use crate::error::{Result, TrainError};

/// First loss scale of an f16 run (PyTorch's `GradScaler` default, 2¹⁶).
pub const INITIAL_SCALE: f64 = 65536.0;
/// Good steps in a row after which the scale doubles (PyTorch: 2000).
pub const GROWTH_INTERVAL: u64 = 2000;

/// The dtype of the forward and backward passes.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ComputeDtype {
    /// Everything in f32 (the default).
    #[default]
    F32,
    /// bfloat16 compute (GPUs only: candle's CPU matmul has no bf16 kernel); no loss
    /// scaling, bf16 has f32's exponent range.
    Bf16,
    /// float16 compute with dynamic loss scaling.
    F16,
}

impl ComputeDtype {
    /// The candle dtype.
    pub fn dtype(self) -> DType {
        match self {
            Self::F32 => DType::F32,
            Self::Bf16 => DType::BF16,
            Self::F16 => DType::F16,
        }
    }

    /// Whether training in this dtype scales the loss.
    pub fn scales_loss(self) -> bool {
        self == Self::F16
    }

    /// Refuses a dtype that `device` cannot train in.
    pub fn check_device(self, device: &Device) -> Result<()> {
        if self == Self::Bf16 && device.is_cpu() {
            return Err(TrainError::Config(
                "dtype bf16 needs a GPU: candle's CPU matrix product has no bf16 kernel (use f16 or f32 on the CPU)"
                    .into(),
            ));
        }
        Ok(())
    }
}

/// The dynamic loss scale of an f16 run.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LossScaler {
    /// The factor the loss is multiplied by before the backward pass.
    pub scale: f64,
    /// Good steps since the scale last changed.
    pub good_steps: u64,
}

impl Default for LossScaler {
    fn default() -> Self {
        Self {
            scale: INITIAL_SCALE,
            good_steps: 0,
        }
    }
}

impl LossScaler {
    /// After a step: a skipped one (its gradients overflowed) halves the scale; the
    /// [`GROWTH_INTERVAL`]-th good one in a row doubles it.
    pub fn update(&mut self, skipped: bool) {
        if skipped {
            self.scale = (self.scale / 2.0).max(1.0);
            self.good_steps = 0;
        } else {
            self.good_steps += 1;
            if self.good_steps >= GROWTH_INTERVAL {
                self.scale *= 2.0;
                self.good_steps = 0;
            }
        }
    }
}

/// The model a step computes with: `None` for f32 (the model itself), else a compute copy
/// of `model` over the master weights `varmap`.
pub fn compute_model(dtype: ComputeDtype, model: &D3g, varmap: &VarMap) -> Result<Option<D3g>> {
    if dtype == ComputeDtype::F32 {
        return Ok(None);
    }
    let copy = compute_copy(model.config(), varmap, dtype.dtype(), model.device())?;
    Ok(Some(copy))
}

/// Divides the gradients of `params` by `scale` in place; `false` when any of them is not
/// finite (the step must be skipped).
pub fn unscale(grads: &mut GradStore, params: &[(String, Var)], scale: f64) -> Result<bool> {
    let mut finite = true;
    for (_, var) in params {
        let Some(g) = grads.remove(var.as_tensor()) else {
            continue;
        };
        let g = if scale == 1.0 {
            g
        } else {
            g.affine(1.0 / scale, 0.0)?
        };
        if finite {
            let sum = g
                .abs()?
                .sum_all()?
                .to_dtype(DType::F64)?
                .to_scalar::<f64>()?;
            finite = sum.is_finite();
        }
        grads.insert(var.as_tensor(), g);
    }
    Ok(finite)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_scale_halves_on_overflow_and_doubles_after_a_run_of_good_steps() {
        let mut s = LossScaler::default();
        s.update(true);
        assert_eq!(s.scale, INITIAL_SCALE / 2.0);
        for _ in 0..GROWTH_INTERVAL - 1 {
            s.update(false);
        }
        assert_eq!(s.scale, INITIAL_SCALE / 2.0);
        s.update(false);
        assert_eq!((s.scale, s.good_steps), (INITIAL_SCALE, 0));
        let mut low = LossScaler {
            scale: 1.0,
            good_steps: 0,
        };
        low.update(true);
        assert_eq!(low.scale, 1.0, "the scale never drops below 1");
    }

    #[test]
    fn unscale_divides_and_flags_overflow() -> Result<()> {
        let dev = Device::Cpu;
        let a = Var::new(&[1f32, 2.0], &dev)?;
        let b = Var::new(&[3f32], &dev)?;
        let params = vec![("a".to_string(), a.clone()), ("b".to_string(), b.clone())];
        let loss = ((a.as_tensor().sum_all()? + b.as_tensor().sum_all()?)? * 8.0)?;
        let mut grads = loss.backward()?;
        assert!(unscale(&mut grads, &params, 8.0)?);
        let ga = grads.get(a.as_tensor()).unwrap().to_vec1::<f32>()?;
        assert_eq!(ga, vec![1.0, 1.0]);
        let loss = (b.as_tensor().sum_all()? * f64::from(f32::MAX))?.affine(4.0, 0.0)?;
        let mut grads = loss.backward()?;
        assert!(
            !unscale(&mut grads, &params, 2.0)?,
            "an infinite gradient is flagged"
        );
        Ok(())
    }

    #[test]
    fn bf16_is_refused_on_the_cpu() {
        assert!(ComputeDtype::Bf16.check_device(&Device::Cpu).is_err());
        assert!(ComputeDtype::F16.check_device(&Device::Cpu).is_ok());
        let json = serde_json::to_string(&ComputeDtype::Bf16).unwrap();
        assert_eq!(json, "\"bf16\"");
    }
}
