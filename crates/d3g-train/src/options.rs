//! How a training run is started: which run ([`Run`]: a new one of a configuration, or a
//! folder to resume) and how it goes ([`TrainOptions`]: where it reports, when it stops,
//! what it exports, on which devices its steps run).

use std::path::PathBuf;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;

use candle_core::Device;
use d3g_data::{Progress, Silent};
use d3g_fsio::NamedPath;

use crate::config::TrainConfig;

/// Which run [`train`](crate::train) does: a new one, or one to continue.
#[derive(Debug, Clone)]
#[allow(clippy::large_enum_variant)] // one value per run, taken apart as `train` starts
pub enum Run {
    /// A new run of `config`.
    New {
        /// What to train and how.
        config: TrainConfig,
        /// Its run folder (`None`: `runs/<UTC timestamp>`, with `-2`, `-3`, … appended while
        /// taken: always a folder created new, checked like a given one; see
        /// [`RunDir::create_default`](crate::run_dir::RunDir::create_default)).
        out: Option<PathBuf>,
    },
    /// The run in this folder, continued from its latest checkpoint (from step 0 when it
    /// has none yet) with the configuration it saved (`config.json`).
    Resume(PathBuf),
}

/// How a training run goes, whichever [`Run`] it is.
#[derive(Clone)]
pub struct TrainOptions {
    /// Stop (with a checkpoint) once this many steps are done, as if interrupted.
    pub stop_after: Option<u64>,
    /// Where the run reports its progress, validation and notes.
    pub progress: Arc<dyn Progress>,
    /// Set (e.g. by Ctrl-C) to save a checkpoint and stop after the current step.
    pub cancel: Arc<AtomicBool>,
    /// When training completes, also write the final weights in f16 as `NAME.safetensors`
    /// with their card `NAME.json` ([`crate::outputs::export_demo_paths`]): the small demo
    /// checkpoint of `fixtures/demo/`.
    pub export_demo: Option<PathBuf>,
    /// Files besides those the configuration names that the run's outputs may not replace
    /// (the `--config` file it was read from); see [`crate::outputs::check_outputs`].
    pub inputs: Vec<NamedPath>,
    /// Where the steps run (see [`Engine`](crate::engine::Engine)): empty or `[cpu]` is the CPU with the
    /// shared-weight replicas; anything else is one worker per device (the first validates
    /// and checkpoints). The run's results do not depend on it.
    pub devices: Vec<Device>,
}

impl TrainOptions {
    /// The device that holds the run's model (validation, checkpoints).
    pub fn primary_device(&self) -> &Device {
        self.devices.first().unwrap_or(&Device::Cpu)
    }
}

impl Default for TrainOptions {
    /// A run that reports nothing, trains on the CPU to the end and exports nothing.
    fn default() -> Self {
        Self {
            stop_after: None,
            progress: Arc::new(Silent),
            cancel: Arc::default(),
            export_demo: None,
            inputs: Vec::new(),
            devices: Vec::new(),
        }
    }
}
