//! Where a run's steps are computed: threads over one set of weights on the CPU
//! ([`Replicas`]), or one worker per device, each with its own weights ([`DataParallel`]).
//! Both take the same step for the same configuration (see `data_parallel`).

use candle_core::Device;
use candle_nn::VarMap;
use d3g_data::dataset::Sample;
use d3g_loss::SetCriterion;
use d3g_model::d3g::D3g;

use crate::config::TrainConfig;
use crate::data_parallel::DataParallel;
use crate::error::Result;
use crate::optim::{AdamW, StepStats};
use crate::precision::compute_model;
use crate::replicas::Replicas;
use crate::share::{ShareSpec, StepLoss};
use crate::update::optimizer_step;

/// The step engine of a run.
pub enum Engine {
    /// Threads over the one model's weights (the CPU).
    Threads(Replicas),
    /// One worker per device, each with its own weights (boxed: it is large, and made once
    /// per run).
    Devices(Box<DataParallel>),
}

impl Engine {
    /// The replicas for no device or the CPU alone; otherwise workers on `devices`,
    /// starting from the values of `varmap` and `optim` (the run's model and optimizer,
    /// on `devices[0]`).
    pub fn new(
        cfg: &TrainConfig,
        devices: &[Device],
        varmap: &VarMap,
        optim: &AdamW,
    ) -> Result<Self> {
        let cpu = [Device::Cpu];
        let used = if devices.is_empty() {
            &cpu[..]
        } else {
            devices
        };
        for device in used {
            cfg.dtype.check_device(device)?;
        }
        Ok(match devices {
            [] => Self::Threads(Replicas::new(cfg.workers)?),
            [d] if d.is_cpu() => Self::Threads(Replicas::new(cfg.workers)?),
            devices => Self::Devices(Box::new(DataParallel::new(cfg, devices, varmap, optim)?)),
        })
    }

    /// One optimizer step (0-based `step`, of `phase`) of `model` (its master weights
    /// `varmap`) / `optim` on `samples`, the loss scaled by `loss_scale` (f16; 1 otherwise).
    /// A step whose scaled gradients overflow is skipped ([`StepStats::skipped`]).
    #[allow(clippy::too_many_arguments)]
    pub fn step(
        &mut self,
        cfg: &TrainConfig,
        (model, varmap): (&D3g, &VarMap),
        optim: &mut AdamW,
        criterion: &SetCriterion,
        samples: Vec<Sample>,
        (step, phase): (u64, u8),
        loss_scale: f64,
    ) -> Result<(StepLoss, StepStats)> {
        match self {
            Self::Threads(replicas) => {
                let spec = ShareSpec::new(cfg, step, phase, loss_scale);
                let compute = compute_model(cfg.dtype, model, varmap)?;
                let model = compute.as_ref().unwrap_or(model);
                let params = optim.params();
                let mut g = replicas.gradients(model, criterion, &samples, spec, params)?;
                let stats = optimizer_step(cfg, optim, &mut g.grads, step, loss_scale)?;
                Ok((g.loss, stats))
            }
            Self::Devices(dp) => dp.step(
                (model, varmap),
                optim,
                criterion,
                samples,
                (step, phase),
                loss_scale,
            ),
        }
    }
}
