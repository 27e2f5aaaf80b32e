//! End to end through the built binary with the `tiny` preset: synthetic data → manifest →
//! train (both phases) → test evaluation → predict on a generated image → plan. Asserts that
//! every file exists, parses and agrees with the others — not accuracy.

use crate::common;

use d3g_metrics::ImageRecord;
use d3g_plan::PredictionFile;

use common::{d3g, first_file, ok};

#[test]
fn synth_train_eval_predict_plan() {
    let tmp = tempfile::tempdir().unwrap();
    let cache = tmp.path().join("cache");
    let run = tmp.path().join("run");
    let steps = 12;
    let out = ok(d3g(
        &cache,
        &[
            "train",
            "--preset",
            "tiny",
            "--steps",
            &steps.to_string(),
            "--phase1-steps",
            "6",
            "--eval-every",
            "6",
            "--checkpoint-every",
            "5",
            "--out",
            run.to_str().unwrap(),
            "--json",
        ],
    ));
    let summary: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(summary["steps"], steps);
    assert_eq!(summary["interrupted"], false);
    // stderr is not a terminal here: progress comes as log lines with position, rate and ETA,
    // the last of the training job at its end.
    let stderr = String::from_utf8_lossy(&out.stderr);
    let progress: Vec<&str> = stderr
        .lines()
        .filter(|l| l.starts_with("d3g: train "))
        .collect();
    assert!(
        progress
            .iter()
            .any(|l| l.contains(&format!("{steps}/{steps} (100 %)"))),
        "{stderr}"
    );
    assert!(progress.iter().all(|l| l.contains("it/s ETA")), "{stderr}");
    assert!(
        stderr.lines().any(|l| l.starts_with("d3g: eval ")),
        "{stderr}"
    );

    // Run folder: config, metrics log, checkpoints, best and final weights, report, predictions.
    for f in [
        "config.json",
        "metrics.jsonl",
        "best.safetensors",
        "best.json",
        "model.safetensors",
        "model.json",
        "report.json",
        "predictions.jsonl",
    ] {
        assert!(run.join(f).is_file(), "missing {f}");
    }
    let config: serde_json::Value =
        serde_json::from_slice(&std::fs::read(run.join("config.json")).unwrap()).unwrap();
    assert_eq!(config["preset"], "tiny");
    assert_eq!(config["steps"], steps);

    let log = std::fs::read_to_string(run.join("metrics.jsonl")).unwrap();
    let lines: Vec<serde_json::Value> = log
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let step_lines: Vec<&serde_json::Value> =
        lines.iter().filter(|l| l["kind"] == "step").collect();
    assert_eq!(step_lines.len(), steps);
    for (k, l) in step_lines.iter().enumerate() {
        assert_eq!(l["step"], k + 1);
        assert_eq!(l["phase"], if k < 6 { 1 } else { 2 });
        assert!(l["loss"].as_f64().unwrap().is_finite());
        assert!(l["lr"].as_f64().unwrap() > 0.0);
        assert!(l["it_per_s"].as_f64().unwrap() > 0.0);
        assert!(l["terms"]["loss_ce"].is_number());
        // The relation loss exists only in phase 2.
        assert_eq!(
            l["terms"]["loss_graph"].is_number(),
            k >= 6,
            "step {}",
            k + 1
        );
    }
    let evals: Vec<u64> = lines
        .iter()
        .filter(|l| l["kind"] == "eval")
        .map(|l| l["step"].as_u64().unwrap())
        .collect();
    assert_eq!(evals, vec![6, 12]);
    let test = lines
        .iter()
        .find(|l| l["kind"] == "test")
        .expect("a test line");

    // Checkpoints: the newest two are kept, `latest` points at the final one.
    let ck = run.join("checkpoints");
    assert_eq!(
        std::fs::read_to_string(ck.join("latest")).unwrap().trim(),
        "step-00000012"
    );
    let state: serde_json::Value =
        serde_json::from_slice(&std::fs::read(ck.join("step-00000012/state.json")).unwrap())
            .unwrap();
    assert_eq!(state["step"], steps);
    assert!(ck.join("step-00000012/optim.safetensors").is_file());

    // Predictions: one record per test image, subsets are levels, Q predictions each.
    let jsonl = std::fs::read_to_string(run.join("predictions.jsonl")).unwrap();
    let records: Vec<ImageRecord> = jsonl
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert!(!records.is_empty());
    assert_eq!(test["images"], records.len());
    let q = d3g_model::config::D3gConfig::tiny().detr.num_queries;
    for r in &records {
        assert!(
            matches!(
                r.subset.as_deref(),
                Some("trivial" | "easy" | "medium" | "hard")
            ),
            "{:?}",
            r.subset
        );
        assert_eq!(r.pred.boxes.len(), q);
        assert_eq!(r.pred.graph.len(), q);
        assert_eq!(r.gt.graph.len(), r.gt.boxes.len());
    }
    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(run.join("report.json")).unwrap()).unwrap();
    assert_eq!(report["overall"]["images"], records.len());
    // Scoring the JSONL again gives the same report.
    let rescored = d3g_metrics::evaluate_jsonl(
        &run.join("predictions.jsonl"),
        &d3g_metrics::EvalConfig::new(d3g_metrics::Protocol::D3g),
    )
    .unwrap();
    assert_eq!(serde_json::to_value(&rescored).unwrap(), report);

    // Predict on a generated image with the run folder as checkpoint, keeping every query.
    let image = first_file(&cache, |p| p.extension().is_some_and(|e| e == "png"));
    let pred_dir = tmp.path().join("pred");
    ok(d3g(
        &cache,
        &[
            "predict",
            "--checkpoint",
            run.to_str().unwrap(),
            "--out-dir",
            pred_dir.to_str().unwrap(),
            "--score-thresh",
            "0",
            "--edge-thresh",
            "0.5",
            image.to_str().unwrap(),
        ],
    ));
    let stem = image.file_stem().unwrap().to_string_lossy().into_owned();
    let pred = PredictionFile::load(&pred_dir.join(format!("{stem}.json"))).unwrap();
    assert_eq!(pred.objects.len(), q);
    for o in &pred.objects {
        assert_eq!(
            Some(o.category.as_str()),
            d3g_data::categories::name(o.label).or(Some("unknown"))
        );
    }
    for e in &pred.edges {
        assert!(pred.edge_probs[e.blocked][e.blocker] >= 0.5);
    }
    assert!(pred_dir.join(format!("{stem}.overlay.png")).is_file());
    let dot = std::fs::read_to_string(pred_dir.join(format!("{stem}.dot"))).unwrap();
    assert_eq!(dot.matches("->").count(), pred.edges.len());

    // Plan: free objects agree with the prediction's own list when the graph is acyclic.
    let json = pred_dir.join(format!("{stem}.json"));
    let out = ok(d3g(
        &cache,
        &[
            "plan",
            "--prediction",
            json.to_str().unwrap(),
            "--target",
            "0",
            "--json",
        ],
    ));
    let plan: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let removals: Vec<usize> = serde_json::from_value(plan["target"]["removals"].clone()).unwrap();
    assert!(!removals.contains(&0));
    if plan["dropped_edges"].as_array().unwrap().is_empty() {
        assert_eq!(plan["free_now"], serde_json::to_value(&pred.free).unwrap());
    }
}
