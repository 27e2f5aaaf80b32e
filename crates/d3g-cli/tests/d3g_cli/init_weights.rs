//! `d3g train --init-weights`: a run starts from the given weights instead of the seeded
//! initialisation, and a file that cannot be loaded is an error naming it.

use std::collections::HashMap;
use std::path::Path;
use std::process::{Command, Output};

use candle_core::{Device, Tensor};
use d3g_testkit::tensor::max_abs_diff;

fn train(cache: &Path, args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_d3g"))
        .arg("train")
        .args(["--preset", "tiny"])
        .args(args)
        .env("D3G_CACHE", cache)
        .env("RAYON_NUM_THREADS", "1")
        .env("CANDLE_NUM_THREADS", "1")
        .output()
        .expect("run d3g")
}

fn tensors(path: &Path) -> HashMap<String, Tensor> {
    candle_core::safetensors::load(path, &Device::Cpu).unwrap()
}

#[test]
fn training_starts_from_the_given_weights() {
    let tmp = tempfile::tempdir().unwrap();
    let cache = tmp.path().join("cache");
    let (a, b, c) = (
        tmp.path().join("a"),
        tmp.path().join("b"),
        tmp.path().join("c"),
    );
    let out = train(
        &cache,
        &["--steps", "3", "--seed", "1", "--out", a.to_str().unwrap()],
    );
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let init = a.join("model.safetensors");

    // A second run with another seed, one step at a negligible learning rate: it ends
    // where the file started it, not at its own seed's initialisation.
    let common = [
        "--steps",
        "1",
        "--phase1-steps",
        "1",
        "--lr",
        "1e-12",
        "--seed",
        "2",
    ];
    let mut args = common.to_vec();
    args.extend([
        "--init-weights",
        init.to_str().unwrap(),
        "--out",
        b.to_str().unwrap(),
    ]);
    let out = train(&cache, &args);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let mut args = common.to_vec();
    args.extend(["--out", c.to_str().unwrap()]);
    let out = train(&cache, &args);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );

    let (start, from_file, fresh) = (
        tensors(&init),
        tensors(&b.join("model.safetensors")),
        tensors(&c.join("model.safetensors")),
    );
    let (mut matrices, mut far_from_fresh) = (0, 0);
    for (name, t) in &start {
        if name.ends_with("running_mean") || name.ends_with("running_var") {
            continue; // batch norm statistics move in any training step
        }
        let d = max_abs_diff(t, &from_file[name]);
        assert!(d < 1e-6, "{name}: moved {d} from the initial weights");
        if t.rank() >= 2 {
            // Randomly initialised: another seed gives other values.
            matrices += 1;
            if max_abs_diff(t, &fresh[name]) > 1e-3 {
                far_from_fresh += 1;
            }
        }
    }
    assert!(matrices > 10);
    assert_eq!(
        far_from_fresh, matrices,
        "the seed-2 run without --init-weights starts elsewhere"
    );
    let config: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(b.join("config.json")).unwrap()).unwrap();
    assert_eq!(config["init_weights"], init.to_str().unwrap());
}

#[test]
fn unreadable_initial_weights_are_an_error_naming_the_file() {
    let tmp = tempfile::tempdir().unwrap();
    let bad = tmp.path().join("truncated.safetensors");
    std::fs::write(&bad, b"\x10\x00\x00\x00\x00\x00\x00\x00{\"a\":").unwrap();
    let out = train(
        &tmp.path().join("cache"),
        &[
            "--steps",
            "1",
            "--init-weights",
            bad.to_str().unwrap(),
            "--out",
            tmp.path().join("run").to_str().unwrap(),
        ],
    );
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("truncated.safetensors"), "{err}");
}
