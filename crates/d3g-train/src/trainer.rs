//! The training loop: two phases (detector alone, then graph head + detector fine-tuning at
//! a lower LR), AdamW with per-phase LR groups, warmup + cosine per phase, gradient
//! clipping, deep supervision, periodic validation keeping `best.safetensors`, resumable
//! checkpoints, Ctrl-C handling, and the final test evaluation.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::{Instant, SystemTime};

use candle_core::Device;
use candle_nn::VarMap;
use d3g_data::dataset::{Dataset, LoaderConfig};
use d3g_data::manifest::Manifest;
use d3g_data::split::Split;
use d3g_data::Progress;
use d3g_infer::evaluate::{evaluate_model, write_jsonl, EvalOptions, Evaluation};
use d3g_metrics::{EvalConfig, Protocol, Report};
use d3g_model::d3g::D3g;
use d3g_model::model_files::{
    latest_checkpoint, load_model_into, save_model, ModelCard, Precision,
};
use d3g_model::weights::{load_into, LoadOptions};
use serde::{Deserialize, Serialize};

use crate::checkpoint;
use crate::config::TrainConfig;
use crate::data::DataOrder;
use crate::engine::Engine;
use crate::error::{Result, TrainError};
use crate::json::{read_json, write_json_atomic};
use crate::optim::AdamW;
use crate::options::{Run, TrainOptions};
use crate::phases::{criterion, lr_of, phase_of};
use crate::precision::LossScaler;
use crate::prefetch::Prefetcher;
use crate::run_dir::{eval_line, headline, MetricsLog, RunDir};
use crate::{init, synth_cache};

/// The best validation result so far.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct BestScore {
    /// Steps done when it was measured.
    pub step: u64,
    /// Validation mAP@50.
    pub map50: f64,
    /// Validation AP_rel.
    pub ap_rel: f64,
}

impl BestScore {
    /// The ranking score: mAP@50 + AP_rel.
    pub fn score(&self) -> f64 {
        self.map50 + self.ap_rel
    }
}

/// Everything besides weights and moments that a resumed run needs (`state.json`).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TrainState {
    /// Steps done.
    pub step: u64,
    /// Phase of the next step (1 or 2).
    pub phase: u8,
    /// The data stream (epoch, position, permutation, shuffling RNG).
    pub data: DataOrder,
    /// AdamW per-parameter step counts (moments are in `optim.safetensors`).
    pub optim_steps: BTreeMap<String, u64>,
    /// Best validation so far.
    pub best: Option<BestScore>,
    /// Training wall time so far, in seconds.
    pub elapsed_s: f64,
    /// The dynamic loss scale of an f16 run (`precision`); `None` in other dtypes.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub loss_scale: Option<LossScaler>,
}

/// What a run produced.
#[derive(Debug)]
pub struct TrainOutcome {
    /// The run folder.
    pub run_dir: PathBuf,
    /// Steps done.
    pub steps: u64,
    /// Stopped early (Ctrl-C or `stop_after`); resume with `--resume`.
    pub interrupted: bool,
    /// The final test report (when training completed).
    pub report: Option<Report>,
}

impl TrainOutcome {
    /// A run stopped early (Ctrl-C or `stop_after`) after `steps`, in `run_dir`.
    pub(crate) fn interrupted(run_dir: &Path, steps: u64) -> Self {
        Self {
            run_dir: run_dir.to_path_buf(),
            steps,
            interrupted: true,
            report: None,
        }
    }

    /// A run that completed its `steps`, with its final test `report`.
    pub(crate) fn finished(run_dir: &Path, steps: u64, report: Report) -> Self {
        Self {
            run_dir: run_dir.to_path_buf(),
            steps,
            interrupted: false,
            report: Some(report),
        }
    }
}

/// Whether the run should stop after `step` steps: Ctrl-C, or `opts.stop_after` reached.
pub(crate) fn stop_requested(opts: &TrainOptions, step: u64) -> bool {
    opts.cancel.load(Ordering::SeqCst) || opts.stop_after.is_some_and(|s| step >= s)
}

struct Session {
    cfg: TrainConfig,
    run: RunDir,
    manifest: Manifest,
    model: D3g,
    varmap: VarMap,
    optim: AdamW,
    state: TrainState,
}

