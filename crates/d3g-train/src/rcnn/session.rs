//! The R-CNN baselines' training loop: stage 1 (detection alone), then stage 2 (detection
//! and relations), AdamW with each stage's warmup + cosine, periodic validation keeping
//! `best.safetensors`, resumable checkpoints written atomically, Ctrl-C handling, and the
//! final test evaluation (`report.json`, `predictions.jsonl`), in the same run-folder layout
//! as D3G's runs, so that `d3g eval`, `d3g compare` and the plots read both.
//!
//! One process computes a step (no data-parallel shares): BatchNorm statistics are those
//! of the whole batch.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Instant, SystemTime};

use candle_core::{Device, Tensor};
use candle_nn::VarMap;
use d3g_data::dataset::{Dataset, LoaderConfig, Sample};
use d3g_data::manifest::Manifest;
use d3g_data::split::Split;
use d3g_data::Progress;
use d3g_infer::evaluate::write_jsonl;
use d3g_infer::evaluate::EvalOptions;
use d3g_infer::rcnn::evaluate_rcnn;
use d3g_metrics::{EvalConfig, Protocol, Report};
use d3g_model::model_files::latest_checkpoint;
use d3g_rcnn::model::{save_rcnn, RcnnCard, RcnnModel};
use d3g_rcnn::{ImageTargets, InstanceMasks};

use super::config::RcnnTrainConfig;
use crate::checkpoint;
use crate::data::DataOrder;
use crate::error::{Result, TrainError};
use crate::init::seeded_var_builder;
use crate::json::{read_json, write_json_atomic};
use crate::optim::{AdamW, AdamWConfig};
use crate::options::TrainOptions;
use crate::prefetch::Prefetcher;
use crate::run_dir::{eval_line, MetricsLog, RunDir};
use crate::trainer::{
    record_validation, stop_requested, validation_split, TrainOutcome, TrainState, DEFAULT_RUNS,
};

/// The R-CNN ground truth of a loaded sample: its boxes, its category ids as class
/// indices (checked against `num_classes`), and its mask plane when it has one.
///
/// # Errors
/// A class id not below `num_classes`, a mask plane of the wrong size.
pub fn targets_of(sample: &Sample, num_classes: usize) -> d3g_rcnn::error::Result<ImageTargets> {
    let masks = match &sample.masks {
        Some(m) => {
            let side = m.size as usize;
            Some(InstanceMasks::new((side, side), m.labels.clone())?)
        }
        None => None,
    };
    let targets = ImageTargets {
        boxes: sample.boxes.clone(),
        classes: sample.labels.iter().map(|&l| l as usize).collect(),
        masks,
    };
    targets.validate(num_classes)?;
    Ok(targets)
}

/// How an R-CNN run starts.
#[derive(Debug, Clone)]
#[allow(clippy::large_enum_variant)] // one value per run, taken apart as the run starts
pub enum RcnnRun {
    /// A new run of this configuration into `out` (`None`: a new `runs/<timestamp>`).
    New {
        /// The configuration.
        config: RcnnTrainConfig,
        /// The run folder.
        out: Option<PathBuf>,
    },
    /// Continue the run in this folder from its latest checkpoint.
    Resume(PathBuf),
}

/// Whether the run folder `dir` holds an R-CNN run (its `config.json` parses as one).
pub fn is_rcnn_run(dir: &Path) -> bool {
    read_json::<RcnnTrainConfig>(&dir.join("config.json")).is_ok()
}

struct Session {
    cfg: RcnnTrainConfig,
    run: RunDir,
    manifest: Manifest,
    model: RcnnModel,
    varmap: VarMap,
    optim: AdamW,
    state: TrainState,
}

