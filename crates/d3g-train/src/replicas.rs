//! Data-parallel gradients on one machine: the batch is split into `workers` shares, each
//! share's forward pass, loss and backward pass run on their own thread (with their own
//! rayon pool for the matrix kernels) over the same weights, and the gradients and loss
//! terms are averaged, weighted by share size.
//!
//! Why: on the 2-core machine a `cpu_small` step takes as long with 2 kernel threads as
//! with 1 (the small matrices of a batch of 8 do not split well), while two single-threaded
//! replicas run side by side at full speed (`docs/benchmarks.md`, "Training step").
//!
//! Semantics are those of unsynchronised multi-GPU DETR training: each share's loss is
//! normalised by its own number of boxes, batch norm uses each share's statistics, and only
//! the first replica moves the running statistics (so they do not depend on thread timing).
//! With one worker everything runs on the calling thread, exactly as before. The result is
//! deterministic for a given worker count: each replica computes alone, and the shares are
//! combined in a fixed order.

use candle_core::backprop::GradStore;
use candle_core::Var;
use d3g_data::dataset::Sample;
use d3g_loss::SetCriterion;
use d3g_model::batch_norm::without_running_stats;
use d3g_model::d3g::D3g;

use crate::error::{Result, TrainError};
use crate::share::{combine_losses, share_gradients, split, ShareSpec, StepGradients, StepLoss};

/// The replicas of a data-parallel step: one thread pool per worker.
pub struct Replicas {
    pools: Vec<rayon::ThreadPool>,
}

impl Replicas {
    /// `workers` replicas (at least 1); the matrix-kernel threads (candle's count:
    /// `RAYON_NUM_THREADS`, else the physical cores) are divided among them, at least one
    /// each.
    pub fn new(workers: usize) -> Result<Self> {
        let workers = workers.max(1);
        if workers == 1 {
            return Ok(Self { pools: Vec::new() });
        }
        let per_worker = (candle_core::utils::get_num_threads() / workers).max(1);
        let pools = (0..workers)
            .map(|i| {
                rayon::ThreadPoolBuilder::new()
                    .num_threads(per_worker)
                    .thread_name(move |t| format!("d3g-replica{i}-{t}"))
                    .build()
                    .map_err(TrainError::ThreadPool)
            })
            .collect::<Result<_>>()?;
        Ok(Self { pools })
    }

    /// Number of replicas.
    pub fn workers(&self) -> usize {
        self.pools.len().max(1)
    }

    /// Loss and averaged gradients of `samples` (all of side `spec.size`) for the
    /// parameters `params`.
    pub fn gradients(
        &self,
        model: &D3g,
        criterion: &SetCriterion,
        samples: &[Sample],
        spec: ShareSpec,
        params: &[(String, Var)],
    ) -> Result<StepGradients> {
        let shares = split(samples, self.workers());
        if shares.len() <= 1 {
            return share_gradients(model, criterion, samples, spec);
        }
        let results: Vec<Result<StepGradients>> = std::thread::scope(|scope| {
            let handles: Vec<_> = shares
                .iter()
                .zip(&self.pools)
                .enumerate()
                .map(|(i, (share, pool))| {
                    scope.spawn(move || {
                        pool.install(|| {
                            let run = || share_gradients(model, criterion, share, spec);
                            if i == 0 {
                                run()
                            } else {
                                without_running_stats(run)
                            }
                        })
                    })
                })
                .collect();
            handles
                .into_iter()
                .map(|h| {
                    h.join()
                        .unwrap_or_else(|_| Err(TrainError::ReplicaPanicked))
                })
                .collect()
        });
        let n = samples.len() as f64;
        let weights: Vec<f64> = shares.iter().map(|s| s.len() as f64 / n).collect();
        let results = results.into_iter().collect::<Result<Vec<_>>>()?;
        combine(results, &weights, params)
    }
}

