//! Training D3G: configuration, reproducible initialisation, the data stream, the loop and
//! the run folder. Entry point: [`train`].

pub mod config;
pub mod data;
pub mod init;
pub mod phases;
pub mod progress;
pub mod replicas;
pub mod run_dir;
pub mod synth_cache;
pub mod trainer;

pub use config::TrainConfig;
pub use trainer::{train, TrainOptions, TrainOutcome};
