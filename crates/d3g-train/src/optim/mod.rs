//! AdamW over the `Var`s of a `VarMap`, with learning-rate groups by name prefix, gradient
//! clipping by global norm, and a state that saves to safetensors + JSON.
//!
//! Follows `torch.optim.AdamW` (decoupled weight decay, bias-corrected moments, one step
//! count per parameter so a parameter that starts training late — the graph head in phase
//! 2 — gets its own bias correction). Buffers that never receive gradients (batch-norm
//! running statistics) are left alone.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use candle_core::{backprop::GradStore, DType, Device, Storage, Tensor, Var};
use candle_nn::VarMap;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::error::{Result, TrainError};

/// Hyper-parameters of AdamW (PyTorch names and defaults, DETR's weight decay).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct AdamWConfig {
    /// First-moment decay.
    pub beta1: f64,
    /// Second-moment decay.
    pub beta2: f64,
    /// Denominator guard.
    pub eps: f64,
    /// Decoupled weight decay (applied as `p *= 1 - lr * wd`).
    pub weight_decay: f64,
}

impl AdamWConfig {
    /// DETR's setting: betas (0.9, 0.999), eps 1e-8, weight decay 1e-4.
    pub fn detr() -> Self {
        Self {
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: 1e-4,
        }
    }
}

/// Learning-rate multipliers by parameter-name prefix: the first matching prefix wins,
/// names matching none get `default_mult`. A multiplier of 0 freezes the parameter.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ParamGroups {
    /// `(prefix, multiplier)` pairs, tried in order.
    pub groups: Vec<(String, f64)>,
    /// Multiplier of the names no prefix matches.
    pub default_mult: f64,
}

impl ParamGroups {
    /// The multiplier of parameter `name`.
    pub fn mult(&self, name: &str) -> f64 {
        self.groups
            .iter()
            .find(|(prefix, _)| name.starts_with(prefix.as_str()))
            .map_or(self.default_mult, |(_, mult)| *mult)
    }
}

/// Whether a `VarMap` entry is a trainable parameter (not a batch-norm buffer).
pub fn is_trainable(name: &str) -> bool {
    !(name.ends_with("running_mean")
        || name.ends_with("running_var")
        || name.ends_with("num_batches_tracked"))
}

struct Moments {
    exp_avg: Tensor,
    exp_avg_sq: Tensor,
    step: u64,
}

/// The scalars of one parameter's AdamW update.
#[derive(Debug, Clone, Copy)]
struct Coeffs {
    clip: f64,
    beta1: f64,
    beta2: f64,
    eps: f64,
    /// `lr / (1 - beta1^t)`.
    lr_bc1: f64,
    /// `1 / (1 - beta2^t)`.
    inv_bc2: f64,
    /// `1 - lr · weight_decay`.
    decay: f64,
}

/// `[param, exp_avg, exp_avg_sq]` after one AdamW step of `param` with gradient `grad`.
///
/// On the CPU in f32 this is one pass over the four buffers ([`update_f32`]) instead of a
/// dozen tensor ops (each a pass and an allocation: ~13 % of a training step, run while
/// the replicas' threads wait); elsewhere the same maths in tensor ops. Both round alike.
fn update(param: &Tensor, grad: &Tensor, m: &Moments, k: &Coeffs) -> Result<[Tensor; 3]> {
    let tensors = [param, grad, &m.exp_avg, &m.exp_avg_sq];
    if !tensors.iter().all(|t| t.dtype() == DType::F32) {
        return update_ops(param, grad, m, k);
    }
    // CPU and contiguous, else the tensor ops.
    let guards: Vec<_> = tensors.iter().map(|t| t.storage_and_layout()).collect();
    let mut slices = Vec::with_capacity(4);
    for (storage, layout) in &guards {
        let (Storage::Cpu(cpu), Some((a, b))) = (&**storage, layout.contiguous_offsets()) else {
            return update_ops(param, grad, m, k);
        };
        slices.push(&cpu.as_slice::<f32>()?[a..b]);
    }
    let [p, g, ea, eas] = [slices[0], slices[1], slices[2], slices[3]];
    let (p, ea, eas) = update_f32(p, g, ea, eas, k);
    drop(guards);
    let (shape, dev) = (param.shape(), param.device());
    Ok([
        Tensor::from_vec(p, shape, dev)?,
        Tensor::from_vec(ea, shape, dev)?,
        Tensor::from_vec(eas, shape, dev)?,
    ])
}

