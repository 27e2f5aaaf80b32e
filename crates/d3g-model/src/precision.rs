//! Mixed precision: a compute copy of a model whose weights are its f32 master weights cast
//! to bf16 or f16.
//!
//! [`compute_copy`] builds the model again over the same `VarMap`, each parameter read as
//! `master.to_dtype(dtype)`: a node of candle's graph, so a backward pass through the copy
//! leaves its gradients on the f32 masters, where the optimizer works. Batch-norm running
//! statistics are not cast: the copy holds the masters themselves, so its training forward
//! pass moves them as the f32 model's would. Build a copy for every step: it reads the
//! weights' values when it is built.
//!
//! Inside the copy the matrix products and convolutions run in `dtype`; softmax, layer norm
//! and batch norm compute in f32 and cast back (as PyTorch's autocast), and the CPU's fused
//! kernels, which are f32 / f64 only, give way to candle's ops.

use candle_core::{DType, Device, Result as CResult, Shape, Tensor};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::{VarBuilder, VarMap};

use crate::config::D3gConfig;
use crate::d3g::D3g;
use crate::Result;

/// Buffers that stay the masters' own tensors in a compute copy (batch-norm statistics).
fn is_running_stat(name: &str) -> bool {
    name.ends_with(".running_mean")
        || name.ends_with(".running_var")
        || name.ends_with(".num_batches_tracked")
}

/// The backend of a compute copy: every variable of a `VarMap`, cast.
struct Cast {
    vars: VarMap,
}

impl SimpleBackend for Cast {
    fn get(
        &self,
        shape: Shape,
        name: &str,
        _: candle_nn::Init,
        dtype: DType,
        dev: &Device,
    ) -> CResult<Tensor> {
        let data = self.vars.data().lock().map_err(|_| {
            candle_core::Error::Msg("the model's variable map lock is poisoned".into())
        })?;
        let Some(var) = data.get(name) else {
            candle_core::bail!("compute copy: the master weights have no variable {name}");
        };
        let master = var.as_tensor();
        if master.shape() != &shape {
            candle_core::bail!(
                "compute copy: {name} has shape {:?}, the model expects {shape:?}",
                master.dims()
            );
        }
        let master = master.to_device(dev)?;
        if is_running_stat(name) {
            Ok(master)
        } else {
            master.to_dtype(dtype)
        }
    }

    fn get_unchecked(&self, name: &str, dtype: DType, dev: &Device) -> CResult<Tensor> {
        let data = self.vars.data().lock().map_err(|_| {
            candle_core::Error::Msg("the model's variable map lock is poisoned".into())
        })?;
        match data.get(name) {
            Some(var) => var.as_tensor().to_device(dev)?.to_dtype(dtype),
            None => candle_core::bail!("compute copy: the master weights have no variable {name}"),
        }
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.vars
            .data()
            .lock()
            .is_ok_and(|data| data.contains_key(name))
    }
}

/// The model of `cfg` over the master weights in `vars` (on `device`), each parameter cast
/// to `dtype` (see the module docs). With `dtype` f32 it is the model itself, sharing every
/// tensor with `vars`.
pub fn compute_copy(cfg: &D3gConfig, vars: &VarMap, dtype: DType, device: &Device) -> Result<D3g> {
    let backend: Box<dyn SimpleBackend> = Box::new(Cast { vars: vars.clone() });
    D3g::new(
        cfg,
        VarBuilder::from_backend(backend, dtype, device.clone()),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_copy_casts_parameters_and_keeps_the_running_statistics() -> Result<()> {
        let cfg = D3gConfig::tiny();
        let vars = VarMap::new();
        let dev = Device::Cpu;
        D3g::new(&cfg, VarBuilder::from_varmap(&vars, DType::F32, &dev))?;
        let copy = compute_copy(&cfg, &vars, DType::F16, &dev)?;
        let x = Tensor::randn(0f32, 1.0, (2, 3, 64, 64), &dev)?.to_dtype(DType::F16)?;
        let before: Vec<(String, Vec<f32>)> = running_means(&vars)?;
        let out = copy.forward(&x, crate::d3g::ForwardOptions::training())?;
        assert_eq!(out.detr.pred_logits.dtype(), DType::F16);
        let after = running_means(&vars)?;
        assert_eq!(before.len(), after.len());
        assert!(!before.is_empty());
        assert!(
            before.iter().zip(&after).any(|(a, b)| a.1 != b.1),
            "a training forward pass of the copy moves the masters' running statistics"
        );
        // Gradients of the copy's loss reach the f32 masters.
        let loss = out
            .detr
            .pred_logits
            .to_dtype(DType::F32)?
            .sqr()?
            .mean_all()?;
        let grads = loss.backward()?;
        let data = vars.data().lock().unwrap();
        let w = data["class_embed.weight"].as_tensor();
        let g = grads.get(w).expect("the master class head gets a gradient");
        assert_eq!(g.dtype(), DType::F32);
        Ok(())
    }

    fn running_means(vars: &VarMap) -> Result<Vec<(String, Vec<f32>)>> {
        let data = vars.data().lock().unwrap();
        let mut out: Vec<(String, Vec<f32>)> = data
            .iter()
            .filter(|(k, _)| k.ends_with("running_mean"))
            .map(|(k, v)| Ok((k.clone(), v.as_tensor().to_vec1::<f32>()?)))
            .collect::<CResult<_>>()?;
        out.sort_by(|a, b| a.0.cmp(&b.0));
        Ok(out)
    }
}
