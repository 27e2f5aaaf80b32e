//! RGB-D end to end through the binary: the `tiny_rgbd` preset trains on the synthetic data's
//! depth, its checkpoint keeps the four-plane stem (depth weights started at zero), and
//! `d3g predict` takes the depth map as a 16-bit PNG in millimetres or an `.npy` in metres
//! (the same prediction either way), refuses an RGB-D model without depth, an RGB model with
//! depth, and a depth map of another size.

use crate::common;

use std::path::Path;
use std::process::Output;

use d3g_data::npz::Npz;
use d3g_plan::PredictionFile;

use common::{d3g, first_file, ok};

fn err(out: Output) -> String {
    assert!(!out.status.success(), "d3g should have failed");
    String::from_utf8_lossy(&out.stderr).into_owned()
}

/// `d3g predict` of `image` with `depth` on the checkpoint `run`, expected to fail: stderr.
fn predict_err(cache: &Path, run: &Path, depth: &Path, image: &Path) -> String {
    err(d3g(
        cache,
        &[
            "predict",
            "--checkpoint",
            run.to_str().unwrap(),
            "--depth",
            depth.to_str().unwrap(),
            image.to_str().unwrap(),
        ],
    ))
}

fn train(cache: &Path, run: &Path, preset: &str) {
    ok(d3g(
        cache,
        &[
            "train",
            "--preset",
            preset,
            "--steps",
            "4",
            "--phase1-steps",
            "2",
            "--eval-every",
            "0",
            "--checkpoint-every",
            "4",
            "--out",
            run.to_str().unwrap(),
        ],
    ));
}

#[test]
fn rgbd_model_trains_and_predicts_with_depth() {
    let tmp = tempfile::tempdir().unwrap();
    let (cache, run) = (tmp.path().join("cache"), tmp.path().join("run"));
    train(&cache, &run, "tiny_rgbd");
    let card: serde_json::Value =
        serde_json::from_slice(&std::fs::read(run.join("model.json")).unwrap()).unwrap();
    let card_text = card.to_string();
    assert!(card_text.contains(r#""input_channels":4"#), "{card_text}");

    // The depth of a synthetic view (cm), as a robot stack would hand it over.
    let rgb = first_file(&cache, |p| p.file_name().is_some_and(|n| n == "0_rgb.png"));
    let npz = rgb.with_file_name("0.npz");
    let depth_cm = Npz::open(&npz).unwrap().array_f32("depth").unwrap();
    let npy = tmp.path().join("depth_m.npy");
    ndarray_npy::write_npy(&npy, &depth_cm.mapv(|d| d / 100.0)).unwrap();
    let png = tmp.path().join("depth_mm.png");
    let (h, w) = depth_cm.dim();
    let mm: Vec<u16> = depth_cm
        .iter()
        .map(|&d| (d * 10.0).round() as u16)
        .collect();
    image::ImageBuffer::<image::Luma<u16>, _>::from_raw(w as u32, h as u32, mm)
        .unwrap()
        .save(&png)
        .unwrap();

    let predict = |depth: &Path, out: &Path| -> PredictionFile {
        ok(d3g(
            &cache,
            &[
                "predict",
                "--checkpoint",
                run.to_str().unwrap(),
                "--score-thresh",
                "0",
                "--depth",
                depth.to_str().unwrap(),
                "--out-dir",
                out.to_str().unwrap(),
                rgb.to_str().unwrap(),
            ],
        ));
        PredictionFile::load(&out.join("0_rgb.json")).unwrap()
    };
    let from_npy = predict(&npy, &tmp.path().join("out_npy"));
    let from_png = predict(&png, &tmp.path().join("out_png"));
    assert!(
        !from_npy.objects.is_empty(),
        "score threshold 0 keeps every query"
    );
    // Millimetre rounding in the PNG moves the normalised depth by at most 0.005; the
    // outputs move accordingly little.
    assert_eq!(from_npy.objects.len(), from_png.objects.len());
    for (a, b) in from_npy.objects.iter().zip(&from_png.objects) {
        assert!((a.score - b.score).abs() < 1e-3, "{a:?} vs {b:?}");
        for (x, y) in a.bbox.iter().zip(&b.bbox) {
            assert!((x - y).abs() < 0.1, "{a:?} vs {b:?}");
        }
    }
    // The depth is used: a flat depth map predicts something else.
    let flat = tmp.path().join("flat.npy");
    ndarray_npy::write_npy(&flat, &depth_cm.mapv(|_| 1.0f32)).unwrap();
    let from_flat = predict(&flat, &tmp.path().join("out_flat"));
    let scores = |p: &PredictionFile| p.objects.iter().map(|o| o.score).collect::<Vec<_>>();
    assert_ne!(scores(&from_flat), scores(&from_npy));

    // No depth for an RGB-D model: a clear error, no output.
    let e = err(d3g(
        &cache,
        &[
            "predict",
            "--checkpoint",
            run.to_str().unwrap(),
            rgb.to_str().unwrap(),
        ],
    ));
    assert!(e.contains("RGB-D") && e.contains("--depth"), "{e}");
    // A depth map of another size.
    let small = tmp.path().join("small.npy");
    ndarray_npy::write_npy(&small, &ndarray::Array2::<f32>::ones((3, 5))).unwrap();
    let e = predict_err(&cache, &run, &small, &rgb);
    assert!(e.contains("small.npy") && e.contains("5×3"), "{e}");
    // An unknown format names the file.
    let txt = tmp.path().join("depth.txt");
    std::fs::write(&txt, "1 2 3").unwrap();
    let e = predict_err(&cache, &run, &txt, &rgb);
    assert!(
        e.contains("depth.txt") && e.contains("unknown depth format"),
        "{e}"
    );

    // An RGB model refuses depth.
    let rgb_run = tmp.path().join("rgb_run");
    train(&cache, &rgb_run, "tiny");
    let e = predict_err(&cache, &rgb_run, &npy, &rgb);
    assert!(e.contains("RGB input only"), "{e}");
}
