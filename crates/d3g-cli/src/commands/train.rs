//! `d3g train`: with no arguments, the default CPU run (synthetic data,
//! [`DEFAULT_PRESET`](d3g_train::config::DEFAULT_PRESET));
//! `--config`, `--preset` and the flags train any preset on any manifest; `--resume`
//! continues a run bit for bit. When it stops, finished or interrupted, the run's curves go
//! to `<run>/curves.png`.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use anyhow::Context;

use d3g_infer::fsio::read_json;
use d3g_infer::outputs::NamedPath;
use d3g_train::precision::ComputeDtype;
use d3g_train::rcnn::{RcnnRun, RcnnTrainConfig};
use d3g_train::{self as train, Run, TrainConfig, TrainOptions};

use crate::progress::Terminal;

/// Arguments of `d3g train`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// TOML file with any subset of the training configuration (see config.json of a run).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Model preset: cpu_small, cpu_small_deformable (the small D3G-Deformable),
    /// cpu_small_egtr (the small EGTR baseline), tiny, tiny_deformable and tiny_egtr (tests),
    /// detr_r50 (the paper's model), deformable_r50 (D3G-Deformable), egtr_r50 (the EGTR
    /// baseline); each also as <name>_rgbd, with the view's depth as a fourth input plane
    /// [default: cpu_small_rgbd]. The R-CNN relation baselines: vmrn, gvmrn, ggnn (paper
    /// size, Mask R-CNN R50-FPN), cpu_small_vmrn, cpu_small_gvmrn, cpu_small_ggnn (small CPU
    /// ones) and tiny_vmrn, tiny_gvmrn, tiny_ggnn (tests).
    #[arg(long)]
    pub preset: Option<String>,
    /// Manifest to train on (default: synthetic data generated into $D3G_CACHE).
    #[arg(long)]
    pub data: Option<PathBuf>,
    /// Run folder (default: a new folder runs/<UTC timestamp>, with -2, -3, … appended
    /// while that name is taken).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Continue the run in this folder from its latest checkpoint, or from step 0 when it
    /// has none yet (other flags ignored).
    #[arg(long, conflicts_with_all = ["config", "preset", "data", "out", "init_weights"])]
    pub resume: Option<PathBuf>,
    /// Total optimizer steps (both phases).
    #[arg(long)]
    pub steps: Option<u64>,
    /// Steps of phase 1 (detector alone).
    #[arg(long)]
    pub phase1_steps: Option<u64>,
    /// Images per step.
    #[arg(long, value_parser = super::batch_size)]
    pub batch_size: Option<usize>,
    /// Base learning rate.
    #[arg(long)]
    pub lr: Option<f64>,
    /// Validate every N steps (0: only at phase ends).
    #[arg(long)]
    pub eval_every: Option<u64>,
    /// Checkpoint every N steps.
    #[arg(long)]
    pub checkpoint_every: Option<u64>,
    /// Seed of weights, data order and augmentation.
    #[arg(long)]
    pub seed: Option<u64>,
    /// Matrix-kernel threads in all, divided among the replicas (sets RAYON_NUM_THREADS;
    /// elementwise ops stay at 1).
    #[arg(long, value_parser = super::threads)]
    pub threads: Option<usize>,
    /// Data-parallel shares per step (the batch is split among them; default 2, and at
    /// least one per device of --devices).
    #[arg(long, value_parser = super::workers)]
    pub workers: Option<usize>,
    /// Where to train: `cpu` (default), `cuda:N`, or a comma-separated list, one
    /// data-parallel worker per device with its own weights, all-reducing the gradients
    /// (NCCL between GPUs). `cpu,cpu` runs the multi-device path on the CPU. The device
    /// count does not change the results; the shares (--workers) define them.
    #[arg(long, alias = "device", value_delimiter = ',', value_parser = super::device)]
    pub devices: Vec<super::DeviceArg>,
    /// The dtype of the forward and backward passes: f32 (default), bf16 (GPUs only) or
    /// f16 (with dynamic loss scaling). Weights and optimizer state stay f32.
    #[arg(long, value_enum)]
    pub dtype: Option<DtypeArg>,
    /// Start from these weights instead of a fresh initialisation: a d3g checkpoint or a
    /// converted COCO DETR (safetensors; `graph_embed.*` may be absent and stays fresh,
    /// `class_embed.*` is re-initialised when the class count differs).
    #[arg(long)]
    pub init_weights: Option<PathBuf>,
    /// Stop with a checkpoint after this many steps, as if interrupted (resume later).
    #[arg(long)]
    pub stop_after: Option<u64>,
    /// When training completes, also write the final weights in f16 to NAME.safetensors and
    /// their card to NAME.json (NAME may end in .safetensors; a name ending in .json is
    /// refused): how fixtures/demo/ is made. With --resume on a finished run, exports it.
    #[arg(long)]
    pub export_demo: Option<PathBuf>,
    /// Print the final summary as JSON.
    #[arg(long)]
    pub json: bool,
}