/// Trains a new R-CNN run or continues one. As D3G's runs, a run whose outputs would
/// replace an input (its manifest, its initial weights) or each other is refused before
/// anything is read or written.
pub fn train_rcnn(run: RcnnRun, opts: &TrainOptions) -> Result<TrainOutcome> {
    let progress = opts.progress.as_ref();
    let device = opts.primary_device().clone();
    match run {
        RcnnRun::Resume(dir) => {
            let saved: Option<RcnnTrainConfig> = read_json(&dir.join("config.json")).ok();
            let inputs = saved.as_ref().map(config_inputs).unwrap_or_default();
            crate::outputs::check_resumed_run(&dir, inputs, opts)?;
            let mut session = Session::resume(&dir, &device, progress)?;
            checkpoint::tidy(&session.run.checkpoints(), session.cfg.keep_checkpoints)?;
            session.run.tidy()?;
            session.run_loop(opts)
        }
        RcnnRun::New { config, out } => {
            config.validate()?;
            let inputs = config_inputs(&config);
            let run = match out {
                Some(out) => {
                    crate::outputs::check_new_run(inputs, Some(&out), opts)?;
                    RunDir::create(out)?
                }
                None => {
                    RunDir::create_default(Path::new(DEFAULT_RUNS), SystemTime::now(), |path| {
                        crate::outputs::check_new_run(inputs, Some(path), opts)
                    })?
                }
            };
            let manifest = load_manifest(&config, progress)?;
            write_json_atomic(&run.config_path(), &config)?;
            Session::fresh(config, run, manifest, &device)?.run_loop(opts)
        }
    }
}

/// What the configuration reads, for the output guard (`crate::outputs`).
fn config_inputs(cfg: &RcnnTrainConfig) -> crate::outputs::ConfigInputs<'_> {
    crate::outputs::ConfigInputs {
        data: cfg.data.as_deref(),
        init_weights: cfg.init_weights.as_deref(),
    }
}

fn load_manifest(cfg: &RcnnTrainConfig, progress: &dyn Progress) -> Result<Manifest> {
    match &cfg.data {
        Some(path) => Ok(Manifest::load(path)?),
        None => Ok(crate::synth_cache::ensure(
            &crate::synth_cache::cache_root(),
            &cfg.synth,
            progress,
        )?
        .1),
    }
}

fn build(cfg: &RcnnTrainConfig, device: &Device) -> Result<(RcnnModel, VarMap)> {
    let varmap = VarMap::new();
    let vb = seeded_var_builder(&varmap, cfg.seed, device);
    let model = RcnnModel::new(&cfg.rcnn, vb).map_err(rcnn_error)?;
    Ok((model, varmap))
}

fn adamw(cfg: &RcnnTrainConfig, varmap: &VarMap) -> AdamW {
    AdamW::new(
        varmap,
        AdamWConfig {
            weight_decay: cfg.weight_decay,
            ..AdamWConfig::detr()
        },
    )
}

/// An error of the R-CNN crate as a training error.
fn rcnn_error(e: d3g_rcnn::RcnnError) -> TrainError {
    TrainError::Config(format!("R-CNN model: {e}"))
}

impl Session {
    fn fresh(
        cfg: RcnnTrainConfig,
        run: RunDir,
        manifest: Manifest,
        device: &Device,
    ) -> Result<Self> {
        let (model, varmap) = build(&cfg, device)?;
        if let Some(path) = &cfg.init_weights {
            let report = d3g_rcnn::weights::load_detectron2(
                &varmap,
                path,
                &d3g_rcnn::weights::Detectron2LoadOptions::detector(
                    &d3g_rcnn::model::RELATION_PREFIXES,
                ),
            )
            .map_err(rcnn_error)?;
            tracing::info!(
                loaded = report.loaded.len(),
                fresh = report.missing.len() + report.reinitialised.len(),
                "initial weights from {}",
                path.display()
            );
        }
        let optim = adamw(&cfg, &varmap);
        let train_len = manifest.split(Split::Train).count();
        if train_len == 0 {
            return Err(TrainError::run(
                &manifest.root,
                "the manifest has no training samples",
            ));
        }
        let state = TrainState {
            step: 0,
            phase: cfg.phase_of(0),
            data: DataOrder::new(train_len, cfg.seed),
            optim_steps: BTreeMap::new(),
            best: None,
            elapsed_s: 0.0,
            loss_scale: None,
        };
        Ok(Self {
            cfg,
            run,
            manifest,
            model,
            varmap,
            optim,
            state,
        })
    }

