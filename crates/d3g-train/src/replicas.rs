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
use candle_core::{DType, Tensor, Var};
use d3g_data::dataset::Sample;
use d3g_loss::{EncoderTokens, LayerPrediction, SetCriterion};
use d3g_model::batch_norm::without_running_stats;
use d3g_model::d3g::{D3g, ForwardOptions};
use d3g_model::graph_head::blocked_by_logits;

use crate::data::{collate, denoising_queries};
use crate::error::{Result, TrainError};

/// The loss of one optimizer step.
#[derive(Debug, Clone, PartialEq)]
pub struct StepLoss {
    /// Weighted total loss (share-size weighted mean).
    pub total: f32,
    /// Every unweighted loss term (share-size weighted mean).
    pub terms: Vec<(String, f32)>,
}

/// Loss and gradients of one optimizer step.
pub struct StepGradients {
    /// The loss.
    pub loss: StepLoss,
    /// Averaged gradients of the parameters.
    pub grads: GradStore,
}

impl StepLoss {
    /// The value of the term `name`, if it was computed (as `LossOutput::term`).
    pub fn term(&self, name: &str) -> Option<f32> {
        self.terms.iter().find(|(k, _)| k == name).map(|&(_, v)| v)
    }
}

/// What every share of one step is computed with.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ShareSpec {
    /// Side of the (square) input images.
    pub size: usize,
    /// Whether the graph head runs (phase 2).
    pub with_graph: bool,
    /// Seed of the step's denoising noise (each image's noise is drawn from this and its
    /// id, [`crate::data::denoising_queries`]); unused without `model.detr.denoising`.
    pub noise_seed: u64,
    /// The dtype the model computes in (its compute copy's, `crate::precision`).
    pub dtype: DType,
    /// Factor of the loss before the backward pass (f16 loss scaling; 1 otherwise). The
    /// gradients come back scaled; the reported loss does not.
    pub loss_scale: f64,
}

impl ShareSpec {
    /// The spec of 0-based `step`, in `phase`, of a run with `cfg`, at `loss_scale`.
    pub fn new(cfg: &crate::config::TrainConfig, step: u64, phase: u8, loss_scale: f64) -> Self {
        Self {
            size: cfg.model.detr.image_size,
            with_graph: phase == 2,
            noise_seed: crate::data::noise_seed(cfg.seed, step),
            dtype: cfg.dtype.dtype(),
            loss_scale,
        }
    }
}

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

/// `samples` in `workers` contiguous shares of nearly equal size (none empty).
pub(crate) fn split(samples: &[Sample], workers: usize) -> Vec<&[Sample]> {
    let w = workers.min(samples.len()).max(1);
    let (base, extra) = (samples.len() / w, samples.len() % w);
    let mut out = Vec::with_capacity(w);
    let mut start = 0;
    for i in 0..w {
        let len = base + usize::from(i < extra);
        out.push(&samples[start..start + len]);
        start += len;
    }
    out
}

/// Share-size weighted mean of the shares' total losses and loss terms (in share order),
/// each given as `(total, terms)`.
pub(crate) fn combine_losses(
    shares: &[(f32, Vec<(String, f32)>)],
    weights: &[f64],
) -> (f32, Vec<(String, f32)>) {
    let total = shares
        .iter()
        .zip(weights)
        .map(|((t, _), &w)| f64::from(*t) * w)
        .sum::<f64>() as f32;
    let mut terms: Vec<(String, f32)> = Vec::new();
    let Some((_, first)) = shares.first() else {
        return (total, terms);
    };
    for (name, _) in first {
        let mut v = 0f64;
        for ((_, share_terms), &w) in shares.iter().zip(weights) {
            // A term missing from a share (it has no objects of that kind) counts as 0.
            let term = share_terms.iter().find(|(k, _)| k == name).map(|&(_, v)| v);
            v += f64::from(term.unwrap_or(0.0)) * w;
        }
        terms.push((name.clone(), v as f32));
    }
    (total, terms)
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

/// A decoder layer's `(logits, boxes)` as the criterion takes it.
fn nodes((logits, boxes): &(Tensor, Tensor)) -> LayerPrediction<'_> {
    LayerPrediction::nodes(logits, boxes)
}

