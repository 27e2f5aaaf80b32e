//! `d3g-report` on reports made from the metrics fixtures: the tables hold the reports'
//! values, the CSV round-trips them exactly, run folders are read with their
//! configuration and log, and models that were not scored alike are refused.

use std::path::{Path, PathBuf};

use d3g_metrics::{evaluate_jsonl, EvalConfig, ImageRecord, Protocol, Report};
use d3g_report::{Comparison, ReportError, ScoredModel, CHART_FILE};

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../fixtures/metrics")
        .join(name)
}

/// The fixture scored as is, and with every prediction's score halved and its boxes
/// shifted by 3 px (a weaker model on the same data).
fn two_reports(dir: &Path, protocol: Protocol) -> (Report, Report) {
    let cfg = EvalConfig::new(protocol);
    let a = evaluate_jsonl(&fixture("synthetic_subsets.jsonl"), &cfg).unwrap();
    let text = std::fs::read_to_string(fixture("synthetic_subsets.jsonl")).unwrap();
    let weaker: Vec<String> = text
        .lines()
        .map(|l| {
            let mut r: ImageRecord = serde_json::from_str(l).unwrap();
            for s in &mut r.pred.scores {
                *s *= 0.5;
            }
            for b in &mut r.pred.boxes {
                for c in b.iter_mut() {
                    *c += 3.0;
                }
            }
            serde_json::to_string(&r).unwrap()
        })
        .collect();
    let path = dir.join("weaker.jsonl");
    std::fs::write(&path, weaker.join("\n")).unwrap();
    let b = evaluate_jsonl(&path, &cfg).unwrap();
    assert_ne!(a.overall.map_50, b.overall.map_50, "the two models differ");
    (a, b)
}

