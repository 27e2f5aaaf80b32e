//! Outputs of `d3g eval` and `d3g predict` never replace an input or each other, and a
//! failed write leaves no temporary file: through the built binary, on copies of the
//! committed fixtures in temporary folders.

use crate::common;

use std::path::{Path, PathBuf};
use std::process::Output;

use common::{d3g, ok, refused};
use d3g_testkit::copy_tree;

fn fixtures() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../fixtures")
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// Runs `d3g` with a throwaway synthetic-data cache.
fn run(args: &[&str]) -> Output {
    let cache = tempfile::tempdir().unwrap();
    d3g(cache.path(), args)
}

/// Copies the demo model (weights + card) into `dir` as `<name>.safetensors/.json`.
fn demo_model(dir: &Path, name: &str) -> (PathBuf, PathBuf) {
    let demo = fixtures().join("demo");
    std::fs::create_dir_all(dir).unwrap();
    let weights = dir.join(format!("{name}.safetensors"));
    let card = dir.join(format!("{name}.json"));
    std::fs::copy(demo.join("d3g-demo.safetensors"), &weights).unwrap();
    std::fs::copy(demo.join("d3g-demo.json"), &card).unwrap();
    (weights, card)
}

/// A 40×30 RGB image and its 16-bit depth PNG (mm) of the same size.
fn image_with_depth(dir: &Path, stem: &str) -> (PathBuf, PathBuf) {
    std::fs::create_dir_all(dir).unwrap();
    let img = dir.join(format!("{stem}.png"));
    image::RgbImage::from_fn(40, 30, |x, y| {
        image::Rgb([(x * 6) as u8, (y * 8) as u8, 90])
    })
    .save(&img)
    .unwrap();
    let depth = dir.join(format!("{stem}_depth.png"));
    image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_fn(40, 30, |x, y| {
        image::Luma([700 + (x + y) as u16])
    })
    .save(&depth)
    .unwrap();
    (img, depth)
}

/// A manifest of a copy of the committed tiny synthetic tree (in `dir/tree`), written to
/// `dir/manifest.json`.
fn manifest(dir: &Path) -> PathBuf {
    let path = dir.join("manifest.json");
    let root = dir.join("tree");
    copy_tree(&fixtures().join("synth/tiny"), &root);
    ok(run(&[
        "data",
        "build",
        "--root",
        s(&root),
        "--out",
        s(&path),
        "--seed",
        "1",
    ]));
    path
}

#[test]
fn eval_json_may_not_replace_its_input() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::create_dir(dir.path().join("sub")).unwrap();
    let input = dir.path().join("preds.jsonl");
    std::fs::copy(fixtures().join("metrics/ex1.jsonl"), &input).unwrap();
    let before = std::fs::read(&input).unwrap();
    for json in [input.clone(), dir.path().join("sub/../preds.jsonl")] {
        let out = run(&["eval", "--input", s(&input), "--json", s(&json)]);
        refused(&out, &["--json", s(&json), s(&input)]);
        assert!(out.stdout.is_empty(), "refused before scoring");
        assert_eq!(std::fs::read(&input).unwrap(), before);
    }
    // An input at a name like a temporary file's: reports are written through a fresh
    // temporary name, so it is neither refused nor touched.
    let tmp_input = dir.path().join("r.json.tmp");
    std::fs::copy(&input, &tmp_input).unwrap();
    let json = dir.path().join("r.json");
    ok(run(&["eval", "--input", s(&tmp_input), "--json", s(&json)]));
    assert_eq!(std::fs::read(&tmp_input).unwrap(), before);
    assert!(json.is_file());
}

