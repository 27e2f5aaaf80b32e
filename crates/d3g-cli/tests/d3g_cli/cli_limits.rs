//! Sizes and numbers read from files, through the binary: a thin image's overlay stays
//! bounded, a checkpoint holding NaN and a model card with absurd sizes are refused by name,
//! and `plan` recomputes a prediction's edges from `edge_probs`, warns when the stored
//! lists disagree, and refuses out-of-range numbers and thresholds.
//!
//! Sizes that would be allocated (a card's parameters, a depth array, a batch, a thread
//! pool) are refused by their limit before anything is set aside: these runs get a few GiB
//! of address space at most, so a check that came after the allocation would abort them.

use crate::common;

use std::path::{Path, PathBuf};
use std::process::Output;

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use d3g_model::config::D3gConfig;
use d3g_model::d3g::D3g;
use d3g_plan::Edge;
use d3g_plan::{assemble, PredictedObject, PredictionFile};

fn run(args: &[&str]) -> Output {
    let cache = tempfile::tempdir().unwrap();
    common::d3g(cache.path(), args)
}

/// [`run`] within 4 GiB of address space.
fn run_capped(args: &[&str]) -> Output {
    let cache = tempfile::tempdir().unwrap();
    common::d3g_capped(cache.path(), 4, args)
}

fn stderr(out: &Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

fn assert_fails_naming(out: &Output, needles: &[&str]) {
    let err = stderr(out);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(!err.contains("panicked"), "{err}");
    for n in needles {
        assert!(err.contains(n), "stderr lacks {n:?}: {err}");
    }
}

/// A freshly initialised tiny model (weights + card) under `dir`.
fn tiny_model(dir: &Path, name: &str, cfg: &D3gConfig) -> PathBuf {
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
    D3g::new(&D3gConfig::tiny(), vb).unwrap();
    let weights = dir.join(format!("{name}.safetensors"));
    d3g_model::weights::save(&vm, &weights).unwrap();
    let card = serde_json::json!({ "model": cfg, "step": 0, "note": "test" });
    std::fs::write(dir.join(format!("{name}.json")), card.to_string()).unwrap();
    weights
}

fn image(dir: &Path, name: &str, w: u32, h: u32) -> PathBuf {
    let path = dir.join(name);
    image::RgbImage::from_pixel(w, h, image::Rgb([90, 90, 90]))
        .save(&path)
        .unwrap();
    path
}

#[test]
fn a_thin_image_gets_a_bounded_overlay() {
    let dir = tempfile::tempdir().unwrap();
    let ckpt = tiny_model(dir.path(), "model", &D3gConfig::tiny());
    let thin = image(dir.path(), "thin.png", 1, 5000);
    let narrow = image(dir.path(), "narrow.png", 2, 1500);
    let out_dir = dir.path().join("out");
    let out = common::ok(run(&[
        "predict",
        "--checkpoint",
        ckpt.to_str().unwrap(),
        "--out-dir",
        out_dir.to_str().unwrap(),
        thin.to_str().unwrap(),
        narrow.to_str().unwrap(),
    ]));
    assert!(out.status.success());
    // 1×5000 is not enlarged at all (512× would be 512×2,560,000 pixels); 2×1500 only 2×.
    let dims = |name: &str| image::image_dimensions(out_dir.join(name)).unwrap();
    assert_eq!(dims("thin.overlay.png"), (1, 5000));
    assert_eq!(dims("narrow.overlay.png"), (4, 3000));
}

#[test]
fn a_checkpoint_holding_nan_is_refused_naming_tensor_and_file() {
    let dir = tempfile::tempdir().unwrap();
    let ckpt = tiny_model(dir.path(), "nan", &D3gConfig::tiny());
    let mut tensors = d3g_model::weights::read_tensors(&ckpt).unwrap();
    let key = "transformer.decoder.norm.weight";
    let t = &tensors[key];
    let nan = Tensor::full(f32::NAN, t.dims(), &Device::Cpu).unwrap();
    tensors.insert(key.to_string(), nan);
    d3g_model::weights::save_tensors(&tensors.into_iter().collect(), &ckpt).unwrap();
    let img = image(dir.path(), "img.png", 40, 30);
    let out = run(&[
        "predict",
        "--checkpoint",
        ckpt.to_str().unwrap(),
        "--out-dir",
        dir.path().join("out").to_str().unwrap(),
        img.to_str().unwrap(),
    ]);
    assert_fails_naming(&out, &["nan.safetensors", key, "non-finite"]);
}

#[test]
fn a_model_card_with_absurd_sizes_is_refused_naming_the_field() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = D3gConfig::tiny();
    cfg.detr.image_size = 100_000;
    let ckpt = tiny_model(dir.path(), "huge", &cfg);
    let img = image(dir.path(), "img.png", 40, 30);
    let out = run(&[
        "predict",
        "--checkpoint",
        ckpt.to_str().unwrap(),
        "--out-dir",
        dir.path().join("out").to_str().unwrap(),
        img.to_str().unwrap(),
    ]);
    assert_fails_naming(
        &out,
        &["huge.json", "detr.image_size", "must be at most 4096"],
    );
}

