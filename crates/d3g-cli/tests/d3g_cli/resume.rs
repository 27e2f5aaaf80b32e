//! `--resume` continues bit for bit: N steps in one go and N/2 + resume N/2 end with
//! identical weights, optimizer moments and data position.
//!
//! A long run (2,000 vs 1,000 + 1,000 steps) would be the obvious check. On the 2-core CI
//! machine the `tiny` preset runs at ~35 steps/s when idle (slower when shared), so 2 × 2,000
//! steps would take two minutes or more; we use 600 vs 300 + 300 (both phases, ~60 epochs of the tiny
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
    let (steps, phase1) = (STEPS.to_string(), (STEPS * 3 / 5).to_string());
    let common = [
        "--preset",
        "tiny",
        "--steps",
        steps.as_str(),
        "--phase1-steps",
        phase1.as_str(),
        "--eval-every",
        "0",
        "--checkpoint-every",
        "100",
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

/// Two CPU workers with their own weights (`--devices cpu,cpu`, the stand-in for two GPUs)
/// train exactly as the shared-weight replicas of the same two shares, and a run stopped on
/// two devices resumes on one: the device count changes nothing in the run's files.
#[test]
fn two_device_run_equals_the_shared_weight_run_and_resumes_on_one_device() {
    let tmp = tempfile::tempdir().unwrap();
    let cache = tmp.path().join("cache");
    let (shared, devices) = (tmp.path().join("shared"), tmp.path().join("devices"));
    let common = [
        "--preset",
        "tiny",
        "--steps",
        "60",
        "--phase1-steps",
        "40",
        "--eval-every",
        "0",
        "--checkpoint-every",
        "20",
        "--workers",
        "2",
    ];
    let run = |dir: &Path, extra: &[&str]| {
        let dir = dir.display().to_string();
        let mut args: Vec<&str> = common.to_vec();
        args.extend(["--out", dir.as_str()]);
        args.extend(extra);
        train(&cache, &args);
    };
    run(&shared, &[]);
    run(&devices, &["--devices", "cpu,cpu", "--stop-after", "50"]);
    train(
        &cache,
        &["--resume", devices.to_str().unwrap(), "--devices", "cpu"],
    );
    assert_identical(
        &shared.join("model.safetensors"),
        &devices.join("model.safetensors"),
    );
    assert_eq!(
        std::fs::read(shared.join("report.json")).unwrap(),
        std::fs::read(devices.join("report.json")).unwrap()
    );
}

/// f16 mixed precision with denoising queries: the run trains (every step logs its loss
/// scale and the denoising terms), differs from the f32 run, and a run stopped halfway
/// resumes bit for bit, loss scale included. bf16 on the CPU is refused by name.
#[test]
fn f16_run_with_denoising_queries_resumes_bit_for_bit() {
    let tmp = tempfile::tempdir().unwrap();
    let cache = tmp.path().join("cache");
    let config = tmp.path().join("f16.toml");
    let toml = "preset = \"tiny\"\nsteps = 40\nphase1_steps = 30\neval_every = 0\n\
                checkpoint_every = 10\ndtype = \"f16\"\n\
                [model.detr.denoising]\ngroups = 2\nlabel_noise = 0.2\nbox_noise = 0.4\n";
    std::fs::write(&config, toml).unwrap();
    let (whole, halves) = (tmp.path().join("whole"), tmp.path().join("halves"));
    let run = |dir: &Path, extra: &[&str]| {
        let mut args = vec![
            "--config",
            config.to_str().unwrap(),
            "--out",
            dir.to_str().unwrap(),
        ];
        args.extend(extra);
        train(&cache, &args);
    };
    run(&whole, &[]);
    run(&halves, &["--stop-after", "20"]);
    train(&cache, &["--resume", halves.to_str().unwrap()]);
    assert_identical(
        &whole.join("model.safetensors"),
        &halves.join("model.safetensors"),
    );
    let log = std::fs::read_to_string(whole.join("metrics.jsonl")).unwrap();
    let steps: Vec<serde_json::Value> = log
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .filter(|v: &serde_json::Value| v["kind"] == "step")
        .collect();
    assert_eq!(steps.len(), 40);
    for s in &steps {
        assert!(s["loss_scale"].as_f64().unwrap() >= 1.0, "{s}");
        assert!(
            s["terms"]["loss_ce_dn"].as_f64().unwrap().is_finite(),
            "{s}"
        );
    }
    let updated = steps.iter().filter(|s| s["skipped"] == false).count();
    assert!(updated > 30, "only {updated} of 40 steps were taken");

    let f32_dir = tmp.path().join("f32");
    train(
        &cache,
        &[
            "--config",
            config.to_str().unwrap(),
            "--dtype",
            "f32",
            "--out",
            f32_dir.to_str().unwrap(),
        ],
    );
    let (a, b) = (
        tensors(&whole.join("model.safetensors")),
        tensors(&f32_dir.join("model.safetensors")),
    );
    let w = "class_embed.weight";
    let diff = (&a[w] - &b[w]).unwrap().abs().unwrap().max_all().unwrap();
    assert!(
        diff.to_scalar::<f32>().unwrap() > 0.0,
        "f16 trained exactly as f32"
    );

    let out = Command::new(env!("CARGO_BIN_EXE_d3g"))
        .args([
            "train", "--preset", "tiny", "--dtype", "bf16", "--steps", "2",
        ])
        .arg("--out")
        .arg(tmp.path().join("bf16"))
        .env("D3G_CACHE", &cache)
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("bf16 needs a GPU"), "{err}");
}

/// Ctrl-C (SIGINT) saves a checkpoint and exits cleanly; the run then resumes from it.
#[cfg(unix)]
#[test]
fn interrupt_saves_a_resumable_checkpoint() {
    let tmp = tempfile::tempdir().unwrap();
    let cache = tmp.path().join("cache");
    let run = tmp.path().join("run");
    let child = Command::new(env!("CARGO_BIN_EXE_d3g"))
        .args([
            "train",
            "--preset",
            "tiny",
            "--steps",
            "100000",
            "--eval-every",
            "0",
            "--checkpoint-every",
            "100000",
        ])
        .arg("--out")
        .arg(&run)
        .env("D3G_CACHE", &cache)
        .env("RAYON_NUM_THREADS", "1")
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("spawn d3g");
    // Wait until it is training (a few logged steps), then interrupt.
    let log = run.join("metrics.jsonl");
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(120);
    while std::fs::read_to_string(&log).map_or(0, |t| t.lines().count()) < 5 {
        assert!(
            std::time::Instant::now() < deadline,
            "training never started"
        );
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
    let status = Command::new("kill")
        .args(["-INT", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(status.success());
    let out = child.wait_with_output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        stdout.contains("resume with: d3g train --resume"),
        "{stdout}"
    );
    let latest = std::fs::read_to_string(run.join("checkpoints/latest")).unwrap();
    let state: serde_json::Value = serde_json::from_slice(
        &std::fs::read(
            run.join("checkpoints")
                .join(latest.trim())
                .join("state.json"),
        )
        .unwrap(),
    )
    .unwrap();
    let saved = state["step"].as_u64().unwrap();
    assert!((5..100_000).contains(&saved), "{saved}");
    assert!(!run.join("checkpoints").read_dir().unwrap().any(|e| e
        .unwrap()
        .file_name()
        .to_string_lossy()
        .starts_with(".tmp")));
}