/// Overwrites the fresh weights in `varmap` with those of `path` (`--init-weights`): a d3g
/// checkpoint or a converted COCO DETR, as `LoadOptions::detector_from_coco` allows.
fn load_initial_weights(varmap: &VarMap, path: &Path, progress: &dyn Progress) -> Result<()> {
    let report = load_into(varmap, path, &LoadOptions::detector_from_coco())?;
    tracing::info!(
        loaded = report.loaded.len(),
        fresh = report.missing.len() + report.reinitialised.len(),
        "initial weights from {}",
        path.display()
    );
    if !report.widened.is_empty() {
        progress.note(&format!(
            "{}: RGB weights widened to the RGB-D stem (depth weights start at zero): {}",
            path.display(),
            report.widened.join(", ")
        ));
    }
    if !report.reinitialised.is_empty() {
        progress.note(&format!(
            "{}: re-initialised (shape differs): {}",
            path.display(),
            report.reinitialised.join(", ")
        ));
    }
    Ok(())
}

/// Trains a new run or continues one ([`Run`]). A run whose outputs would replace an input
/// or each other is refused before anything is read or written
/// ([`crate::outputs::check_outputs`]).
pub fn train(run: Run, opts: &TrainOptions) -> Result<TrainOutcome> {
    let progress = opts.progress.as_ref();
    let device = opts.primary_device();
    let (config, out) = match run {
        Run::Resume(dir) => {
            crate::outputs::check_resumed(&dir, opts)?;
            let mut session = Session::resume(&dir, device, progress)?;
            // A killed run can leave unfinished writes and more than `keep` checkpoints.
            checkpoint::tidy(&session.run.checkpoints(), session.cfg.keep_checkpoints)?;
            session.run.tidy()?;
            return session.run_loop(opts);
        }
        Run::New { config, out } => (config, out),
    };
    if let Some(out) = out {
        crate::outputs::check_new(&config, Some(&out), opts)?;
        return Session::start(config, out, device, progress)?.run_loop(opts);
    }
    // A new run without `--out`: its default folder is checked as `--out` would be, and
    // created new (never a folder that exists).
    let run = RunDir::create_default(Path::new(DEFAULT_RUNS), SystemTime::now(), |path| {
        crate::outputs::check_new(&config, Some(path), opts)
    })?;
    let out = run.path().to_path_buf();
    let trained = Session::start(config, out, device, progress).and_then(|mut s| s.run_loop(opts));
    if trained.is_err() {
        // A run that failed before it wrote anything leaves no empty folder behind
        // (`remove_dir` removes only an empty one).
        let _ = std::fs::remove_dir(run.path());
    }
    trained
}

/// The split a run validates on: val, or test where the manifest has no val split.
pub(crate) fn validation_split(manifest: &Manifest) -> Split {
    if manifest.split(Split::Val).next().is_some() {
        Split::Val
    } else {
        Split::Test
    }
}

/// Logs the validation `eval` of `split` at `state.step` (the metrics log and the trace),
/// and when it beats the best so far (mAP@50 + AP_rel) makes it the best and calls
/// `save_best` with the best weights' note.
pub(crate) fn record_validation(
    state: &mut TrainState,
    log: &mut MetricsLog,
    split: Split,
    eval: &Evaluation,
    save_best: impl FnOnce(&str) -> Result<()>,
) -> Result<()> {
    let (map50, ap_rel) = headline(&eval.report);
    log.write(&eval_line(state.step, Some(split), eval, None))?;
    tracing::info!(
        step = state.step,
        split = split.as_str(),
        map50,
        ap_rel,
        "validation"
    );
    let candidate = BestScore {
        step: state.step,
        map50,
        ap_rel,
    };
    if state.best.is_none_or(|b| candidate.score() > b.score()) {
        state.best = Some(candidate);
        save_best(&format!(
            "best validation (mAP@50 {map50:.3}, AP_rel {ap_rel:.3})"
        ))?;
    }
    Ok(())
}

/// The folder that holds the run folders of runs given no `--out`.
pub const DEFAULT_RUNS: &str = "runs";

