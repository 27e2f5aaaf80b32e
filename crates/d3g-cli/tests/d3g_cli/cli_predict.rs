//! `d3g predict` error paths through the binary: missing, corrupt and card-less checkpoints
//! and unreadable images fail with a non-zero exit naming the offending file.

use std::process::{Command, Output};

fn d3g(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_d3g"))
        .args(args)
        .output()
        .expect("run d3g")
}

fn demo_image(dir: &std::path::Path) -> std::path::PathBuf {
    let path = dir.join("img.png");
    image::RgbImage::from_pixel(40, 30, image::Rgb([90, 90, 90]))
        .save(&path)
        .unwrap();
    path
}

fn assert_fails_naming(out: &Output, name: &str) {
    assert!(!out.status.success(), "expected failure");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains(name), "stderr does not name {name}: {err}");
    assert!(!err.contains("panicked"), "{err}");
}

#[test]
fn missing_checkpoint_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let img = demo_image(dir.path());
    let ckpt = dir.path().join("nothing.safetensors");
    let out = d3g(&[
        "predict",
        "--checkpoint",
        ckpt.to_str().unwrap(),
        img.to_str().unwrap(),
    ]);
    assert_fails_naming(&out, "nothing.safetensors");
}

#[test]
fn corrupt_and_truncated_checkpoints_are_named() {
    let dir = tempfile::tempdir().unwrap();
    let img = demo_image(dir.path());
    let card = serde_json::json!({
        "model": d3g_model::config::D3gConfig::tiny(), "step": 0, "note": "test"
    });
    let ckpt = dir.path().join("corrupt.safetensors");
    std::fs::write(dir.path().join("corrupt.json"), card.to_string()).unwrap();
    std::fs::write(&ckpt, b"this is not a safetensors file").unwrap();
    let out = d3g(&[
        "predict",
        "--checkpoint",
        ckpt.to_str().unwrap(),
        img.to_str().unwrap(),
    ]);
    assert_fails_naming(&out, "corrupt.safetensors");

    // A valid header announcing more data than the file holds.
    let trunc = dir.path().join("trunc.safetensors");
    std::fs::write(dir.path().join("trunc.json"), card.to_string()).unwrap();
    let header = br#"{"a.weight":{"dtype":"F32","shape":[1000],"data_offsets":[0,4000]}}"#;
    let mut bytes = (header.len() as u64).to_le_bytes().to_vec();
    bytes.extend_from_slice(header);
    bytes.extend_from_slice(&[0u8; 16]);
    std::fs::write(&trunc, bytes).unwrap();
    let out = d3g(&[
        "predict",
        "--checkpoint",
        trunc.to_str().unwrap(),
        img.to_str().unwrap(),
    ]);
    assert_fails_naming(&out, "trunc.safetensors");
}

#[test]
fn checkpoint_without_card_and_bad_card_are_named() {
    let dir = tempfile::tempdir().unwrap();
    let img = demo_image(dir.path());
    let ckpt = dir.path().join("lonely.safetensors");
    std::fs::write(&ckpt, b"x").unwrap();
    let out = d3g(&[
        "predict",
        "--checkpoint",
        ckpt.to_str().unwrap(),
        img.to_str().unwrap(),
    ]);
    assert_fails_naming(&out, "lonely.json");

    let ckpt = dir.path().join("badcard.safetensors");
    std::fs::write(&ckpt, b"x").unwrap();
    std::fs::write(dir.path().join("badcard.json"), "{\"model\": 3}").unwrap();
    let out = d3g(&[
        "predict",
        "--checkpoint",
        ckpt.to_str().unwrap(),
        img.to_str().unwrap(),
    ]);
    assert_fails_naming(&out, "badcard.json");
}