/// A run folder as `d3g train` leaves it.
fn run_folder(dir: &Path, report: &Report, deformable: bool) -> PathBuf {
    std::fs::create_dir_all(dir).unwrap();
    std::fs::write(
        dir.join("report.json"),
        serde_json::to_string(report).unwrap(),
    )
    .unwrap();
    let detr = match deformable {
        true => r#"{"backbone":{"input_channels":4},"deformable":{"num_feature_levels":4}}"#,
        false => r#"{"backbone":{"input_channels":3}}"#,
    };
    let preset = if deformable {
        "cpu_small_deformable_rgbd"
    } else {
        "cpu_small"
    };
    std::fs::write(
        dir.join("config.json"),
        format!(r#"{{"preset":"{preset}","model":{{"detr":{detr}}}}}"#),
    )
    .unwrap();
    let log = [
        r#"{"kind":"step","step":1,"loss":3.0}"#,
        r#"{"kind":"eval","step":600,"map50":0.1}"#,
        r#"{"kind":"test","step":4200,"train_s":312.5,"map50":0.3}"#,
    ];
    std::fs::write(dir.join("metrics.jsonl"), log.join("\n")).unwrap();
    dir.to_path_buf()
}

#[test]
fn an_rcnn_run_folder_names_its_detector_and_input() {
    let tmp = tempfile::tempdir().unwrap();
    let (a, _) = two_reports(tmp.path(), Protocol::D3g);
    let dir = run_folder(&tmp.path().join("run_rcnn"), &a, false);
    std::fs::write(
        dir.join("config.json"),
        r#"{"preset":"cpu_small_gvmrn_rgbd","rcnn":{"backbone":{"input_channels":4}}}"#,
    )
    .unwrap();
    let model = ScoredModel::load(&dir).unwrap();
    assert_eq!(model.name, "cpu_small_gvmrn_rgbd");
    assert_eq!(model.detector.as_deref(), Some("Mask R-CNN"));
    assert_eq!(model.input.as_deref(), Some("RGB-D"));
}

fn pct(v: Option<f64>) -> String {
    format!("{:.1}", 100.0 * v.unwrap())
}

#[test]
fn tables_hold_every_models_values() {
    let tmp = tempfile::tempdir().unwrap();
    let (a, b) = two_reports(tmp.path(), Protocol::D3g);
    let run = run_folder(&tmp.path().join("run_a"), &a, true);
    let file = tmp.path().join("model_b.json");
    std::fs::write(&file, serde_json::to_string(&b).unwrap()).unwrap();
    let models = vec![
        ScoredModel::load(&run).unwrap(),
        ScoredModel::load(&file).unwrap(),
    ];
    assert_eq!(models[0].name, "cpu_small_deformable_rgbd");
    assert_eq!(models[0].detector.as_deref(), Some("Deformable DETR"));
    assert_eq!(models[0].input.as_deref(), Some("RGB-D"));
    assert_eq!(
        (models[0].steps, models[0].train_s),
        (Some(4200), Some(312.5))
    );
    assert_eq!(models[1].name, "model_b");
    assert_eq!(models[1].detector, None);
    let cmp = Comparison::new(models).unwrap();
    assert_eq!(cmp.group_names(), ["easy", "medium", "hard", "overall"]);
    let md = cmp.to_markdown();
    // Table III row of each model: its preset, detector, input, steps, minutes, then
    // mAP@50, AP_rel, OR and OP of every level in %.
    for (name, report, lead) in [
        (
            "cpu_small_deformable_rgbd",
            &a,
            "Deformable DETR | RGB-D | 4200 | 5.2",
        ),
        ("model_b", &b, "– | – | – | –"),
    ] {
        let mut cells = vec![name.to_string(), lead.to_string()];
        for g in report.subsets.iter().chain([&report.overall]) {
            for v in [g.map_50, g.ap_rel, g.or, g.op] {
                cells.push(pct(v));
            }
        }
        let row = format!("| {} |", cells.join(" | "));
        assert!(md.contains(&row), "missing row {row} in\n{md}");
    }
    assert!(
        md.contains("| Easy mAP@50 | Easy AP_rel | Easy OR | Easy OP |"),
        "{md}"
    );
    let pairs = format!(
        "| model_b | {} | {} | {} | {} | {} | {} |",
        pct(b.overall.edge_ap),
        pct(b.overall.edge_auc),
        pct(b.overall.edge_precision),
        pct(b.overall.edge_recall),
        pct(b.overall.direction_accuracy),
        pct(b.overall.oracle_ap_rel)
    );
    assert!(md.contains(&pairs), "missing {pairs} in\n{md}");
    let bins = &a.subsets[0].confusion.recall_by_size;
    assert!(!bins.is_empty());
    let size_row = format!(
        "| cpu_small_deformable_rgbd | Easy | {} |",
        bins.iter()
            .map(|s| match s.recall() {
                Some(r) => format!("{:.1} ({})", 100.0 * r, s.gt),
                None => format!("– ({})", s.gt),
            })
            .collect::<Vec<_>>()
            .join(" | ")
    );
    assert!(md.contains(&size_row), "missing {size_row} in\n{md}");
}

#[test]
fn the_csv_round_trips_every_value_exactly() {
    let tmp = tempfile::tempdir().unwrap();
    let (a, b) = two_reports(tmp.path(), Protocol::D3g);
    let models = [(&a, "a"), (&b, "b,\"quoted\"")]
        .into_iter()
        .map(|(r, name)| {
            let run = run_folder(&tmp.path().join(name.replace([',', '"'], "_")), r, false);
            let mut m = ScoredModel::load(&run).unwrap();
            m.name = name.to_string();
            m
        })
        .collect();
    let csv = Comparison::new(models).unwrap().to_csv();
    let lines: Vec<&str> = csv.lines().collect();
    assert_eq!(lines.len(), 3);
    let header: Vec<&str> = lines[0].split(',').collect();
    let col = |name: &str| header.iter().position(|h| *h == name).unwrap();
    // Row 2 starts with a quoted name holding a comma and quotes.
    assert!(
        lines[2].starts_with("\"b,\"\"quoted\"\"\","),
        "{}",
        lines[2]
    );
    let row2 = lines[2].replacen("\"b,\"\"quoted\"\"\"", "b", 1);
    for (line, report) in [(lines[1].to_string(), &a), (row2, &b)] {
        let cells: Vec<&str> = line.split(',').collect();
        assert_eq!(cells.len(), header.len());
        let value = |name: &str| cells[col(name)].parse::<f64>().ok();
        assert_eq!(value("easy_map_50"), report.subsets[0].map_50);
        assert_eq!(value("hard_ap_rel"), report.subsets[2].ap_rel);
        assert_eq!(value("overall_op"), report.overall.op);
        assert_eq!(value("overall_oracle_ap_rel"), report.overall.oracle_ap_rel);
        assert_eq!(value("overall_images"), Some(report.overall.images as f64));
        let first_bin = &report.overall.confusion.recall_by_size[0];
        let key = format!(
            "overall_recall_{}_{}px",
            first_bin.min_px,
            first_bin.max_px.unwrap()
        );
        assert_eq!(value(&key), first_bin.recall());
        assert_eq!(value("train_s"), Some(312.5));
    }
}

#[test]
fn models_scored_otherwise_or_on_other_data_are_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let (a, _) = two_reports(tmp.path(), Protocol::D3g);
    let (clean, _) = two_reports(tmp.path(), Protocol::Clean);
    let other_data =
        evaluate_jsonl(&fixture("ex1.jsonl"), &EvalConfig::new(Protocol::D3g)).unwrap();
    let write = |name: &str, r: &Report| {
        let p = tmp.path().join(name);
        std::fs::write(&p, serde_json::to_string(r).unwrap()).unwrap();
        ScoredModel::load(&p).unwrap()
    };
    let base = write("a.json", &a);
    for (name, other, expected) in [
        ("clean.json", &clean, "protocol"),
        ("ex1.json", &other_data, "levels"),
    ] {
        let err = Comparison::new(vec![base.clone(), write(name, other)]).unwrap_err();
        let msg = err.to_string();
        assert!(matches!(err, ReportError::NotComparable { .. }), "{msg}");
        assert!(
            msg.contains("a.json") && msg.contains(name) && msg.contains(expected),
            "{msg}"
        );
    }
    // Same levels, one view fewer: not the same data.
    let mut fewer = a.clone();
    fewer.subsets[1].images -= 1;
    let err = Comparison::new(vec![base.clone(), write("fewer.json", &fewer)]).unwrap_err();
    assert!(err.to_string().contains("not the same data"), "{err}");
    assert!(matches!(Comparison::new(vec![]), Err(ReportError::Empty)));
    let err = Comparison::new(vec![base])
        .unwrap()
        .with_names(&["x".into(), "y".into()]);
    assert!(matches!(
        err,
        Err(ReportError::Names {
            given: 2,
            models: 1
        })
    ));
}