fn object(score: f64) -> PredictedObject {
    PredictedObject {
        bbox: [0.0, 0.0, 10.0, 10.0],
        label: 1,
        category: "box".into(),
        score,
    }
}

/// 0 under 1 under 2.
fn chain() -> PredictionFile {
    let mut probs = vec![vec![0.0; 3]; 3];
    probs[0][1] = 0.9;
    probs[1][2] = 0.8;
    assemble("s.png", (64, 64), 0.5, 0.5, vec![object(0.9); 3], probs)
}

fn write(dir: &Path, name: &str, pred: &PredictionFile) -> PathBuf {
    let path = dir.join(name);
    std::fs::write(&path, serde_json::to_string(pred).unwrap()).unwrap();
    path
}

fn plan_json(path: &Path) -> (serde_json::Value, String) {
    let out = common::ok(run(&[
        "plan",
        "--prediction",
        path.to_str().unwrap(),
        "--target",
        "0",
        "--json",
    ]));
    (serde_json::from_slice(&out.stdout).unwrap(), stderr(&out))
}

#[test]
fn stored_lists_that_contradict_edge_probs_are_recomputed_with_a_warning() {
    let dir = tempfile::tempdir().unwrap();
    let good = write(dir.path(), "good.json", &chain());
    let (want, err) = plan_json(&good);
    assert!(!err.contains("warning"), "{err}");
    assert_eq!(want["free_now"], serde_json::json!([2]));
    assert_eq!(want["target"]["removals"], serde_json::json!([2, 1]));

    // Lists claiming that everything is free and nothing blocks anything.
    let mut lying = chain();
    lying.edges.clear();
    lying.free = vec![0, 1, 2];
    let lying = write(dir.path(), "lying.json", &lying);
    let (got, err) = plan_json(&lying);
    assert_eq!(got, want);
    assert!(
        err.contains("warning") && err.contains("lying.json"),
        "{err}"
    );
    assert!(
        err.contains("edges lacks 0 blocked by 1") && err.contains("free lists 0"),
        "{err}"
    );

    // An edge listed below the threshold, with another probability than edge_probs'.
    let mut extra = chain();
    extra.edges.push(Edge {
        blocked: 2,
        blocker: 0,
        prob: 0.95,
    });
    let extra = write(dir.path(), "extra.json", &extra);
    let (got, err) = plan_json(&extra);
    assert_eq!(got, want);
    assert!(
        err.contains("extra.json") && err.contains("edges lists 2 blocked by 0"),
        "{err}"
    );
}

/// A change to a valid prediction.
type Edit = fn(&mut PredictionFile);

#[test]
fn out_of_range_numbers_in_a_prediction_are_errors_naming_file_and_entry() {
    let dir = tempfile::tempdir().unwrap();
    let cases: Vec<(Edit, &str)> = vec![
        (|p| p.edge_probs[1][2] = 1.5, "edge_probs[1][2] = 1.5"),
        (|p| p.edge_probs[0][1] = -0.25, "edge_probs[0][1] = -0.25"),
        (|p| p.objects[2].score = -0.1, "objects[2].score = -0.1"),
        (|p| p.objects[1].score = 7.0, "objects[1].score = 7"),
        (|p| p.edges[1].prob = 2.0, "edges[1].prob = 2"),
        (|p| p.edge_thresh = 0.0, "edge_thresh = 0"),
        (|p| p.score_thresh = -1.0, "score_thresh = -1"),
    ];
    for (k, (edit, needle)) in cases.into_iter().enumerate() {
        let mut pred = chain();
        edit(&mut pred);
        let name = format!("bad{k}.json");
        let path = write(dir.path(), &name, &pred);
        let out = run(&["plan", "--prediction", path.to_str().unwrap()]);
        assert_fails_naming(&out, &[&name, needle]);
    }
}