#[test]
fn unreadable_image_is_named() {
    let dir = tempfile::tempdir().unwrap();
    // A real (tiny, untrained) model so that the failure is the image's.
    let varmap = candle_nn::VarMap::new();
    let vb = d3g_train::init::seeded_var_builder(&varmap, 1, &candle_core::Device::Cpu);
    let cfg = d3g_model::config::D3gConfig::tiny();
    d3g_model::d3g::D3g::new(&cfg, vb).unwrap();
    let card = d3g_model::model_files::ModelCard {
        model: cfg,
        step: 0,
        note: "untrained".into(),
    };
    let ckpt = dir.path().join("m.safetensors");
    d3g_model::model_files::save_model(
        &varmap,
        &ckpt,
        &card,
        d3g_model::model_files::Precision::F16,
    )
    .unwrap();
    let bad = dir.path().join("garbage.png");
    std::fs::write(&bad, b"not a png").unwrap();
    let out = d3g(&[
        "predict",
        "--checkpoint",
        ckpt.to_str().unwrap(),
        bad.to_str().unwrap(),
    ]);
    assert_fails_naming(&out, "garbage.png");
    // The same model predicts on a good image of another size, writing all three files.
    let good = demo_image(dir.path());
    let out_dir = dir.path().join("out");
    let out = d3g(&[
        "predict",
        "--checkpoint",
        ckpt.to_str().unwrap(),
        "--out-dir",
        out_dir.to_str().unwrap(),
        "--score-thresh",
        "0",
        good.to_str().unwrap(),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let pred = d3g_plan::PredictionFile::load(&out_dir.join("img.json")).unwrap();
    assert_eq!((pred.width, pred.height), (40, 30));
    assert_eq!(
        pred.objects.len(),
        d3g_model::config::D3gConfig::tiny().detr.num_queries
    );
    for o in &pred.objects {
        assert!(
            o.bbox[0] >= 0.0 && o.bbox[2] <= 40.0 && o.bbox[1] >= 0.0 && o.bbox[3] <= 30.0,
            "{:?}",
            o.bbox
        );
    }
    let overlay = image::open(out_dir.join("img.overlay.png")).unwrap();
    // Small images are enlarged by an integer factor (here 18) so the labels stay readable.
    assert_eq!((overlay.width(), overlay.height()), (40 * 18, 30 * 18));
    let dot = std::fs::read_to_string(out_dir.join("img.dot")).unwrap();
    assert_eq!(dot.matches("->").count(), pred.edges.len());
}

/// The demo view of `fixtures/demo/`: image, depth (`.npz`, cm) and stored prediction.
const DEMO_VIEW: &str = "scene1976_0";

/// The demo checkpoint of `fixtures/demo/` (RGB-D, f16, converted on load) reproduces the
/// prediction stored beside it, that prediction has dependency edges, and `d3g plan` finds a
/// removal sequence for a blocked object.
#[test]
fn demo_checkpoint_reproduces_its_stored_prediction() {
    let demo = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fixtures/demo");
    let file = |ext: &str| demo.join(format!("{DEMO_VIEW}.{ext}"));
    let stored = d3g_plan::PredictionFile::load(&file("json")).unwrap();
    assert!(!stored.edges.is_empty(), "the demo shows dependency edges");
    let dir = tempfile::tempdir().unwrap();
    let thresh = stored.score_thresh.to_string();
    let out = d3g(&[
        "predict",
        "--checkpoint",
        demo.join("d3g-demo.safetensors").to_str().unwrap(),
        "--out-dir",
        dir.path().to_str().unwrap(),
        "--score-thresh",
        &thresh,
        "--depth",
        file("npz").to_str().unwrap(),
        "--depth-unit",
        "cm",
        file("png").to_str().unwrap(),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let fresh =
        d3g_plan::PredictionFile::load(&dir.path().join(format!("{DEMO_VIEW}.json"))).unwrap();
    assert_eq!(fresh.objects.len(), stored.objects.len());
    assert!(
        !fresh.objects.is_empty(),
        "the demo keeps some objects at its threshold"
    );
    for (a, b) in fresh.objects.iter().zip(&stored.objects) {
        assert_eq!(a.label, b.label);
        assert!(
            (a.score - b.score).abs() < 1e-3,
            "{} vs {}",
            a.score,
            b.score
        );
        for k in 0..4 {
            assert!(
                (a.bbox[k] - b.bbox[k]).abs() < 0.05,
                "{:?} vs {:?}",
                a.bbox,
                b.bbox
            );
        }
    }
    assert_eq!(fresh.edges.len(), stored.edges.len());
    for (a, b) in fresh.edges.iter().zip(&stored.edges) {
        assert_eq!((a.blocked, a.blocker), (b.blocked, b.blocker));
        assert!((a.prob - b.prob).abs() < 1e-3, "{} vs {}", a.prob, b.prob);
    }
    // The blocked object: its removal sequence is its blockers.
    let target = stored.edges[0].blocked;
    let out = d3g(&[
        "plan",
        "--prediction",
        file("json").to_str().unwrap(),
        "--target",
        &target.to_string(),
        "--json",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let plan: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(plan["target"]["target"], target);
    let removals = plan["target"]["removals"]
        .as_array()
        .unwrap_or_else(|| panic!("no removal list in {plan}"));
    assert!(!removals.is_empty(), "{plan}");
    // Without its depth file the RGB-D demo refuses to run.
    let out = d3g(&[
        "predict",
        "--checkpoint",
        demo.join("d3g-demo.safetensors").to_str().unwrap(),
        "--out-dir",
        dir.path().to_str().unwrap(),
        file("png").to_str().unwrap(),
    ]);
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("depth"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}