/// Share-size weighted mean of the replicas' losses, terms and gradients.
fn combine(
    results: Vec<StepGradients>,
    weights: &[f64],
    params: &[(String, Var)],
) -> Result<StepGradients> {
    let losses: Vec<_> = results
        .iter()
        .map(|r| (r.loss.total, r.loss.terms.clone()))
        .collect();
    let (total, terms) = combine_losses(&losses, weights);
    let mut grads = GradStore::default();
    for (_, var) in params {
        let mut sum = None;
        for (r, &w) in results.iter().zip(weights) {
            if let Some(g) = r.grads.get(var.as_tensor()) {
                let g = g.affine(w, 0.0)?;
                sum = Some(match sum {
                    None => g,
                    Some(s) => (s + g)?,
                });
            }
        }
        if let Some(g) = sum {
            grads.insert(var.as_tensor(), g);
        }
    }
    Ok(StepGradients {
        loss: StepLoss { total, terms },
        grads,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::TrainConfig;
    use crate::init::seeded_var_builder;
    use crate::phases::criterion;
    use crate::share::tests::sample;
    use candle_core::{DType, Device};
    use candle_nn::VarMap;

    /// Two replicas give the share-size weighted mean of what each share gives alone, with
    /// denoising queries too.
    #[test]
    fn replica_gradients_are_the_weighted_mean_of_the_shares() -> Result<()> {
        let plain = TrainConfig::preset("tiny")?;
        let mut denoising = plain.clone();
        denoising.model.detr.denoising = Some(d3g_model::config::DenoisingConfig::dn_detr(2));
        for cfg in [plain, denoising] {
            weighted_mean_of_shares(&cfg)?;
        }
        Ok(())
    }

    fn weighted_mean_of_shares(cfg: &TrainConfig) -> Result<()> {
        let size = cfg.model.detr.image_size;
        let varmap = VarMap::new();
        let model = D3g::new(&cfg.model, seeded_var_builder(&varmap, 3, &Device::Cpu))?;
        let params = crate::optim::AdamW::new(&varmap, crate::optim::AdamWConfig::detr())
            .params()
            .to_vec();
        let crit = criterion(cfg, 2)?;
        let samples: Vec<Sample> = (0..3).map(|i| sample(i, size)).collect();

        let spec = ShareSpec {
            size,
            with_graph: true,
            noise_seed: 0,
            dtype: DType::F32,
            loss_scale: 1.0,
        };
        let both = Replicas::new(2)?.gradients(&model, &crit, &samples, spec, &params)?;
        let first = share_gradients(&model, &crit, &samples[..2], spec)?;
        let second = share_gradients(&model, &crit, &samples[2..], spec)?;
        let (w0, w1) = (2.0 / 3.0, 1.0 / 3.0);

        let dn_terms = both.loss.term("loss_ce_dn").is_some();
        assert_eq!(dn_terms, cfg.model.detr.denoising.is_some());
        let want = f64::from(first.loss.total) * w0 + f64::from(second.loss.total) * w1;
        assert!((f64::from(both.loss.total) - want).abs() < 1e-4 * want.abs().max(1.0));
        let mut compared = 0;
        for (name, var) in &params {
            let (Some(a), Some(b)) = (
                first.grads.get(var.as_tensor()),
                second.grads.get(var.as_tensor()),
            ) else {
                continue;
            };
            let want = ((a * w0)? + (b * w1)?)?;
            let got = both
                .grads
                .get(var.as_tensor())
                .unwrap_or_else(|| panic!("{name}: no combined gradient"));
            let err = d3g_testkit::tensor::max_abs_diff(got, &want) as f32;
            let scale = want.abs()?.max_all()?.to_scalar::<f32>()?.max(1e-6);
            assert!(err <= 1e-5 * scale.max(1.0), "{name}: off by {err}");
            compared += 1;
        }
        assert!(compared > 20, "only {compared} parameters had gradients");
        // Graph-head parameters take part in phase 2.
        assert!(
            params
                .iter()
                .any(|(n, v)| n.starts_with("graph_embed.")
                    && both.grads.get(v.as_tensor()).is_some())
        );
        Ok(())
    }
}
