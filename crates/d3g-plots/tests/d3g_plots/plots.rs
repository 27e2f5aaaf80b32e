//! The written pictures: every file exists, PNGs decode at the documented size and are not
//! blank, SVGs are SVG with drawn paths; empty curves and logs still give a chart with a
//! note; metrics logs are read as the trainer writes them.

use std::collections::HashSet;
use std::path::{Path, PathBuf};

use d3g_metrics::{
    evaluate_jsonl, EvalConfig, Evaluator, GroundTruth, ImageRecord, Prediction, Protocol, Report,
};
use d3g_plots::{write_eval_plots, write_training_curves, PlotError, TrainingLog};

fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../fixtures/metrics")
        .join(name)
}

/// Decodes a PNG, checks its size, and returns its distinct colours.
#[track_caller]
fn png_colours(path: &Path, size: (u32, u32)) -> HashSet<[u8; 3]> {
    let img = image::open(path)
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
        .to_rgb8();
    assert_eq!(img.dimensions(), size, "{}", path.display());
    img.pixels().map(|p| p.0).collect()
}

#[track_caller]
fn check_png(path: &Path, size: (u32, u32)) -> HashSet<[u8; 3]> {
    let colours = png_colours(path, size);
    assert!(
        colours.len() > 20,
        "{}: {} colours, looks blank",
        path.display(),
        colours.len()
    );
    colours
}

#[track_caller]
fn check_svg(path: &Path) -> String {
    let svg = std::fs::read_to_string(path).unwrap();
    assert!(svg.starts_with("<svg"), "{}", path.display());
    assert!(svg.trim_end().ends_with("</svg>"), "{}", path.display());
    assert!(
        svg.contains("<polyline") || svg.contains("<path") || svg.contains("<rect"),
        "{}: nothing drawn",
        path.display()
    );
    svg
}

#[track_caller]
fn no_temporary_left(dir: &Path) {
    for e in std::fs::read_dir(dir).unwrap() {
        let name = e.unwrap().file_name();
        assert!(!name.to_string_lossy().ends_with(".tmp"), "{name:?} left");
    }
}

fn report(name: &str) -> Report {
    evaluate_jsonl(&fixture(name), &EvalConfig::new(Protocol::D3g)).unwrap()
}

#[test]
fn eval_plots_of_the_subsets_fixture() {
    let report = report("synthetic_subsets.jsonl");
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("plots");
    let written = write_eval_plots(&report, &out).unwrap();
    let names: Vec<String> = written
        .iter()
        .map(|p| p.file_name().unwrap().to_string_lossy().into_owned())
        .collect();
    assert_eq!(
        names,
        [
            "pr_ap_rel.png",
            "pr_ap_rel.svg",
            "pr_map50.png",
            "pr_map50.svg",
            "per_class_ap.png",
            "per_class_ap.svg",
        ]
    );
    for p in &written {
        assert!(p.is_file() && p.starts_with(&out), "{}", p.display());
    }
    // The difficulty levels keep their colours: easy green, medium orange, hard red.
    for name in ["pr_ap_rel.png", "pr_map50.png"] {
        let colours = check_png(&out.join(name), (1000, 760));
        for c in [[44, 160, 44], [255, 127, 14], [214, 39, 40], [34, 34, 34]] {
            assert!(colours.contains(&c), "{name}: no {c:?}");
        }
    }
    let colours = check_png(&out.join("per_class_ap.png"), (1000, 700));
    assert!(colours.contains(&[31, 119, 180]) && colours.contains(&[255, 127, 14]));
    for name in ["pr_ap_rel.svg", "pr_map50.svg"] {
        let svg = check_svg(&out.join(name));
        assert!(svg.contains("<polyline"), "{name}: no line");
        assert!(svg.contains("overall"), "{name}: no legend");
    }
    let svg = check_svg(&out.join("per_class_ap.svg"));
    assert!(svg.contains("<rect") && svg.contains("AP@[.50:.95]"));
    assert!(check_svg(&out.join("pr_map50.svg")).contains("mAP@50 71.6%"));
    no_temporary_left(&out);
    // Writing again replaces the files.
    assert_eq!(write_eval_plots(&report, &out).unwrap(), written);
    no_temporary_left(&out);
}

