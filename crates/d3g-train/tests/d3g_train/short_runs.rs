//! A short run of each small CPU preset on the Deformable detector (D3G-Deformable and
//! EGTR), as the preset has it, on synthetic data lowers its training loss. (The paper's
//! class head and loss, sigmoid classes with the focal loss, are trained to an overfit in
//! `overfit.rs`; the paper-size presets' ResNet-50 is too slow for a CPU test run.)
//!
//! The bound (the last ten steps' mean loss below 80 % of the first ten's) holds for any
//! correct implementation with a wide margin: a detector whose gradients do not reach its
//! heads, or a loss that does not fit its class head, stays near its starting loss.

use std::path::{Path, PathBuf};

use d3g_train::{self as train, Run, TrainConfig, TrainOptions};

fn manifest(dir: &Path, size: u32) -> PathBuf {
    let path = dir.join("manifest.json");
    crate::synthetic::generate(dir, 8, 1, size, 5)
        .save(&path)
        .unwrap();
    path
}

/// The step losses of the run in `dir`.
fn step_losses(dir: &Path) -> Vec<f64> {
    std::fs::read_to_string(dir.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
        .filter(|v| v["kind"] == "step")
        .map(|v| v["loss"].as_f64().unwrap())
        .collect()
}

fn short_run_lowers_the_loss(preset: &str, size: u32) {
    let tmp = tempfile::tempdir().unwrap();
    let mut cfg = TrainConfig::preset(preset).unwrap();
    cfg.data = Some(manifest(&tmp.path().join("data"), size));
    cfg.steps = 60;
    cfg.phase1_steps = 40;
    cfg.batch_size = 2;
    cfg.workers = 1;
    cfg.warmup_steps = 5;
    cfg.eval_every = 0;
    cfg.val_limit = Some(2);
    cfg.checkpoint_every = 10_000;
    let run = tmp.path().join("run");
    let outcome = train::train(
        Run::New {
            config: cfg,
            out: Some(run.clone()),
        },
        &TrainOptions::default(),
    )
    .unwrap();
    assert!(!outcome.interrupted);
    let losses = step_losses(&run);
    assert_eq!(losses.len(), 60, "one logged loss per step");
    let mean = |xs: &[f64]| xs.iter().sum::<f64>() / xs.len() as f64;
    // Phase 1 only: phase 2 adds the relation loss to the total.
    let (first, last) = (mean(&losses[..10]), mean(&losses[30..40]));
    assert!(
        last < 0.8 * first,
        "{preset}: the loss went from {first:.3} (steps 1–10) to {last:.3} (steps 31–40)"
    );
    assert!(losses.iter().all(|l| l.is_finite()), "{losses:?}");
}

#[test]
fn a_short_run_of_the_small_deformable_preset_lowers_its_loss() {
    short_run_lowers_the_loss("cpu_small_deformable_rgbd", 128);
}

#[test]
fn a_short_run_of_the_small_egtr_preset_lowers_its_loss() {
    short_run_lowers_the_loss("cpu_small_egtr_rgbd", 128);
}
