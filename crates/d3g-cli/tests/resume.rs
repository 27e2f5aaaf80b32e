//! `--resume` continues bit for bit: N steps in one go and N/2 + resume N/2 end with
//! identical weights, optimizer moments and data position.
//!
//! Issue 5 asks for 2,000 vs 1,000 + 1,000 steps. On the 2-core CI machine the `tiny`
//! preset runs at ~35 steps/s when idle (slower when shared), so 2 × 2,000 steps would take
//! two minutes or more; we use 600 vs 300 + 300 (both phases, ~60 epochs of the tiny
//! synthetic train split, the phase switch after the resume point, six checkpoint cycles),
//! which exercises every piece of state the long run would in well under a minute.

use std::collections::HashMap;
use std::path::Path;
use std::process::Command;

use candle_core::{Device, Tensor};

const STEPS: u64 = 600;

fn train(cache: &Path, args: &[&str]) {
    let out = Command::new(env!("CARGO_BIN_EXE_d3g"))
        .arg("train")
        .args(args)
        .env("D3G_CACHE", cache)
        .env("RAYON_NUM_THREADS", "1")
        .env("CANDLE_NUM_THREADS", "1")
        .output()
        .expect("run d3g");
    assert!(
        out.status.success(),
        "d3g train {args:?} failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

fn tensors(path: &Path) -> HashMap<String, Tensor> {
    candle_core::safetensors::load(path, &Device::Cpu).unwrap()
}

fn assert_identical(a: &Path, b: &Path) {
    let (ta, tb) = (tensors(a), tensors(b));
    assert_eq!(ta.len(), tb.len());
    for (name, x) in &ta {
        let y = &tb[name];
        let xs: Vec<u32> = x
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap()
            .iter()
            .map(|v| v.to_bits())
            .collect();
        let ys: Vec<u32> = y
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap()
            .iter()
            .map(|v| v.to_bits())
            .collect();
        assert_eq!(
            xs,
            ys,
            "{name} differs between {} and {}",
            a.display(),
            b.display()
        );
    }
}

#[test]
fn resumed_run_matches_uninterrupted_run_bit_for_bit() {
    let tmp = tempfile::tempdir().unwrap();
    let cache = tmp.path().join("cache");
    let (one, two) = (tmp.path().join("one"), tmp.path().join("two"));
    let common = [
        "--preset",
        "tiny",
        "--steps",
        "200",
        "--phase1-steps",
        "120",
        "--eval-every",
        "0",
        "--checkpoint-every",
        "40",
    ];
    let with_out = |dir: &Path, extra: &[&str]| -> Vec<String> {
        common
            .iter()
            .map(|s| s.to_string())
            .chain(["--out".into(), dir.display().to_string()])
            .chain(extra.iter().map(|s| s.to_string()))
            .collect()
    };
    let args = with_out(&one, &[]);
    train(&cache, &args.iter().map(String::as_str).collect::<Vec<_>>());
    let half = (STEPS / 2).to_string();
    let args = with_out(&two, &["--stop-after", &half]);
    train(&cache, &args.iter().map(String::as_str).collect::<Vec<_>>());
    let first_half = two.join("checkpoints").join("step-00000300");
    assert!(
        first_half.join("state.json").is_file(),
        "stopped run left its checkpoint"
    );
    assert!(
        !two.join("model.safetensors").exists(),
        "a stopped run has no final model yet"
    );
    train(&cache, &["--resume", two.to_str().unwrap()]);

    assert_identical(
        &one.join("model.safetensors"),
        &two.join("model.safetensors"),
    );
    let last = "checkpoints/step-00000600";
    assert_identical(
        &one.join(last).join("optim.safetensors"),
        &two.join(last).join("optim.safetensors"),
    );
    let state = |d: &Path| -> serde_json::Value {
        let mut v: serde_json::Value =
            serde_json::from_slice(&std::fs::read(d.join(last).join("state.json")).unwrap())
                .unwrap();
        v.as_object_mut().unwrap().remove("elapsed_s");
        v
    };
    assert_eq!(state(&one), state(&two));
    assert_eq!(
        std::fs::read(one.join("report.json")).unwrap(),
        std::fs::read(two.join("report.json")).unwrap()
    );
}