#[test]
fn bad_inputs_are_errors_naming_the_file() {
    let tmp = tempfile::tempdir().unwrap();
    let empty_run = tmp.path().join("unfinished");
    std::fs::create_dir(&empty_run).unwrap();
    let err = ScoredModel::load(&empty_run).unwrap_err();
    assert!(matches!(err, ReportError::NoReport { .. }), "{err}");
    assert!(err.to_string().contains("unfinished"), "{err}");

    let bad = tmp.path().join("bad.json");
    std::fs::write(&bad, "{\"protocol\": 3}").unwrap();
    let err = ScoredModel::load(&bad).unwrap_err().to_string();
    assert!(
        err.contains("bad.json") && err.contains("not an evaluation report"),
        "{err}"
    );

    let missing = tmp.path().join("missing.json");
    let err = ScoredModel::load(&missing).unwrap_err().to_string();
    assert!(err.contains("missing.json"), "{err}");

    let (a, _) = two_reports(tmp.path(), Protocol::D3g);
    let run = run_folder(&tmp.path().join("run"), &a, false);
    std::fs::write(run.join("metrics.jsonl"), "{\"kind\":\"step\"}\nnot json\n").unwrap();
    let err = ScoredModel::load(&run).unwrap_err().to_string();
    assert!(
        err.contains("metrics.jsonl") && err.contains("line 2"),
        "{err}"
    );
}

#[test]
fn the_chart_is_written_into_the_plots_folder() {
    let tmp = tempfile::tempdir().unwrap();
    let (a, b) = two_reports(tmp.path(), Protocol::D3g);
    let models: Vec<ScoredModel> = [("a", &a), ("b", &b)]
        .into_iter()
        .map(|(n, r)| {
            let p = tmp.path().join(format!("{n}.json"));
            std::fs::write(&p, serde_json::to_string(r).unwrap()).unwrap();
            ScoredModel::load(&p).unwrap()
        })
        .collect();
    let cmp = Comparison::new(models).unwrap();
    let chart = cmp.chart();
    assert_eq!(chart.groups, ["Easy", "Medium", "Hard", "Overall"]);
    assert_eq!(chart.panels[1].series[1].1[3], b.overall.ap_rel);
    let plots = tmp.path().join("plots");
    std::fs::create_dir(&plots).unwrap();
    let path = cmp.write_plots(&plots).unwrap();
    assert_eq!(path, plots.join(CHART_FILE));
    let img = image_size(&path);
    assert!(img.0 > 500 && img.1 > 300, "{img:?}");
}

/// Width and height from a PNG's header.
fn image_size(path: &Path) -> (u32, u32) {
    let bytes = std::fs::read(path).unwrap();
    assert_eq!(&bytes[1..4], b"PNG");
    let be = |i: usize| u32::from_be_bytes(bytes[i..i + 4].try_into().unwrap());
    (be(16), be(20))
}