/// Forward, loss and backward of one share on the current thread, on the model's device.
pub(crate) fn share_gradients(
    model: &D3g,
    criterion: &SetCriterion,
    samples: &[Sample],
    spec: ShareSpec,
) -> Result<StepGradients> {
    let batch = collate(samples, spec.size, model.device())?;
    let images = batch.images.to_dtype(spec.dtype)?;
    let detr_cfg = &model.config().detr;
    let denoising = match &detr_cfg.denoising {
        Some(dn) => Some(denoising_queries(
            dn,
            samples,
            spec,
            (detr_cfg.num_classes, detr_cfg.num_queries),
            model.device(),
        )?),
        None => None,
    };
    // A share without objects has nothing to denoise.
    let denoising = denoising.filter(|dn| !dn.is_empty());
    let out = match &denoising {
        Some(dn) => model.forward_denoising(&images, spec.with_graph, dn)?,
        None => model.forward(
            &images,
            ForwardOptions {
                graph: spec.with_graph,
                train: true,
            },
        )?,
    };
    // The loss is taken in f32 whatever the model computes in.
    let out = out.to_dtype(DType::F32)?;
    let detr = &out.detr;
    let graphs = match &out.graph_logits {
        Some(g) => (0..g.dim(0)?)
            .map(|l| blocked_by_logits(&g.get(l)?))
            .collect::<std::result::Result<Vec<_>, d3g_model::ModelError>>()?,
        None => Vec::new(),
    };
    let mut layers: Vec<LayerPrediction> = detr.aux_outputs.iter().map(nodes).collect();
    layers.push(LayerPrediction::nodes(&detr.pred_logits, &detr.pred_boxes));
    for (layer, graph) in layers.iter_mut().zip(&graphs) {
        layer.blocked_by_logits = Some(graph);
    }
    // The encoder terms supervise the selected proposals, or every token's.
    let enc = match criterion.config().encoder.tokens {
        EncoderTokens::Selected => detr.enc_outputs.as_ref(),
        EncoderTokens::All => detr.enc_proposals.as_ref(),
    };
    let enc = enc.map(nodes);
    let mut loss = criterion.loss(&layers, enc, &batch.targets)?;
    if let Some(dn) = &denoising {
        let dn_layers: Vec<LayerPrediction> = detr.denoising.iter().map(nodes).collect();
        let dn_loss = criterion.denoising_loss(&dn_layers, &dn.assignment(), &batch.targets)?;
        loss.total = (loss.total + dn_loss.total)?;
        loss.terms.extend(dn_loss.terms);
    }
    let total = loss.total.to_scalar::<f32>()?;
    // With loss scaling, a non-finite loss (an f16 overflow in the forward pass) gives
    // non-finite gradients, and the step is skipped (`crate::precision::unscale`).
    if !total.is_finite() && spec.loss_scale == 1.0 {
        return Err(TrainError::Diverged {
            what: "loss",
            value: f64::from(total),
        });
    }
    let grads = if spec.loss_scale == 1.0 {
        loss.total.backward()?
    } else {
        loss.total.affine(spec.loss_scale, 0.0)?.backward()?
    };
    Ok(StepGradients {
        loss: StepLoss {
            total,
            terms: loss.terms,
        },
        grads,
    })
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::config::TrainConfig;
    use crate::init::seeded_var_builder;
    use crate::phases::criterion;
    use candle_core::Device;
    use candle_nn::VarMap;
    use d3g_data::level::Level;

    /// A synthetic two-object sample of side `size`, different for every `seed`.
    pub(crate) fn sample(seed: u64, size: usize) -> Sample {
        let image = (0..3 * size * size)
            .map(|i| (((i as u64 * 2_654_435_761 + seed * 97) % 1000) as f32 / 500.0) - 1.0)
            .collect();
        let s = size as f32;
        Sample {
            id: format!("s{seed}"),
            level: Level::Easy,
            image,
            size: (size as u32, size as u32),
            boxes: vec![
                [0.1 * s, 0.2 * s, 0.5 * s, 0.6 * s],
                [0.3 * s + seed as f32, 0.1 * s, 0.9 * s, 0.7 * s],
            ],
            labels: vec![1 + seed as u32 % 3, 60],
            graph: vec![vec![0, 1], vec![0, 0]],
            depth: None,
        }
    }

    #[test]
    fn shares_are_contiguous_nearly_equal_and_never_empty() {
        let samples: Vec<Sample> = (0..5).map(|i| sample(i, 8)).collect();
        let ids = |shares: Vec<&[Sample]>| -> Vec<Vec<String>> {
            shares
                .iter()
                .map(|s| s.iter().map(|x| x.id.clone()).collect())
                .collect()
        };
        assert_eq!(
            ids(split(&samples, 2)),
            vec![vec!["s0", "s1", "s2"], vec!["s3", "s4"]]
        );
        assert_eq!(split(&samples, 8).len(), 5, "no empty shares");
        assert_eq!(split(&samples, 1).len(), 1);
    }

    /// With `loss.encoder.tokens = "all"` the encoder terms are those of every token's
    /// proposal (against the repeated targets), not of the selected ones.
    #[test]
    fn the_encoder_loss_takes_the_configured_proposals() -> Result<()> {
        use d3g_loss::{EncoderLoss, LossConfig};
        let mut cfg = TrainConfig::preset("tiny")?;
        cfg.loss.encoder = EncoderLoss::all(3);
        let size = cfg.model.detr.image_size;
        let varmap = VarMap::new();
        let model = D3g::new(&cfg.model, seeded_var_builder(&varmap, 3, &Device::Cpu))?;
        let samples: Vec<Sample> = (0..2).map(|i| sample(i, size)).collect();
        let spec = ShareSpec {
            size,
            with_graph: false,
            noise_seed: 0,
            dtype: DType::F32,
            loss_scale: 1.0,
        };
        let step = share_gradients(&model, &criterion(&cfg, 1)?, &samples, spec)?;
        // The same forward pass, scored by hand on each set of proposals.
        let batch = collate(&samples, size, model.device())?;
        let out = model.forward(&batch.images, ForwardOptions::training().without_graph())?;
        let layers = [LayerPrediction::nodes(
            &out.detr.pred_logits,
            &out.detr.pred_boxes,
        )];
        let enc_term = |loss: LossConfig, proposals: &(Tensor, Tensor)| -> Result<f32> {
            let crit = SetCriterion::new(cfg.model.detr.num_classes, loss)?;
            let out = crit.loss(&layers, Some(nodes(proposals)), &batch.targets)?;
            Ok(out.term("loss_bbox_enc").expect("encoder term"))
        };
        let plain = LossConfig {
            weight_relation: 0.0,
            ..cfg.loss
        };
        let every = enc_term(plain, out.detr.enc_proposals.as_ref().unwrap())?;
        let selected = enc_term(plain, out.detr.enc_outputs.as_ref().unwrap())?;
        let got = step.loss.term("loss_bbox_enc").unwrap();
        assert!(
            (got - every).abs() < 1e-5,
            "{got} against every token's {every}"
        );
        assert!(
            (got - selected).abs() > 1e-4,
            "{got} is the selected ones' {selected}"
        );
        Ok(())
    }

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