#[test]
fn plan_edge_thresh_must_be_a_probability_above_zero() {
    let dir = tempfile::tempdir().unwrap();
    let path = write(dir.path(), "p.json", &chain());
    for value in ["NaN", "nan", "0", "-1", "1.5", "inf", "x"] {
        let arg = format!("--edge-thresh={value}");
        let out = run(&["plan", "--prediction", path.to_str().unwrap(), &arg]);
        let err = stderr(&out);
        assert!(!out.status.success(), "{value} accepted");
        assert!(err.contains("--edge-thresh"), "{value}: {err}");
        assert!(!err.contains("panicked"), "{err}");
    }
    for value in ["1", "0.05"] {
        let arg = format!("--edge-thresh={value}");
        common::ok(run(&["plan", "--prediction", path.to_str().unwrap(), &arg]));
    }
    for value in ["NaN", "-0.5", "1.01"] {
        let arg = format!("--score-thresh={value}");
        let out = run(&["plan", "--prediction", path.to_str().unwrap(), &arg]);
        assert!(!out.status.success(), "{value} accepted");
    }
}

/// A freshly initialised model of `cfg` (weights + card) under `dir`.
fn model_of(dir: &Path, name: &str, cfg: &D3gConfig) -> PathBuf {
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
    D3g::new(cfg, vb).unwrap();
    let weights = dir.join(format!("{name}.safetensors"));
    d3g_model::weights::save(&vm, &weights).unwrap();
    let card = serde_json::json!({ "model": cfg, "step": 0, "note": "test" });
    std::fs::write(dir.join(format!("{name}.json")), card.to_string()).unwrap();
    weights
}

fn predict_args<'a>(ckpt: &'a Path, out: &'a Path, rest: &[&'a str]) -> Vec<&'a str> {
    let mut args = vec![
        "predict",
        "--checkpoint",
        ckpt.to_str().unwrap(),
        "--out-dir",
        out.to_str().unwrap(),
    ];
    args.extend_from_slice(rest);
    args
}

#[test]
fn a_card_of_billions_of_parameters_is_refused_before_allocating() {
    let dir = tempfile::tempdir().unwrap();
    // Every field within its own bound; four 4096-channel stages are 2.5 G parameters.
    let mut cfg = D3gConfig::cpu_small();
    cfg.detr.backbone.kind = d3g_model::backbone::BackboneKind::Small {
        channels: vec![4096; 4],
    };
    let ckpt = tiny_model(dir.path(), "huge", &cfg);
    let img = image(dir.path(), "img.png", 40, 30);
    let out_dir = dir.path().join("out");
    let start = std::time::Instant::now();
    let out = run_capped(&predict_args(&ckpt, &out_dir, &[img.to_str().unwrap()]));
    assert_fails_naming(
        &out,
        &["huge.json", "parameters", "MAX_PARAMETERS", "268435456"],
    );
    assert!(start.elapsed().as_secs() < 30);
    assert!(!out_dir.exists());
}

#[test]
fn weights_too_small_for_their_card_are_refused_before_building() {
    let dir = tempfile::tempdir().unwrap();
    // A card of the CPU model beside the tiny model's weights.
    let ckpt = tiny_model(dir.path(), "mixed", &D3gConfig::cpu_small());
    let img = image(dir.path(), "img.png", 40, 30);
    let out = run_capped(&predict_args(
        &ckpt,
        &dir.path().join("out"),
        &[img.to_str().unwrap()],
    ));
    assert_fails_naming(
        &out,
        &["mixed.safetensors", "mixed.json", "are not of one model"],
    );
}

