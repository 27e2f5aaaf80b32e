//! The parameter update both step engines ([`crate::engine`]'s threads and devices) apply
//! to a step's summed gradients.

use candle_core::backprop::GradStore;

use crate::config::TrainConfig;
use crate::error::Result;
use crate::optim::{AdamW, StepStats};
use crate::phases::lr_of;
use crate::precision::unscale;

/// The AdamW step of 0-based `step` on the summed `grads`: unscaled first when the loss
/// was scaled (f16), and skipped when they overflowed; clipped by `cfg.clip_max_norm`.
pub(crate) fn optimizer_step(
    cfg: &TrainConfig,
    optim: &mut AdamW,
    grads: &mut GradStore,
    step: u64,
    loss_scale: f64,
) -> Result<StepStats> {
    if cfg.dtype.scales_loss() && !unscale(grads, optim.params(), loss_scale)? {
        return Ok(StepStats::skipped());
    }
    let clip = (cfg.clip_max_norm > 0.0).then_some(cfg.clip_max_norm);
    optim.step(grads, |name| lr_of(cfg, step, name), clip)
}