/// `--dtype` values.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum DtypeArg {
    /// f32 throughout.
    F32,
    /// bfloat16 compute (GPUs).
    Bf16,
    /// float16 compute with loss scaling.
    F16,
}

/// The flags both model families take, applied to a configuration `$cfg` (D3G's
/// `TrainConfig` or the R-CNN baselines' `RcnnTrainConfig`, which share these field names):
/// `--data`, `--steps` (phase 1 cut to ¾ of it when it would not fit and is not given),
/// `--phase1-steps`, `--batch-size`, `--lr`, `--eval-every`, `--checkpoint-every`, `--seed`,
/// `--threads`, `--init-weights`.
macro_rules! apply_common_flags {
    ($args:expr, $cfg:ident) => {
        if let Some(v) = &$args.data {
            $cfg.data = Some(v.clone());
        }
        if let Some(v) = $args.steps {
            $cfg.steps = v;
            if $args.phase1_steps.is_none() && $cfg.phase1_steps > v {
                $cfg.phase1_steps = v * 3 / 4;
            }
        }
        if let Some(v) = $args.phase1_steps {
            $cfg.phase1_steps = v;
        }
        if let Some(v) = $args.batch_size {
            $cfg.batch_size = v;
        }
        if let Some(v) = $args.lr {
            $cfg.lr = v;
        }
        if let Some(v) = $args.eval_every {
            $cfg.eval_every = v;
        }
        if let Some(v) = $args.checkpoint_every {
            $cfg.checkpoint_every = v;
        }
        if let Some(v) = $args.seed {
            $cfg.seed = v;
        }
        if $args.threads.is_some() {
            $cfg.threads = $args.threads;
        }
        if let Some(v) = &$args.init_weights {
            $cfg.init_weights = Some(v.clone());
        }
    };
}

impl Args {
    fn config(&self) -> anyhow::Result<TrainConfig> {
        let mut cfg = match &self.config {
            Some(path) => {
                let text = std::fs::read_to_string(path)
                    .with_context(|| format!("reading {}", path.display()))?;
                TrainConfig::from_toml(self.preset.as_deref(), &text, path)?
            }
            None => TrainConfig::preset(
                self.preset
                    .as_deref()
                    .unwrap_or(train::config::DEFAULT_PRESET),
            )?,
        };
        apply_common_flags!(self, cfg);
        match self.workers {
            Some(v) => cfg.workers = v,
            None => cfg.workers = cfg.workers.max(self.devices.len()),
        }
        if let Some(v) = self.dtype {
            cfg.dtype = match v {
                DtypeArg::F32 => ComputeDtype::F32,
                DtypeArg::Bf16 => ComputeDtype::Bf16,
                DtypeArg::F16 => ComputeDtype::F16,
            };
        }
        cfg.validate()?;
        Ok(cfg)
    }
}

/// Sets the thread counts before candle starts its pools (matrix kernels read
/// RAYON_NUM_THREADS; the elementwise pool spin-waits, so it stays at 1 unless set).
fn configure_threads(threads: Option<usize>) {
    // SAFETY (edition 2021: safe API): called before any other thread is started.
    match threads {
        Some(n) => std::env::set_var("RAYON_NUM_THREADS", n.to_string()),
        // candle looks the count up again for every matrix product, from /proc/cpuinfo
        // when the variable is unset; resolve it once.
        None if std::env::var_os("RAYON_NUM_THREADS").is_none() => std::env::set_var(
            "RAYON_NUM_THREADS",
            candle_core::utils::get_num_threads().to_string(),
        ),
        None => {}
    }
    if std::env::var_os("CANDLE_NUM_THREADS").is_none() {
        std::env::set_var("CANDLE_NUM_THREADS", "1");
    }
}