fn load_manifest(cfg: &TrainConfig, progress: &dyn Progress) -> Result<Manifest> {
    match &cfg.data {
        Some(path) => Ok(Manifest::load(path)?),
        None => Ok(synth_cache::ensure(&synth_cache::cache_root(), &cfg.synth, progress)?.1),
    }
}

impl Session {
    fn start(
        cfg: TrainConfig,
        out: PathBuf,
        device: &Device,
        progress: &dyn Progress,
    ) -> Result<Self> {
        cfg.validate()?;
        let manifest = load_manifest(&cfg, progress)?;
        let run = RunDir::create(out)?;
        write_json_atomic(&run.config_path(), &cfg)?;
        Self::fresh(cfg, run, manifest, device, progress)
    }

    /// Step 0 of the run of `cfg` in `run`: weights from the seed (or `init_weights`), no
    /// optimizer moments, the data stream at its start.
    fn fresh(
        cfg: TrainConfig,
        run: RunDir,
        manifest: Manifest,
        device: &Device,
        progress: &dyn Progress,
    ) -> Result<Self> {
        let (model, varmap) = init::build_model(&cfg, device)?;
        if let Some(path) = &cfg.init_weights {
            load_initial_weights(&varmap, path, progress)?;
        }
        let optim = init::adamw(&cfg, &varmap);
        let train_len = manifest.split(Split::Train).count();
        if train_len == 0 {
            return Err(TrainError::run(
                &manifest.root,
                "the manifest has no training samples",
            ));
        }
        let state = TrainState {
            step: 0,
            phase: phase_of(&cfg, 0),
            data: DataOrder::new(train_len, cfg.seed),
            optim_steps: BTreeMap::new(),
            best: None,
            elapsed_s: 0.0,
            loss_scale: cfg.dtype.scales_loss().then(LossScaler::default),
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
        let cfg: TrainConfig = read_json(&run.config_path())?;
        cfg.validate()
            .map_err(|e| e.in_file(run.config_path(), "invalid configuration"))?;
        let latest = match latest_checkpoint(&run.checkpoints())? {
            Some(ckpt) => {
                let state: TrainState = read_json(&ckpt.join("state.json"))?;
                Some((ckpt, state))
            }
            None => None,
        };
        let manifest = load_manifest(&cfg, progress)?;
        let Some((ckpt, state)) = latest else {
            // Stopped before its first checkpoint: everything of step 0 derives from
            // config.json, so the run starts over in its folder.
            return Self::fresh(cfg, run, manifest, device, progress);
        };
        let (model, varmap) = init::build_model(&cfg, device)?;
        load_model_into(&varmap, &ckpt.join("model.safetensors"))?;
        let mut optim = init::adamw(&cfg, &varmap);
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

    fn card(&self, note: &str) -> ModelCard {
        ModelCard {
            model: self.cfg.model.clone(),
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
                save_model(
                    varmap,
                    &tmp.join("model.safetensors"),
                    &card,
                    Precision::F32,
                )?;
                optim.save_moments(&tmp.join("optim.safetensors"))?;
                write_json_atomic(&tmp.join("state.json"), state)
            },
        )
    }

    fn validate(&mut self, log: &mut MetricsLog, progress: &dyn Progress) -> Result<()> {
        let split = validation_split(&self.manifest);
        let eval_opts = EvalOptions {
            batch_size: self.cfg.eval_batch_size,
            limit: self.cfg.val_limit,
            metrics: EvalConfig::new(Protocol::D3g),
        };
        let eval = evaluate_model(&self.model, &self.manifest, split, &eval_opts, progress)?;
        let (varmap, run, card) = (&self.varmap, &self.run, &self.cfg.model);
        let step = self.state.step;
        record_validation(&mut self.state, log, split, &eval, |note| {
            let card = ModelCard {
                model: card.clone(),
                step,
                note: note.to_string(),
            };
            Ok(save_model(varmap, &run.best_path(), &card, Precision::F32)?)
        })
    }

    fn run_loop(&mut self, opts: &TrainOptions) -> Result<TrainOutcome> {
        let progress = opts.progress.as_ref();
        let size = self.cfg.model.detr.image_size;
        let train = Arc::new(Dataset::new(
            &self.manifest,
            Split::Train,
            LoaderConfig {
                image_size: size as u32,
                augment: self.cfg.augment,
                cache: true,
                depth: self.cfg.model.input_channels() == 4,
                masks: false,
            },
        )?);
        let mut log = MetricsLog::open(&self.run.metrics_path())?;
        progress.start("train", self.cfg.steps, self.state.step);
        let criteria = [criterion(&self.cfg, 1)?, criterion(&self.cfg, 2)?];
        let mut prefetch = Prefetcher::new(train, self.cfg.seed)?;
        let mut engine = Engine::new(&self.cfg, &opts.devices, &self.varmap, &self.optim)?;
        let started = Instant::now();
        let elapsed_before = self.state.elapsed_s;
        let mut window = (Instant::now(), self.state.step);
        while self.state.step < self.cfg.steps {
            let step = self.state.step;
            let phase = phase_of(&self.cfg, step);
            self.state.phase = phase;
            let t0 = Instant::now();
            let indices = self.state.data.next_batch(self.cfg.batch_size);
            let samples = prefetch.get(&indices, step)?;
            if step + 1 < self.cfg.steps {
                // The stream is pure: a copy of it gives the next step's indices.
                let mut ahead = self.state.data.clone();
                prefetch.request(ahead.next_batch(self.cfg.batch_size), step + 1);
            }
            let criterion = &criteria[phase as usize - 1];
            let loss_scale = self.state.loss_scale.map_or(1.0, |s| s.scale);
            let (loss, stats) = engine
                .step(
                    &self.cfg,
                    (&self.model, &self.varmap),
                    &mut self.optim,
                    criterion,
                    samples,
                    (step, phase),
                    loss_scale,
                )
                .map_err(|e| TrainError::Step {
                    step: step + 1,
                    source: Box::new(e),
                })?;
            if let Some(scaler) = &mut self.state.loss_scale {
                if stats.skipped && scaler.scale <= 1.0 {
                    return Err(TrainError::Step {
                        step: step + 1,
                        source: Box::new(TrainError::Diverged {
                            what: "an f16 step at loss scale 1",
                            value: f64::from(loss.total),
                        }),
                    });
                }
                scaler.update(stats.skipped);
                if stats.skipped {
                    tracing::info!(
                        step = step + 1,
                        scale = scaler.scale,
                        "f16 gradients overflowed: step skipped, loss scale halved"
                    );
                }
            }
            let total = loss.total;
            let cfg = &self.cfg;
            self.state.step += 1;
            let dt = t0.elapsed().as_secs_f64();
            let mut terms = serde_json::Map::new();
            for (name, value) in &loss.terms {
                terms.insert(name.clone(), serde_json::json!(value));
            }
            let mut line = serde_json::json!({
                "kind": "step", "step": self.state.step, "phase": phase,
                "lr": lr_of(cfg, step, "transformer."), "lr_graph": lr_of(cfg, step, cfg.model.relation_head_prefixes().first().copied().unwrap_or("graph_embed.")),
                "loss": total, "terms": terms, "grad_norm": stats.grad_norm,
                "it_per_s": 1.0 / dt.max(1e-9), "elapsed_s": elapsed_before + started.elapsed().as_secs_f64(),
            });
            if self.state.loss_scale.is_some() {
                line["loss_scale"] = serde_json::json!(loss_scale);
                line["skipped"] = serde_json::json!(stats.skipped);
            }
            log.write(&line)?;
            progress.update(self.state.step);
            if window.0.elapsed().as_secs_f64() > 2.0 || self.state.step == self.cfg.steps {
                let ce = loss.term("loss_ce").unwrap_or(f32::NAN);
                let l1 = loss.term("loss_bbox").unwrap_or(f32::NAN);
                let gi = loss.term("loss_giou").unwrap_or(f32::NAN);
                let gr = loss.term("loss_graph").unwrap_or(0.0);
                progress.status(&format!(
                    "p{phase} loss {total:.3} ce {ce:.3} l1 {l1:.3} giou {gi:.3} graph {gr:.3}"
                ));
                window = (Instant::now(), self.state.step);
            }
            self.state.elapsed_s = elapsed_before + started.elapsed().as_secs_f64();
            let done = self.state.step == self.cfg.steps;
            let eval_now = done
                || (self.cfg.eval_every > 0 && self.state.step.is_multiple_of(self.cfg.eval_every))
                || self.state.step == self.cfg.phase1_steps;
            if eval_now {
                progress.finish();
                self.validate(&mut log, progress)?;
                if !done {
                    progress.start("train", self.cfg.steps, self.state.step);
                }
            }
            let stop = stop_requested(opts, self.state.step);
            if done
                || stop
                || self
                    .state
                    .step
                    .is_multiple_of(self.cfg.checkpoint_every.max(1))
            {
                self.state.phase = phase_of(&self.cfg, self.state.step);
                let dir = self.save_checkpoint()?;
                tracing::info!(step = self.state.step, "checkpoint {}", dir.display());
            }
            if stop && !done {
                progress.finish();
                return Ok(TrainOutcome::interrupted(self.run.path(), self.state.step));
            }
        }
        progress.finish();
        let report = self.finish(&mut log, opts)?;
        Ok(TrainOutcome::finished(
            self.run.path(),
            self.state.step,
            report,
        ))
    }

    /// Final model, test evaluation, `report.json` and `predictions.jsonl`.
    fn finish(&mut self, log: &mut MetricsLog, opts: &TrainOptions) -> Result<Report> {
        let card = self.card(&format!("final weights after {} steps", self.state.step));
        save_model(&self.varmap, &self.run.model_path(), &card, Precision::F32)?;
        if let Some(path) = &opts.export_demo {
            let note = format!(
                "f16 copy of the final weights of `d3g train` run {} after {} steps (preset {})",
                self.run.path().display(),
                self.state.step,
                self.cfg.preset
            );
            let (weights, _card) = crate::outputs::export_demo_paths(path)?;
            if let Some(parent) = weights.parent().filter(|p| !p.as_os_str().is_empty()) {
                std::fs::create_dir_all(parent)
                    .map_err(|e| TrainError::io("creating", parent, e))?;
            }
            save_model(&self.varmap, &weights, &self.card(&note), Precision::F16)?;
        }
        let eval_opts = EvalOptions {
            batch_size: self.cfg.eval_batch_size,
            limit: None,
            metrics: EvalConfig::new(Protocol::D3g),
        };
        let eval = evaluate_model(
            &self.model,
            &self.manifest,
            Split::Test,
            &eval_opts,
            opts.progress.as_ref(),
        )?;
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

#[cfg(test)]
mod tests {
    use super::*;
    use d3g_model::config::D3gConfig;

    #[test]
    fn a_fresh_rgbd_model_starts_with_zero_depth_weights() {
        for (preset, depth_is_zero) in [("tiny_rgbd", true), ("tiny", false)] {
            let cfg = TrainConfig::preset(preset).unwrap();
            let (_, varmap) = init::build_model(&cfg, &Device::Cpu).unwrap();
            let key = cfg.model.stem_weight_key();
            let stem = varmap.data().lock().unwrap()[&key].as_tensor().clone();
            let planes = stem.dim(1).unwrap();
            assert_eq!(planes, cfg.model.input_channels(), "{preset}");
            let rgb = stem.narrow(1, 0, 3).unwrap().abs().unwrap();
            assert!(rgb.sum_all().unwrap().to_scalar::<f32>().unwrap() > 0.0);
            if planes == 4 {
                let d = stem.narrow(1, 3, 1).unwrap().abs().unwrap();
                let sum = d.sum_all().unwrap().to_scalar::<f32>().unwrap();
                assert_eq!(sum == 0.0, depth_is_zero, "{preset}");
            }
        }
        assert!(TrainConfig::preset("tiny_rgbd_rgbd").is_err());
        let r50 = TrainConfig::preset("detr_r50_rgbd").unwrap();
        let json = |m: &D3gConfig| serde_json::to_string(m).unwrap();
        assert_eq!(json(&r50.model), json(&D3gConfig::detr_r50_rgbd()));
        let paper = TrainConfig::preset("detr_r50").unwrap().model;
        assert_eq!(json(&paper), json(&D3gConfig::detr_r50()));
        assert_eq!(paper.input_channels(), 3);
    }
}