#[test]
fn eval_outputs_may_not_replace_manifest_checkpoint_card_or_each_other() {
    let dir = tempfile::tempdir().unwrap();
    let data = manifest(dir.path());
    let (weights, card) = demo_model(dir.path(), "m");
    let kept: Vec<(PathBuf, Vec<u8>)> = [&data, &weights, &card]
        .iter()
        .map(|p| (p.to_path_buf(), std::fs::read(p).unwrap()))
        .collect();
    let base = ["eval", "--checkpoint", s(&weights), "--data", s(&data)];
    for (flag, output, target, role) in [
        (
            "--predictions",
            "predictions output",
            &data,
            "--data manifest",
        ),
        (
            "--predictions",
            "predictions output",
            &weights,
            "--checkpoint weights",
        ),
        ("--predictions", "predictions output", &card, "model card"),
        ("--json", "--json report", &data, "--data manifest"),
        ("--json", "--json report", &card, "model card"),
    ] {
        let mut args = base.to_vec();
        args.extend([flag, s(target)]);
        let out = run(&args);
        refused(&out, &[output, role, s(target)]);
    }
    // A file of one of the manifest's samples.
    let sample = common::first_file(&dir.path().join("tree"), |p| {
        p.to_string_lossy().ends_with("_rgb.png")
    });
    let sample_bytes = std::fs::read(&sample).unwrap();
    let mut args = base.to_vec();
    args.extend(["--predictions", s(&sample)]);
    refused(
        &run(&args),
        &["predictions output", "sample image", s(&sample)],
    );
    assert_eq!(std::fs::read(&sample).unwrap(), sample_bytes);
    // The checkpoint given by its card names the same card.
    let out = run(&[
        "eval",
        "--checkpoint",
        s(&card),
        "--data",
        s(&data),
        "--json",
        s(&dir.path().join("m.json")),
    ]);
    refused(&out, &["model card"]);
    // The report and the predictions are the same file.
    let both = dir.path().join("out.jsonl");
    let mut args = base.to_vec();
    args.extend(["--predictions", s(&both), "--json", s(&both)]);
    refused(
        &run(&args),
        &["predictions output", "--json report", s(&both)],
    );
    assert!(!both.exists());
    for (path, bytes) in kept {
        assert_eq!(std::fs::read(&path).unwrap(), bytes, "{}", path.display());
    }
}

#[test]
fn eval_input_mode_rejects_checkpoint_mode_flags_and_limit_zero() {
    let input = fixtures().join("metrics/ex1.jsonl");
    for extra in [
        &["--split", "val"][..],
        &["--predictions", "/tmp/never-written.jsonl"],
        &["--limit", "3"],
        &["--batch-size", "4"],
    ] {
        let mut args = vec!["eval", "--input", s(&input)];
        args.extend(extra);
        let out = run(&args);
        let err = refused(&out, &[extra[0], "--input"]);
        assert!(err.contains("cannot be used with"), "{err}");
        assert!(out.stdout.is_empty());
    }
    let out = run(&[
        "eval",
        "--checkpoint",
        "m.safetensors",
        "--data",
        "manifest.json",
        "--limit",
        "0",
    ]);
    refused(&out, &["--limit", "at least 1"]);
}

#[test]
fn failed_report_write_leaves_no_temporary_file() {
    let dir = tempfile::tempdir().unwrap();
    // A non-empty folder where the report goes: the rename into place fails.
    let json = dir.path().join("report.json");
    std::fs::create_dir(&json).unwrap();
    std::fs::write(json.join("keep"), b"x").unwrap();
    let input = fixtures().join("metrics/ex1.jsonl");
    let out = run(&["eval", "--input", s(&input), "--json", s(&json)]);
    refused(&out, &["report.json"]);
    let names: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(names, vec![std::ffi::OsString::from("report.json")]);
}

