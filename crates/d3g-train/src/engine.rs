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
use crate::phases::lr_of;
use crate::replicas::{Replicas, ShareSpec, StepLoss};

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
        Ok(match devices {
            [] => Self::Threads(Replicas::new(cfg.workers)?),
            [d] if d.is_cpu() => Self::Threads(Replicas::new(cfg.workers)?),
            devices => Self::Devices(Box::new(DataParallel::new(cfg, devices, varmap, optim)?)),
        })
    }

    /// One optimizer step (0-based `step`, of `phase`) of `model` / `optim` on `samples`.
    #[allow(clippy::too_many_arguments)]
    pub fn step(
        &mut self,
        cfg: &TrainConfig,
        model: &D3g,
        optim: &mut AdamW,
        criterion: &SetCriterion,
        samples: Vec<Sample>,
        step: u64,
        phase: u8,
    ) -> Result<(StepLoss, StepStats)> {
        match self {
            Self::Threads(replicas) => {
                let spec = ShareSpec::new(cfg, step, phase);
                let params = optim.params();
                let g = replicas.gradients(model, criterion, &samples, spec, params)?;
                let clip = (cfg.clip_max_norm > 0.0).then_some(cfg.clip_max_norm);
                let stats = optim.step(&g.grads, |name| lr_of(cfg, step, name), clip)?;
                Ok((g.loss, stats))
            }
            Self::Devices(dp) => dp.step(model, optim, criterion, samples, step, phase),
        }
    }
}