/// The update in tensor ops (any device and dtype).
fn update_ops(param: &Tensor, grad: &Tensor, m: &Moments, k: &Coeffs) -> Result<[Tensor; 3]> {
    let grad = if k.clip != 1.0 {
        grad.affine(k.clip, 0.0)?
    } else {
        grad.clone()
    };
    let exp_avg = ((&m.exp_avg * k.beta1)? + (&grad * (1.0 - k.beta1))?)?;
    let exp_avg_sq = ((&m.exp_avg_sq * k.beta2)? + (grad.sqr()? * (1.0 - k.beta2))?)?;
    let denom = ((&exp_avg_sq * k.inv_bc2)?.sqrt()? + k.eps)?;
    let update = ((&exp_avg / denom)? * k.lr_bc1)?;
    let decayed = (param * k.decay)?;
    Ok([(decayed - update)?, exp_avg, exp_avg_sq])
}

/// [`update_ops`] in one pass over f32 slices, operation for operation as candle computes
/// it (`t * c` is `t·c + 0`, `t + c` is `t·1 + c`, all in f32), so the results are
/// bit-identical.
fn update_f32(
    p: &[f32],
    g: &[f32],
    ea: &[f32],
    eas: &[f32],
    k: &Coeffs,
) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let f = |x: f64| x as f32;
    let (clip, b1, ob1, b2, ob2) = (
        f(k.clip),
        f(k.beta1),
        f(1.0 - k.beta1),
        f(k.beta2),
        f(1.0 - k.beta2),
    );
    let (inv_bc2, eps, lr_bc1, decay) = (f(k.inv_bc2), f(k.eps), f(k.lr_bc1), f(k.decay));
    let clipped = k.clip != 1.0;
    let n = p.len().min(g.len()).min(ea.len()).min(eas.len());
    let (mut p_new, mut ea_new, mut eas_new) = (
        Vec::with_capacity(n),
        Vec::with_capacity(n),
        Vec::with_capacity(n),
    );
    // Written through the spare capacity in one zipped loop (no per-element capacity check),
    // which the compiler vectorises, square roots and divisions included; `push` kept it
    // scalar, ~7 % of a `cpu_small` training step.
    let outs = p_new.spare_capacity_mut()[..n]
        .iter_mut()
        .zip(&mut ea_new.spare_capacity_mut()[..n])
        .zip(&mut eas_new.spare_capacity_mut()[..n]);
    let ins = p[..n].iter().zip(&g[..n]).zip(&ea[..n]).zip(&eas[..n]);
    for (((po, mo), vo), (((&pi, &gi), &ea), &eas)) in outs.zip(ins) {
        let gi = if clipped { gi * clip + 0.0 } else { gi };
        let m = (ea * b1 + 0.0) + (gi * ob1 + 0.0);
        let v = (eas * b2 + 0.0) + ((gi * gi) * ob2 + 0.0);
        let denom = (v * inv_bc2 + 0.0).sqrt() * 1.0 + eps;
        let update = (m / denom) * lr_bc1 + 0.0;
        po.write((pi * decay + 0.0) - update);
        mo.write(m);
        vo.write(v);
    }
    // SAFETY: the loop above wrote the first `n` values of each vector.
    unsafe {
        p_new.set_len(n);
        ea_new.set_len(n);
        eas_new.set_len(n);
    }
    (p_new, ea_new, eas_new)
}

/// The sum of the squares of a tensor's values, in f64: one pass over a contiguous f32
/// CPU tensor, tensor ops otherwise (other devices and dtypes).
fn squares_of(t: &Tensor) -> Result<f64> {
    if t.dtype() == DType::F32 {
        let (storage, layout) = t.storage_and_layout();
        if let (Storage::Cpu(cpu), Some((a, b))) = (&*storage, layout.contiguous_offsets()) {
            return Ok(sum_of_squares(&cpu.as_slice::<f32>()?[a..b]));
        }
    }
    let t = t.to_dtype(DType::F64)?;
    Ok(t.sqr()?.sum_all()?.to_scalar::<f64>()?)
}

/// `Σ xᵢ²` in f64, over eight interleaved partial sums added in a fixed order at the end:
/// vectorisable without reassociating anything, so every instruction set gives the same
/// bits.
pub(crate) fn sum_of_squares(x: &[f32]) -> f64 {
    const LANES: usize = 8;
    let mut lanes = [0f64; LANES];
    let chunks = x.chunks_exact(LANES);
    let tail = chunks.remainder();
    for chunk in chunks {
        for (acc, &v) in lanes.iter_mut().zip(chunk) {
            let v = f64::from(v);
            *acc += v * v;
        }
    }
    for (acc, &v) in lanes.iter_mut().zip(tail) {
        let v = f64::from(v);
        *acc += v * v;
    }
    lanes.iter().sum()
}