fn record(gt_boxes: usize, graph_edge: bool) -> ImageRecord {
    let boxes: Vec<[f64; 4]> = (0..gt_boxes)
        .map(|i| {
            let x = 120.0 * i as f64;
            [x, 0.0, x + 100.0, 100.0]
        })
        .collect();
    let n = boxes.len();
    let mut graph = vec![vec![0u8; n]; n];
    if graph_edge && n >= 2 {
        graph[0][1] = 1;
    }
    ImageRecord {
        image_id: "case".into(),
        subset: None,
        gt: GroundTruth {
            boxes: boxes.clone(),
            labels: (0..n as u32).collect(),
            graph,
        },
        pred: Prediction {
            boxes,
            labels: (0..n as u32).collect(),
            scores: vec![0.9; n],
            graph: vec![vec![0.0; n]; n],
        },
    }
}

#[test]
fn empty_curves_still_give_a_chart_with_a_note() {
    // Two objects and no relation: the AP_rel chart has no line and says why.
    let mut ev = Evaluator::new(EvalConfig::new(Protocol::Clean));
    ev.add(&record(2, false)).unwrap();
    let report = ev.finish().unwrap();
    assert!(report.overall.ap_rel_curve.is_empty());
    let dir = tempfile::tempdir().unwrap();
    write_eval_plots(&report, dir.path()).unwrap();
    check_png(&dir.path().join("pr_ap_rel.png"), (1000, 760));
    let svg = check_svg(&dir.path().join("pr_ap_rel.svg"));
    assert!(svg.contains("no GT relation in any group"), "{svg}");
    assert!(svg.contains("overall: no GT relation, no curve"));
    // The detections are perfect: the mAP@50 chart has its line.
    let svg = check_svg(&dir.path().join("pr_map50.svg"));
    assert!(!svg.contains("no GT object in any group"));

    // No GT object and no detection at all: every chart is still written, with notes.
    let mut ev = Evaluator::new(EvalConfig::new(Protocol::D3g));
    ev.add(&record(0, false)).unwrap();
    let report = ev.finish().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let written = write_eval_plots(&report, dir.path()).unwrap();
    assert_eq!(written.len(), 6);
    assert!(check_svg(&dir.path().join("pr_map50.svg")).contains("no GT object in any group"));
    assert!(check_svg(&dir.path().join("per_class_ap.svg")).contains("no class"));
    check_png(&dir.path().join("per_class_ap.png"), (1000, 700));
}

#[test]
fn per_class_chart_widens_with_the_classes() {
    let mut ev = Evaluator::new(EvalConfig::new(Protocol::D3g));
    ev.add(&record(40, true)).unwrap();
    let report = ev.finish().unwrap();
    assert_eq!(report.overall.per_class.len(), 40);
    let dir = tempfile::tempdir().unwrap();
    write_eval_plots(&report, dir.path()).unwrap();
    check_png(&dir.path().join("per_class_ap.png"), (160 + 34 * 40, 700));
}

/// A log as the trainer writes it: 60 steps, phase 2 from step 40 (logged as step 41),
/// validations every 20 steps, the test at the end.
fn metrics_log() -> String {
    let mut s = String::new();
    for step in 1..=60u64 {
        let phase = if step <= 40 { 1 } else { 2 };
        let loss = 30.0 / (step as f64).sqrt();
        let graph = if phase == 2 { 0.7 } else { 0.0 };
        s.push_str(&format!(
            "{{\"kind\":\"step\",\"step\":{step},\"phase\":{phase},\"loss\":{loss},\"lr\":0.0001,\
             \"terms\":{{\"loss_ce\":{},\"loss_bbox\":{},\"loss_giou\":{},\"loss_graph\":{graph},\
             \"loss_ce_0\":9.0,\"class_error\":50.0}}}}\n",
            loss / 4.0,
            loss / 40.0,
            loss / 10.0
        ));
        if step % 20 == 0 {
            s.push_str(&format!(
                "{{\"kind\":\"eval\",\"split\":\"val\",\"step\":{step},\"images\":10,\
                 \"map50\":{},\"ap_rel\":{},\"edge_ap\":null}}\n",
                step as f64 / 100.0,
                step as f64 / 200.0
            ));
        }
    }
    s.push_str("{\"kind\":\"test\",\"step\":60,\"images\":10,\"map50\":0.55,\"ap_rel\":0.25}\n");
    s
}

