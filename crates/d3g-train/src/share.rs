//! One share of a step's batch, as both step engines compute it ([`crate::replicas`] on
//! threads over one set of weights, [`crate::data_parallel`] on devices): what every share
//! of a step is computed with ([`ShareSpec`]), the batch cut into shares, one share's
//! denoising queries, forward pass, loss and backward pass, and the share-size weighted
//! mean of the shares' losses.

use candle_core::backprop::GradStore;
use candle_core::{DType, Device, Tensor};
use d3g_data::dataset::Sample;
use d3g_loss::box_ops::plain;
use d3g_loss::{EncoderTokens, LayerPrediction, RelationPrediction, SetCriterion};
use d3g_model::config::DenoisingConfig;
use d3g_model::d3g::{D3g, ForwardOptions};
use d3g_model::denoising::{DenoisingQueries, DenoisingTarget};
use d3g_model::graph_head::blocked_by_logits;

use crate::config::TrainConfig;
use crate::data::{collate, noise_seed};
use crate::error::{Result, TrainError};
use crate::init::stream_seed;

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
    /// id, [`denoising_queries`]); unused without `model.detr.denoising`.
    pub noise_seed: u64,
    /// The dtype the model computes in (its compute copy's, `crate::precision`).
    pub dtype: DType,
    /// Factor of the loss before the backward pass (f16 loss scaling; 1 otherwise). The
    /// gradients come back scaled; the reported loss does not.
    pub loss_scale: f64,
}

impl ShareSpec {
    /// The spec of 0-based `step`, in `phase`, of a run with `cfg`, at `loss_scale`.
    pub fn new(cfg: &TrainConfig, step: u64, phase: u8, loss_scale: f64) -> Self {
        Self {
            size: cfg.model.detr.image_size,
            with_graph: phase == 2,
            noise_seed: noise_seed(cfg.seed, step),
            dtype: cfg.dtype.dtype(),
            loss_scale,
        }
    }
}

/// DN-DETR's denoising queries of `samples` (all of side `spec.size`) for a model of
/// `(num_classes, num_queries)`. Each image's noise is seeded by the step's
/// `spec.noise_seed` and the sample's id, so it does not depend on how the batch is split
/// into shares.
pub fn denoising_queries(
    cfg: &DenoisingConfig,
    samples: &[Sample],
    spec: ShareSpec,
    (num_classes, num_queries): (usize, usize),
    device: &Device,
) -> Result<DenoisingQueries> {
    let side = spec.size.max(1) as f32;
    let boxes: Vec<Vec<[f32; 4]>> = samples
        .iter()
        .map(|s| {
            s.boxes
                .iter()
                .map(|b| plain::box_xyxy_to_cxcywh(b.map(|v| v / side)))
                .collect()
        })
        .collect();
    let targets: Vec<DenoisingTarget> = samples
        .iter()
        .zip(&boxes)
        .map(|(s, boxes)| DenoisingTarget {
            labels: &s.labels,
            boxes,
            seed: stream_seed(spec.noise_seed, &s.id),
        })
        .collect();
    Ok(DenoisingQueries::new(
        cfg,
        &targets,
        num_classes,
        num_queries,
        device,
    )?)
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
    // EGTR's head: its objective on the final layer only (no auxiliary layers), in the
    // criterion's blocked-by orientation.
    if let Some(relation) = &out.relation {
        let (rel, conn) = (
            blocked_by_logits(&relation.relation)?,
            blocked_by_logits(&relation.connectivity)?,
        );
        let prediction = RelationPrediction {
            relation: &rel,
            connectivity: &conn,
        };
        let last = LayerPrediction::nodes(&detr.pred_logits, &detr.pred_boxes);
        let loss = criterion.egtr_loss(last, prediction, &batch.targets)?;
        return backward(loss, spec);
    }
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
    backward(loss, spec)
}

/// The backward pass of a share's loss, at `spec.loss_scale`.
fn backward(loss: d3g_loss::LossOutput, spec: ShareSpec) -> Result<StepGradients> {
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
    use crate::init::seeded_var_builder;
    use crate::phases::criterion;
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
            masks: None,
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

    #[test]
    fn an_images_denoising_noise_depends_on_the_step_and_itself_only() {
        let cfg = DenoisingConfig::dn_detr(2);
        let spec = |step| ShareSpec {
            size: 32,
            with_graph: false,
            noise_seed: noise_seed(7, step),
            dtype: candle_core::DType::F32,
            loss_scale: 1.0,
        };
        let boxes_of = |samples: &[Sample], step: u64, image: usize| -> Vec<Vec<f32>> {
            let dn = denoising_queries(&cfg, samples, spec(step), (98, 5), &Device::Cpu).unwrap();
            dn.boxes.get(image).unwrap().to_vec2().unwrap()
        };
        let (a, b) = (sample(1, 32), sample(2, 32));
        let together = boxes_of(&[a.clone(), b.clone()], 3, 1);
        let alone = boxes_of(&[b], 3, 0);
        assert_eq!(together, alone, "same noise whatever the rest of the batch");
        assert_ne!(
            boxes_of(std::slice::from_ref(&a), 3, 0),
            boxes_of(&[a], 4, 0)
        );
        // Two objects in 2 groups; the noised boxes stay near the sample's first box, whose
        // normalized centre is (0.3, 0.4) and size 0.4 × 0.4.
        assert_eq!(together.len(), 4);
        let first = &together[0];
        assert!((first[0] - 0.3).abs() <= 0.4 * 0.2 + 1e-6, "{first:?}");
        assert!((first[2] - 0.4).abs() <= 0.4 * 0.4 + 1e-6, "{first:?}");
    }
}