/// What one optimizer step did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepStats {
    /// Global L2 norm of the gradients before clipping.
    pub grad_norm: f64,
    /// Number of parameters that were updated.
    pub updated: usize,
    /// The step was skipped: its (loss-scaled f16) gradients overflowed.
    pub skipped: bool,
}

impl StepStats {
    /// The statistics of a skipped step.
    pub fn skipped() -> Self {
        Self {
            grad_norm: f64::INFINITY,
            updated: 0,
            skipped: true,
        }
    }
}

/// An optimizer state on the host (see [`AdamW::host_state`]): per parameter, the first
/// and second moments and the step count.
#[derive(Debug, Clone)]
pub struct HostState(BTreeMap<String, (Tensor, Tensor, u64)>);

/// AdamW over a fixed, name-sorted list of parameters.
pub struct AdamW {
    cfg: AdamWConfig,
    params: Vec<(String, Var)>,
    state: BTreeMap<String, Moments>,
}

impl AdamW {
    /// Collects the trainable variables of `varmap` (sorted by name, so the order and hence
    /// every floating-point reduction is reproducible).
    pub fn new(varmap: &VarMap, cfg: AdamWConfig) -> Self {
        let data = varmap.data().lock().expect("VarMap lock poisoned");
        let mut params: Vec<(String, Var)> = data
            .iter()
            .filter(|(name, _)| is_trainable(name))
            .map(|(name, var)| (name.clone(), var.clone()))
            .collect();
        params.sort_by(|a, b| a.0.cmp(&b.0));
        Self {
            cfg,
            params,
            state: BTreeMap::new(),
        }
    }

    /// The parameters this optimizer updates.
    pub fn params(&self) -> &[(String, Var)] {
        &self.params
    }

    /// Global L2 norm of the gradients present in `grads` for our parameters: each
    /// gradient's sum of squares in f64 (`sum_of_squares` on the CPU, tensor ops
    /// elsewhere), added in parameter order.
    pub fn grad_norm(&self, grads: &GradStore) -> Result<f64> {
        let mut sum = 0f64;
        for (_, var) in &self.params {
            if let Some(g) = grads.get(var.as_tensor()) {
                sum += squares_of(g)?;
            }
        }
        Ok(sum.sqrt())
    }

    /// One AdamW step. `lr_of(name)` gives each parameter's learning rate (0 = frozen);
    /// with `max_norm`, gradients are scaled so their global norm is at most `max_norm`
    /// (as `torch.nn.utils.clip_grad_norm_`). A non-finite gradient norm is an error and
    /// leaves the parameters untouched.
    pub fn step(
        &mut self,
        grads: &GradStore,
        lr_of: impl Fn(&str) -> f64,
        max_norm: Option<f64>,
    ) -> Result<StepStats> {
        let grad_norm = self.grad_norm(grads)?;
        if !grad_norm.is_finite() {
            return Err(TrainError::Diverged {
                what: "gradient norm",
                value: grad_norm,
            });
        }
        let clip = match max_norm {
            Some(max) if max > 0.0 && grad_norm > max => max / (grad_norm + 1e-6),
            _ => 1.0,
        };
        let AdamWConfig {
            beta1,
            beta2,
            eps,
            weight_decay,
        } = self.cfg;
        // Each parameter's update is independent: computed side by side, applied in order.
        let mut jobs = Vec::new();
        for (name, var) in &self.params {
            let lr = lr_of(name);
            let Some(grad) = grads.get(var.as_tensor()) else {
                continue;
            };
            if lr == 0.0 {
                continue;
            }
            let moments = match self.state.remove(name) {
                Some(m) => m,
                None => Moments {
                    exp_avg: var.as_tensor().zeros_like()?,
                    exp_avg_sq: var.as_tensor().zeros_like()?,
                    step: 0,
                },
            };
            let step = moments.step + 1;
            let coeffs = Coeffs {
                clip,
                beta1,
                beta2,
                eps,
                lr_bc1: lr / (1.0 - beta1.powi(step as i32)),
                inv_bc2: 1.0 / (1.0 - beta2.powi(step as i32)),
                decay: 1.0 - lr * weight_decay,
            };
            jobs.push((name, var, grad, moments, step, coeffs));
        }
        let results: Vec<Result<[Tensor; 3]>> = jobs
            .par_iter()
            .map(|(_, var, grad, m, _, k)| update(var.as_tensor(), grad, m, k))
            .collect();
        let updated = jobs.len();
        for ((name, var, _, _, step, _), result) in jobs.into_iter().zip(results) {
            let [param, exp_avg, exp_avg_sq] = result?;
            var.set(&param)?;
            self.state.insert(
                name.clone(),
                Moments {
                    exp_avg,
                    exp_avg_sq,
                    step,
                },
            );
        }
        Ok(StepStats {
            grad_norm,
            updated,
            skipped: false,
        })
    }