    fn resume(dir: &Path, device: &Device, progress: &dyn Progress) -> Result<Self> {
        let run = RunDir::open(dir)?;
        let cfg: RcnnTrainConfig = read_json(&run.config_path())?;
        cfg.validate()
            .map_err(|e| e.in_file(run.config_path(), "invalid configuration"))?;
        let manifest = load_manifest(&cfg, progress)?;
        let Some(ckpt) = latest_checkpoint(&run.checkpoints())? else {
            return Self::fresh(cfg, run, manifest, device);
        };
        let state: TrainState = read_json(&ckpt.join("state.json"))?;
        let (model, varmap) = build(&cfg, device)?;
        d3g_model::weights::load_into(
            &varmap,
            &ckpt.join("model.safetensors"),
            &d3g_model::weights::LoadOptions::strict(),
        )?;
        let mut optim = adamw(&cfg, &varmap);
        optim.load_state(&ckpt.join("optim.safetensors"), &state.optim_steps)?;
        if state.data.perm.len() != manifest.split(Split::Train).count() {
            return Err(TrainError::run(
                &ckpt,
                "the training split changed size since the checkpoint",
            ));
        }
        Ok(Self {
            cfg,
            run,
            manifest,
            model,
            varmap,
            optim,
            state,
        })
    }

    fn card(&self, note: &str) -> RcnnCard {
        RcnnCard {
            rcnn: self.cfg.rcnn.clone(),
            step: self.state.step,
            note: note.to_string(),
        }
    }

    fn save_checkpoint(&mut self) -> Result<PathBuf> {
        self.state.optim_steps = self.optim.step_counts();
        let card = self.card("training checkpoint");
        let (varmap, optim, state) = (&self.varmap, &self.optim, &self.state);
        checkpoint::commit_checkpoint(
            &self.run.checkpoints(),
            state.step,
            self.cfg.keep_checkpoints,
            |tmp| {
                save_rcnn(varmap, &tmp.join("model.safetensors"), &card).map_err(rcnn_error)?;
                optim.save_moments(&tmp.join("optim.safetensors"))?;
                write_json_atomic(&tmp.join("state.json"), state)
            },
        )
    }

    fn eval_options(&self, limit: Option<usize>) -> EvalOptions {
        EvalOptions {
            batch_size: self.cfg.batch_size.max(1),
            limit,
            metrics: EvalConfig::new(Protocol::D3g),
        }
    }

    fn validate(&mut self, log: &mut MetricsLog, progress: &dyn Progress) -> Result<()> {
        let split = validation_split(&self.manifest);
        let opts = self.eval_options(self.cfg.val_limit);
        let eval = evaluate_rcnn(&self.model, &self.manifest, split, &opts, progress)?;
        let (varmap, run, rcnn) = (&self.varmap, &self.run, &self.cfg.rcnn);
        let step = self.state.step;
        record_validation(&mut self.state, log, split, &eval, |note| {
            let card = RcnnCard {
                rcnn: rcnn.clone(),
                step,
                note: note.to_string(),
            };
            save_rcnn(varmap, &run.best_path(), &card).map_err(rcnn_error)
        })
    }

    /// The model input and ground truth of `samples`.
    fn batch(&self, samples: &[Sample]) -> Result<(Tensor, Vec<d3g_rcnn::ImageTargets>)> {
        let size = self.cfg.rcnn.image_size;
        let channels = self.cfg.rcnn.input_channels();
        let mut pixels = Vec::with_capacity(samples.len() * channels * size * size);
        for s in samples {
            s.extend_input(&mut pixels);
        }
        let images = Tensor::from_vec(
            pixels,
            (samples.len(), channels, size, size),
            self.model.device(),
        )?;
        let targets = samples
            .iter()
            .map(|s| targets_of(s, self.cfg.rcnn.num_classes()))
            .collect::<std::result::Result<Vec<_>, _>>()
            .map_err(rcnn_error)?;
        Ok((images, targets))
    }