impl Args {
    /// The R-CNN baseline run these arguments ask for, if they name one (an R-CNN preset,
    /// or `--resume` of an R-CNN run folder).
    fn rcnn_run(&self) -> anyhow::Result<Option<RcnnRun>> {
        if let Some(dir) = &self.resume {
            return Ok(train::rcnn::is_rcnn_run(dir).then(|| RcnnRun::Resume(dir.clone())));
        }
        let Some(preset) = self.preset.as_deref().filter(|p| train::rcnn::is_preset(p)) else {
            return Ok(None);
        };
        for (given, flag) in [
            (self.config.is_some(), "--config"),
            (self.workers.is_some(), "--workers"),
            (!self.devices.is_empty(), "--devices"),
            (self.dtype.is_some(), "--dtype"),
            (self.export_demo.is_some(), "--export-demo"),
        ] {
            if given {
                anyhow::bail!("{flag} does not apply to the R-CNN preset {preset} (it trains in f32 on the CPU, one share per step)");
            }
        }
        let mut cfg = RcnnTrainConfig::preset(preset)?;
        apply_common_flags!(self, cfg);
        cfg.validate()?;
        Ok(Some(RcnnRun::New {
            config: cfg,
            out: self.out.clone(),
        }))
    }
}

/// Runs `d3g train`.
pub fn run(args: Args) -> anyhow::Result<()> {
    if let Some(run) = args.rcnn_run()? {
        return run_rcnn(&args, run);
    }
    let run = match &args.resume {
        Some(dir) => Run::Resume(dir.clone()),
        None => Run::New {
            config: args.config()?,
            out: args.out.clone(),
        },
    };
    let threads = match &run {
        Run::Resume(dir) => {
            let saved: TrainConfig = read_json(&dir.join("config.json"))?;
            args.threads.or(saved.threads)
        }
        Run::New { config, .. } => config.threads,
    };
    configure_threads(threads);
    let opts = TrainOptions {
        stop_after: args.stop_after,
        progress: Arc::new(Terminal::stderr()),
        cancel: cancel_flag()?,
        export_demo: args.export_demo.clone(),
        inputs: args
            .config
            .iter()
            .map(|path| NamedPath::new("--config file", path))
            .collect(),
        devices: args
            .devices
            .iter()
            .map(|d| d.open())
            .collect::<anyhow::Result<_>>()?,
    };
    let outcome = train::train(run, &opts)?;
    summarise(&args, &outcome)
}

/// Ctrl-C saves a checkpoint after the current step; a second one quits at once.
fn cancel_flag() -> anyhow::Result<Arc<AtomicBool>> {
    let cancel = Arc::new(AtomicBool::new(false));
    let flag = cancel.clone();
    ctrlc::set_handler(move || {
        if flag.swap(true, Ordering::SeqCst) {
            std::process::exit(130);
        }
        eprintln!(
            "\nd3g: interrupt: saving a checkpoint after this step (Ctrl-C again to quit now)"
        );
    })
    .context("installing the Ctrl-C handler")?;
    Ok(cancel)
}

/// Trains an R-CNN baseline (VMRN, GVMRN, GGNN).
fn run_rcnn(args: &Args, run: RcnnRun) -> anyhow::Result<()> {
    let threads = match &run {
        RcnnRun::Resume(dir) => {
            let saved: RcnnTrainConfig = read_json(&dir.join("config.json"))?;
            args.threads.or(saved.threads)
        }
        RcnnRun::New { config, .. } => config.threads,
    };
    configure_threads(threads);
    let opts = TrainOptions {
        stop_after: args.stop_after,
        progress: Arc::new(Terminal::stderr()),
        cancel: cancel_flag()?,
        export_demo: None,
        inputs: Vec::new(),
        devices: Vec::new(),
    };
    let outcome = train::rcnn::train_rcnn(run, &opts)?;
    summarise(args, &outcome)
}

/// Draws the curves and prints the outcome of a run.
fn summarise(args: &Args, outcome: &train::TrainOutcome) -> anyhow::Result<()> {
    write_curves(&outcome.run_dir);
    let dir = outcome.run_dir.display();
    if args.json {
        let summary = serde_json::json!({
            "run_dir": outcome.run_dir, "steps": outcome.steps, "interrupted": outcome.interrupted,
            "report": outcome.report,
        });
        println!("{}", serde_json::to_string_pretty(&summary)?);
    } else if outcome.interrupted {
        println!(
            "stopped after {} steps; resume with: d3g train --resume {dir}",
            outcome.steps
        );
    } else if let Some(report) = &outcome.report {
        println!("{}", report.to_table());
        println!("run folder: {dir}");
    }
    Ok(())
}

/// Draws `<run>/curves.png` from what the run's metrics log holds, finished or interrupted;
/// a failure is a warning, not a failed run.
fn write_curves(run_dir: &Path) {
    let png = run_dir.join("curves.png");
    let drawn = train::run_dir::RunDir::open(run_dir)
        .map_err(anyhow::Error::from)
        .and_then(|run| Ok(d3g_plots::write_training_curves(&run.metrics_path(), &png)?));
    match drawn {
        Ok(()) => tracing::info!("training curves in {}", png.display()),
        Err(e) => eprintln!("d3g: warning: training curves not drawn: {e:#}"),
    }
}