#[test]
fn predict_outputs_may_not_replace_the_model_card_or_an_image() {
    let dir = tempfile::tempdir().unwrap();
    let (weights, card) = demo_model(dir.path(), "m");
    let card_bytes = std::fs::read(&card).unwrap();
    // m.png next to m.safetensors: its prediction JSON would be m.json, the card.
    let (img, depth) = image_with_depth(dir.path(), "m");
    let out = run(&[
        "predict",
        "--checkpoint",
        s(&weights),
        "--out-dir",
        s(dir.path()),
        "--depth",
        s(&depth),
        s(&img),
    ]);
    refused(&out, &["model card", s(&card), "m.png"]);
    assert_eq!(std::fs::read(&card).unwrap(), card_bytes);
    assert!(!dir.path().join("m.overlay.png").exists());

    // x.png's overlay would be x.overlay.png, itself an input.
    let (x, x_depth) = image_with_depth(&dir.path().join("in"), "x");
    let (xo, xo_depth) = image_with_depth(&dir.path().join("in"), "x.overlay");
    let xo_bytes = std::fs::read(&xo).unwrap();
    let out = run(&[
        "predict",
        "--checkpoint",
        s(&weights),
        "--out-dir",
        s(&dir.path().join("in")),
        "--depth",
        s(&x_depth),
        "--depth",
        s(&xo_depth),
        s(&x),
        s(&xo),
    ]);
    refused(&out, &["overlay", "input image", "x.overlay.png"]);
    assert_eq!(std::fs::read(&xo).unwrap(), xo_bytes);
    assert!(!dir.path().join("in/x.json").exists());
}

#[test]
fn predict_refuses_inputs_whose_outputs_share_a_name() {
    let dir = tempfile::tempdir().unwrap();
    let (weights, _) = demo_model(dir.path(), "m");
    let (a, a_depth) = image_with_depth(&dir.path().join("a"), "x");
    let (b, b_depth) = image_with_depth(&dir.path().join("b"), "x");
    let out_dir = dir.path().join("out");
    let out = run(&[
        "predict",
        "--checkpoint",
        s(&weights),
        "--out-dir",
        s(&out_dir),
        "--depth",
        s(&a_depth),
        "--depth",
        s(&b_depth),
        s(&a),
        s(&b),
    ]);
    refused(&out, &[s(&a), s(&b), "x.json"]);
    assert!(!out_dir.join("x.json").exists());
}

#[test]
fn predict_next_to_its_inputs_writes_and_names_its_outputs() {
    let dir = tempfile::tempdir().unwrap();
    let (weights, card) = demo_model(&dir.path().join("model"), "m");
    let card_bytes = std::fs::read(&card).unwrap();
    let (img, depth) = image_with_depth(&dir.path().join("views"), "view");
    let out = ok(run(&[
        "predict",
        "--checkpoint",
        s(&weights),
        "--out-dir",
        s(&dir.path().join("views")),
        "--depth",
        s(&depth),
        s(&img),
    ]));
    let stdout = String::from_utf8_lossy(&out.stdout);
    for name in ["view.json", "view.overlay.png", "view.dot"] {
        let path = dir.path().join("views").join(name);
        assert!(path.is_file(), "{name} missing");
        assert!(stdout.contains(s(&path)), "{stdout}");
    }
    let left: Vec<_> = std::fs::read_dir(dir.path().join("views"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.ends_with(".tmp"))
        .collect();
    assert!(left.is_empty(), "{left:?}");
    assert_eq!(std::fs::read(&card).unwrap(), card_bytes);
}

#[test]
fn eval_checkpoint_mode_next_to_its_inputs_writes_predictions_and_report() {
    let dir = tempfile::tempdir().unwrap();
    let data = manifest(dir.path());
    let (weights, card) = demo_model(dir.path(), "m");
    let card_bytes = std::fs::read(&card).unwrap();
    let json = dir.path().join("report.json");
    let out = ok(run(&[
        "eval",
        "--checkpoint",
        s(&weights),
        "--data",
        s(&data),
        "--split",
        "train",
        "--limit",
        "2",
        "--json",
        s(&json),
    ]));
    let predictions = dir.path().join("predictions-train.jsonl");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains(s(&predictions)) && err.contains(s(&json)),
        "{err}"
    );
    assert_eq!(
        std::fs::read_to_string(&predictions)
            .unwrap()
            .lines()
            .count(),
        2
    );
    assert!(json.is_file());
    assert_eq!(std::fs::read(&card).unwrap(), card_bytes);
    for entry in std::fs::read_dir(dir.path()).unwrap() {
        let name = entry.unwrap().file_name().to_string_lossy().into_owned();
        assert!(!name.ends_with(".tmp"), "{name} left behind");
    }
}