#[test]
fn a_depth_npz_of_billions_of_zeros_is_refused_from_its_header() {
    use d3g_testkit::forge::{npz, Body, Entry};
    let dir = tempfile::tempdir().unwrap();
    let ckpt = model_of(
        dir.path(),
        "rgbd",
        &D3gConfig::tiny().with_input_channels(4),
    );
    let img = image(dir.path(), "img.png", 40, 30);
    // 25,000 × 25,000 f32 zeros: 2.5 GB inflated, 3.6 MB on disk.
    let depth = dir.path().join("huge.npz");
    let zeros = Body::Zeros(4 * 25_000 * 25_000);
    std::fs::write(
        &depth,
        npz(&[Entry::new("depth", "<f4", &[25_000, 25_000], zeros)]),
    )
    .unwrap();
    assert!(std::fs::metadata(&depth).unwrap().len() < 4_000_000);
    let out = run_capped(&predict_args(
        &ckpt,
        &dir.path().join("out"),
        &["--depth", depth.to_str().unwrap(), img.to_str().unwrap()],
    ));
    assert_fails_naming(
        &out,
        &["huge.npz", "[25000, 25000]", "MAX_ARRAY_VALUES", "67108864"],
    );
}

#[test]
fn an_all_nan_depth_map_is_used_with_a_warning_naming_it() {
    let dir = tempfile::tempdir().unwrap();
    let ckpt = model_of(
        dir.path(),
        "rgbd",
        &D3gConfig::tiny().with_input_channels(4),
    );
    let img = image(dir.path(), "img.png", 40, 30);
    let depth = dir.path().join("all_nan.npy");
    ndarray_npy::write_npy(
        &depth,
        &ndarray::Array2::<f32>::from_elem((30, 40), f32::NAN),
    )
    .unwrap();
    let out = common::ok(run(&predict_args(
        &ckpt,
        &dir.path().join("out"),
        &["--depth", depth.to_str().unwrap(), img.to_str().unwrap()],
    )));
    let err = stderr(&out);
    assert!(
        err.contains("WARN") && err.contains("all_nan.npy") && err.contains("no valid pixel"),
        "{err}"
    );
}

/// `d3g train` of the tiny preset for one step with `extra` flags, in 4 GiB.
fn train_capped(dir: &Path, extra: &[&str]) -> Output {
    let run_dir = dir.join("run");
    let mut args = vec![
        "train",
        "--preset",
        "tiny",
        "--steps",
        "1",
        "--phase1-steps",
        "1",
        "--out",
        run_dir.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    common::d3g_capped(&dir.join("cache"), 4, &args)
}

#[test]
fn a_billion_image_batch_is_refused_not_reserved() {
    let dir = tempfile::tempdir().unwrap();
    let out = train_capped(dir.path(), &["--batch-size", "1000000000"]);
    let err = stderr(&out);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(
        err.contains("--batch-size") && err.contains("MAX_BATCH_SIZE") && err.contains("1024"),
        "{err}"
    );
    // The same from a configuration file.
    let toml = dir.path().join("big.toml");
    std::fs::write(&toml, "batch_size = 1000000000\n").unwrap();
    let out = train_capped(dir.path(), &["--config", toml.to_str().unwrap()]);
    assert_fails_naming(&out, &["batch_size", "MAX_BATCH_SIZE", "1024"]);
    assert!(!dir.path().join("run").exists());
}

#[test]
fn three_thousand_threads_are_refused_not_spawned() {
    let dir = tempfile::tempdir().unwrap();
    let out = train_capped(dir.path(), &["--threads", "3000"]);
    let err = stderr(&out);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(
        err.contains("--threads") && err.contains("MAX_THREADS") && err.contains("512"),
        "{err}"
    );
    assert!(!err.contains("panicked"), "{err}");
    let toml = dir.path().join("threads.toml");
    std::fs::write(&toml, "threads = 3000\n").unwrap();
    let out = train_capped(dir.path(), &["--config", toml.to_str().unwrap()]);
    assert_fails_naming(&out, &["threads", "MAX_THREADS"]);
    let out = train_capped(dir.path(), &["--workers", "100000"]);
    assert!(stderr(&out).contains("MAX_WORKERS"), "{}", stderr(&out));
    assert!(!dir.path().join("run").exists());
    assert!(!dir.path().join("cache").exists());
}

#[test]
fn a_misspelt_config_key_is_refused_naming_table_and_suggestion() {
    let dir = tempfile::tempdir().unwrap();
    let toml = dir.path().join("typo.toml");
    std::fs::write(&toml, "[model.detr]\nnum_querys = 5\n").unwrap();
    let out = train_capped(dir.path(), &["--config", toml.to_str().unwrap()]);
    assert_fails_naming(
        &out,
        &[
            "typo.toml",
            "unknown key `num_querys`",
            "[model.detr]",
            "did you mean `num_queries`?",
        ],
    );
    assert!(!dir.path().join("run").exists());
}
