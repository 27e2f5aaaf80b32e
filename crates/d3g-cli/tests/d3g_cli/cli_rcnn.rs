//! End to end through the built binary with an R-CNN baseline preset (`tiny_ggnn`):
//! synthetic data → train (both stages, checkpoints) → test report → `d3g eval` of the run
//! folder (the R-CNN model card is recognised) → `d3g compare` of the run; `--resume` of
//! the finished run; flags that do not apply to the R-CNN presets are refused.

use crate::common;

use d3g_metrics::ImageRecord;

use common::{d3g, ok, refused};

#[test]
fn rcnn_preset_trains_evaluates_and_compares() {
    let tmp = tempfile::tempdir().unwrap();
    let cache = tmp.path().join("cache");
    let run = tmp.path().join("run");
    let out = ok(d3g(
        &cache,
        &[
            "train",
            "--preset",
            "tiny_ggnn",
            "--steps",
            "6",
            "--phase1-steps",
            "3",
            "--checkpoint-every",
            "2",
            "--out",
            run.to_str().unwrap(),
            "--json",
        ],
    ));
    let summary: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(
        (summary["steps"].as_u64(), summary["interrupted"].as_bool()),
        (Some(6), Some(false))
    );
    for file in [
        "config.json",
        "model.safetensors",
        "model.json",
        "report.json",
        "predictions.jsonl",
        "metrics.jsonl",
    ] {
        assert!(run.join(file).is_file(), "{file} missing");
    }
    let card: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("model.json")).unwrap()).unwrap();
    assert!(card["rcnn"]["relation"]["ggnn"].is_object(), "{card}");
    assert_eq!(card["step"], 6);
    let config: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("config.json")).unwrap()).unwrap();
    assert_eq!(config["preset"], "tiny_ggnn");
    let records: Vec<ImageRecord> = std::fs::read_to_string(run.join("predictions.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert!(!records.is_empty());
    for r in &records {
        let n = r.pred.boxes.len();
        assert!(n <= 50, "at most the detector's 50 detections");
        assert_eq!(r.pred.graph.len(), n);
    }

    // `d3g eval` takes the run folder and finds the R-CNN model.
    let manifest = common::first_file(&cache, |p| p.ends_with("manifest.json"));
    let preds = tmp.path().join("eval.jsonl");
    let report = tmp.path().join("eval.json");
    ok(d3g(
        &cache,
        &[
            "eval",
            "--checkpoint",
            run.to_str().unwrap(),
            "--data",
            manifest.to_str().unwrap(),
            "--predictions",
            preds.to_str().unwrap(),
            "--json",
            report.to_str().unwrap(),
        ],
    ));
    // The same weights, the same test split: the same records as the run's final report.
    assert_eq!(
        std::fs::read_to_string(&preds).unwrap(),
        std::fs::read_to_string(run.join("predictions.jsonl")).unwrap()
    );

    // The run stands in `d3g compare` beside itself.
    let out = ok(d3g(
        &cache,
        &["compare", run.to_str().unwrap(), report.to_str().unwrap()],
    ));
    let table = String::from_utf8_lossy(&out.stdout);
    assert!(table.contains("mAP@50") || table.contains("mAP"), "{table}");

    // Resuming the finished run does nothing new and succeeds.
    let out = ok(d3g(
        &cache,
        &["train", "--resume", run.to_str().unwrap(), "--json"],
    ));
    let summary: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(summary["steps"], 6);

    // A new run whose outputs would replace its inputs is refused before it starts: here
    // its final weights onto its initial ones.
    let weights = run.join("model.safetensors");
    let before = std::fs::read(&weights).unwrap();
    let out = d3g(
        &cache,
        &[
            "train",
            "--preset",
            "tiny_vmrn",
            "--init-weights",
            weights.to_str().unwrap(),
            "--out",
            run.to_str().unwrap(),
        ],
    );
    refused(&out, &["--init-weights", "model.safetensors"]);
    assert_eq!(std::fs::read(&weights).unwrap(), before);

    // Flags of D3G's engine are refused for the R-CNN presets, naming the flag.
    for (flag, value) in [("--dtype", "f16"), ("--workers", "2")] {
        let out = d3g(&cache, &["train", "--preset", "tiny_vmrn", flag, value]);
        refused(&out, &[flag, "tiny_vmrn"]);
    }
}