    /// Per-parameter step counts (for the checkpoint JSON).
    pub fn step_counts(&self) -> BTreeMap<String, u64> {
        self.state
            .iter()
            .map(|(k, m)| (k.clone(), m.step))
            .collect()
    }

    /// The moments and step counts, copied to the host: what a data-parallel worker on
    /// another device starts from.
    pub fn host_state(&self) -> Result<HostState> {
        let mut out = BTreeMap::new();
        for (name, m) in &self.state {
            let host = |t: &Tensor| t.to_device(&Device::Cpu);
            out.insert(
                name.clone(),
                (host(&m.exp_avg)?, host(&m.exp_avg_sq)?, m.step),
            );
        }
        Ok(HostState(out))
    }

    /// Replaces the state with `state` (from [`AdamW::host_state`] of an optimizer over
    /// the same parameters), on the parameters' devices.
    pub fn set_host_state(&mut self, state: &HostState) -> Result<()> {
        let vars: HashMap<&str, &Var> = self.params.iter().map(|(n, v)| (n.as_str(), v)).collect();
        let mut out = BTreeMap::new();
        for (name, (exp_avg, exp_avg_sq, step)) in &state.0 {
            let var = vars.get(name.as_str()).ok_or_else(|| {
                TrainError::Batch(format!("optimizer state for unknown parameter {name}"))
            })?;
            out.insert(
                name.clone(),
                Moments {
                    exp_avg: exp_avg.to_device(var.device())?,
                    exp_avg_sq: exp_avg_sq.to_device(var.device())?,
                    step: *step,
                },
            );
        }
        self.state = out;
        Ok(())
    }

    /// Writes the moment tensors to `path` (safetensors, atomically): keys
    /// `<param>.exp_avg` and `<param>.exp_avg_sq`.
    pub fn save_moments(&self, path: &Path) -> Result<()> {
        let mut tensors: BTreeMap<String, Tensor> = BTreeMap::new();
        for (name, m) in &self.state {
            tensors.insert(format!("{name}.exp_avg"), m.exp_avg.clone());
            tensors.insert(format!("{name}.exp_avg_sq"), m.exp_avg_sq.clone());
        }
        Ok(d3g_model::weights::save_tensors(&tensors, path)?)
    }

    /// Restores the state written by [`AdamW::save_moments`] and [`AdamW::step_counts`].
    /// Every parameter with a step count must have both moments with its shape.
    pub fn load_state(&mut self, path: &Path, steps: &BTreeMap<String, u64>) -> Result<()> {
        let problem = |text: String| TrainError::OptimizerState {
            path: path.to_path_buf(),
            problem: text,
        };
        let mut tensors = candle_core::safetensors::load(path, &Device::Cpu)
            .map_err(|e| problem(format!("not a readable optimizer state: {e}")))?;
        let shapes: HashMap<&str, &Var> =
            self.params.iter().map(|(n, v)| (n.as_str(), v)).collect();
        let mut state = BTreeMap::new();
        for (name, &step) in steps {
            let Some(var) = shapes.get(name.as_str()) else {
                return Err(problem(format!(
                    "optimizer state for unknown parameter {name}"
                )));
            };
            let mut take = |suffix: &str| -> Result<Tensor> {
                let key = format!("{name}.{suffix}");
                let t = tensors
                    .remove(&key)
                    .ok_or_else(|| problem(format!("missing tensor {key}")))?;
                if t.shape() != var.shape() {
                    return Err(problem(format!(
                        "{key} has shape {:?}, parameter has {:?}",
                        t.dims(),
                        var.dims()
                    )));
                }
                Ok(t.to_device(var.device())?)
            };
            let exp_avg = take("exp_avg")?;
            let exp_avg_sq = take("exp_avg_sq")?;
            state.insert(
                name.clone(),
                Moments {
                    exp_avg,
                    exp_avg_sq,
                    step,
                },
            );
        }
        self.state = state;
        Ok(())
    }
}

#[cfg(test)]
mod tests;