#[test]
fn training_log_is_read_as_written() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("metrics.jsonl");
    // A resume re-logs steps 59 and 60; a kill cut the last line short.
    let mut text = metrics_log();
    text.push_str("{\"kind\":\"step\",\"step\":59,\"phase\":2,\"loss\":1.5,\"terms\":{}}\n");
    text.push_str("{\"kind\":\"step\",\"step\":60,\"pha");
    std::fs::write(&path, &text).unwrap();
    let log = TrainingLog::read(&path).unwrap();
    assert_eq!(log.loss.len(), 60);
    assert_eq!(log.loss[&59], 1.5);
    assert_eq!(log.phase2_from, Some(41));
    assert_eq!(log.eval.len(), 3);
    assert_eq!(log.eval[&40], (0.4, 0.2));
    assert_eq!(log.eval_split.as_deref(), Some("val"));
    assert_eq!(log.test, Some((60, 0.55, 0.25)));
    let names: Vec<&str> = log.terms.keys().map(String::as_str).collect();
    assert_eq!(names, ["loss_bbox", "loss_ce", "loss_giou", "loss_graph"]);
}

#[test]
fn training_curves_png() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("metrics.jsonl");
    std::fs::write(&path, metrics_log()).unwrap();
    let out = dir.path().join("run/curves.png");
    write_training_curves(&path, &out).unwrap();
    let colours = check_png(&out, (1300, 1000));
    // loss (blue), loss_ce (orange), mAP@50 (blue) and AP_rel (red) are drawn.
    for c in [[31, 119, 180], [255, 127, 14], [214, 39, 40]] {
        assert!(colours.contains(&c), "no {c:?}");
    }
    no_temporary_left(out.parent().unwrap());
}

#[test]
fn interrupted_and_empty_logs_still_give_curves() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("metrics.jsonl");
    // Steps only, no validation yet.
    let steps: String = metrics_log()
        .lines()
        .take(10)
        .map(|l| format!("{l}\n"))
        .collect();
    std::fs::write(&path, steps).unwrap();
    let out = dir.path().join("curves.png");
    write_training_curves(&path, &out).unwrap();
    check_png(&out, (1300, 1000));
    // Nothing logged at all.
    std::fs::write(&path, "").unwrap();
    write_training_curves(&path, &out).unwrap();
    check_png(&out, (1300, 1000));
}

#[test]
fn bad_logs_are_errors_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("nope.jsonl");
    let err = write_training_curves(&missing, &dir.path().join("c.png")).unwrap_err();
    assert!(matches!(err, PlotError::Io { .. }));
    assert!(err.to_string().contains("nope.jsonl"), "{err}");

    let path = dir.path().join("metrics.jsonl");
    std::fs::write(
        &path,
        "{\"kind\":\"step\",\"step\":1,\"loss\":2}\nnot json\n{}\n",
    )
    .unwrap();
    let err = TrainingLog::read(&path).unwrap_err().to_string();
    assert!(err.contains("metrics.jsonl line 2"), "{err}");

    std::fs::write(&path, "{\"kind\":\"eval\",\"map50\":0.5}\n").unwrap();
    let err = TrainingLog::read(&path).unwrap_err().to_string();
    assert!(err.contains("line 1") && err.contains("step"), "{err}");
    assert!(!dir.path().join("c.png").exists());
}