    fn run_loop(&mut self, opts: &TrainOptions) -> Result<TrainOutcome> {
        let progress = opts.progress.as_ref();
        let train = Arc::new(Dataset::new(
            &self.manifest,
            Split::Train,
            LoaderConfig {
                image_size: self.cfg.rcnn.image_size as u32,
                augment: self.cfg.augment,
                cache: true,
                depth: self.cfg.rcnn.input_channels() == 4,
                masks: self.cfg.rcnn.uses_masks(),
            },
        )?);
        let mut log = MetricsLog::open(&self.run.metrics_path())?;
        progress.start("train", self.cfg.steps, self.state.step);
        let mut prefetch = Prefetcher::new(train, self.cfg.seed)?;
        let started = Instant::now();
        let elapsed_before = self.state.elapsed_s;
        while self.state.step < self.cfg.steps {
            let step = self.state.step;
            let phase = self.cfg.phase_of(step);
            self.state.phase = phase;
            let t0 = Instant::now();
            let indices = self.state.data.next_batch(self.cfg.batch_size);
            let samples = prefetch.get(&indices, step)?;
            if step + 1 < self.cfg.steps {
                let mut ahead = self.state.data.clone();
                prefetch.request(ahead.next_batch(self.cfg.batch_size), step + 1);
            }
            let (images, targets) = self.batch(&samples)?;
            let graphs: Vec<_> = samples.iter().map(|s| s.graph.clone()).collect();
            let seed = crate::data::noise_seed(self.cfg.seed, step);
            let step_err = |e: TrainError| TrainError::Step {
                step: step + 1,
                source: Box::new(e),
            };
            let terms = self
                .model
                .losses(&images, &targets, &graphs, phase == 2, seed)
                .map_err(|e| step_err(rcnn_error(e)))?;
            let mut total = terms[0].1.clone();
            for (_, t) in &terms[1..] {
                total = (total + t)?;
            }
            let total_value = total.to_scalar::<f32>()?;
            if !total_value.is_finite() {
                return Err(step_err(TrainError::Diverged {
                    what: "R-CNN loss",
                    value: f64::from(total_value),
                }));
            }
            let grads = total.backward()?;
            let cfg = &self.cfg;
            let clip = (cfg.clip_max_norm > 0.0).then_some(cfg.clip_max_norm);
            let stats = self
                .optim
                .step(&grads, |name| cfg.lr_of(step, name), clip)
                .map_err(step_err)?;
            self.state.step += 1;
            let dt = t0.elapsed().as_secs_f64();
            let mut term_map = serde_json::Map::new();
            for (name, t) in &terms {
                term_map.insert(name.clone(), serde_json::json!(t.to_scalar::<f32>()?));
            }
            log.write(&serde_json::json!({
                "kind": "step", "step": self.state.step, "phase": phase,
                "lr": cfg.lr_of(step, "backbone."), "loss": total_value, "terms": term_map,
                "grad_norm": stats.grad_norm, "it_per_s": 1.0 / dt.max(1e-9),
                "elapsed_s": elapsed_before + started.elapsed().as_secs_f64(),
            }))?;
            progress.update(self.state.step);
            progress.status(&format!("stage {phase} loss {total_value:.3}"));
            self.state.elapsed_s = elapsed_before + started.elapsed().as_secs_f64();
            let done = self.state.step == self.cfg.steps;
            let eval_now = !done
                && ((self.cfg.eval_every > 0
                    && self.state.step.is_multiple_of(self.cfg.eval_every))
                    || self.state.step == self.cfg.phase1_steps);
            if eval_now {
                progress.finish();
                self.validate(&mut log, progress)?;
                progress.start("train", self.cfg.steps, self.state.step);
            }
            let stop = stop_requested(opts, self.state.step);
            if done || stop || self.state.step.is_multiple_of(self.cfg.checkpoint_every) {
                self.state.phase = self.cfg.phase_of(self.state.step);
                let dir = self.save_checkpoint()?;
                tracing::info!(step = self.state.step, "checkpoint {}", dir.display());
            }
            if stop && !done {
                progress.finish();
                return Ok(TrainOutcome::interrupted(self.run.path(), self.state.step));
            }
        }
        progress.finish();
        let report = self.finish(&mut log, progress)?;
        Ok(TrainOutcome::finished(
            self.run.path(),
            self.state.step,
            report,
        ))
    }

    /// Final model, test evaluation, `report.json` and `predictions.jsonl`.
    fn finish(&mut self, log: &mut MetricsLog, progress: &dyn Progress) -> Result<Report> {
        let card = self.card(&format!("final weights after {} steps", self.state.step));
        save_rcnn(&self.varmap, &self.run.model_path(), &card).map_err(rcnn_error)?;
        let opts = self.eval_options(None);
        let eval = evaluate_rcnn(&self.model, &self.manifest, Split::Test, &opts, progress)?;
        write_jsonl(&self.run.predictions_path(), &eval.records)?;
        write_json_atomic(&self.run.report_path(), &eval.report)?;
        log.write(&eval_line(
            self.state.step,
            None,
            &eval,
            Some(self.state.elapsed_s),
        ))?;
        Ok(eval.report)
    }
}
