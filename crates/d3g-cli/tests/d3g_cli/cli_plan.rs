//! `d3g plan` through the binary: text and JSON output on a hand-made prediction, cycle
//! reporting, and clear errors for a bad prediction file and an unknown target.

use std::path::Path;
use std::process::{Command, Output};

use d3g_plan::Edge;
use d3g_plan::{assemble, PredictedObject, PredictionFile};

fn d3g(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_d3g"))
        .args(args)
        .output()
        .expect("run d3g")
}

fn object(category: &str) -> PredictedObject {
    PredictedObject {
        bbox: [0.0, 0.0, 10.0, 10.0],
        label: 1,
        category: category.into(),
        score: 0.9,
    }
}

/// 0 under 1 under 2 (a chain), plus a 2-cycle between 3 and 4 with a weak edge 4 → 3.
fn write_prediction(dir: &Path) -> std::path::PathBuf {
    let mut probs = vec![vec![0.0; 5]; 5];
    probs[0][1] = 0.9;
    probs[1][2] = 0.8;
    probs[3][4] = 0.95;
    probs[4][3] = 0.6;
    let objects = ["box", "can", "cup", "toy", "pen"].map(object).to_vec();
    let pred: PredictionFile = assemble("scene.png", (64, 64), 0.5, 0.5, objects, probs);
    let path = dir.join("scene.json");
    std::fs::write(&path, serde_json::to_string(&pred).unwrap()).unwrap();
    path
}

#[test]
fn plan_json_gives_free_objects_sequence_and_dropped_cycle_edge() {
    let dir = tempfile::tempdir().unwrap();
    let pred = write_prediction(dir.path());
    let out = d3g(&[
        "plan",
        "--prediction",
        pred.to_str().unwrap(),
        "--target",
        "0",
        "--json",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let plan: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(plan["free_now"], serde_json::json!([2, 4]));
    assert_eq!(plan["target"]["removals"], serde_json::json!([2, 1]));
    let dropped: Vec<Edge> = serde_json::from_value(plan["dropped_edges"].clone()).unwrap();
    assert_eq!(
        dropped,
        vec![Edge {
            blocked: 4,
            blocker: 3,
            prob: 0.6
        }]
    );
}

#[test]
fn plan_text_names_objects_and_the_broken_cycle() {
    let dir = tempfile::tempdir().unwrap();
    let pred = write_prediction(dir.path());
    let out = d3g(&[
        "plan",
        "--prediction",
        pred.to_str().unwrap(),
        "--target",
        "0",
    ]);
    assert!(out.status.success());
    let text = String::from_utf8(out.stdout).unwrap();
    assert!(text.contains("free to pick now: #2 cup, #4 pen"), "{text}");
    assert!(
        text.contains("cycle broken: dropped edge #4 pen blocked by #3 toy"),
        "{text}"
    );
    assert!(text.contains("remove #2 cup, #1 can (2 picks)"), "{text}");
    // A higher edge threshold removes the cycle's weak edge and the chain's 0.8 link.
    let out = d3g(&[
        "plan",
        "--prediction",
        pred.to_str().unwrap(),
        "--edge-thresh",
        "0.85",
        "--json",
    ]);
    let plan: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(plan["free_now"], serde_json::json!([1, 2, 4]));
    assert_eq!(plan["dropped_edges"], serde_json::json!([]));
}

#[test]
fn bad_prediction_files_and_unknown_targets_fail_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("broken.json");
    std::fs::write(&bad, "{\"objects\": [").unwrap();
    let out = d3g(&["plan", "--prediction", bad.to_str().unwrap()]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("broken.json"), "{err}");

    let missing = dir.path().join("absent.json");
    let out = d3g(&["plan", "--prediction", missing.to_str().unwrap()]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("absent.json"));

    let pred = write_prediction(dir.path());
    let out = d3g(&[
        "plan",
        "--prediction",
        pred.to_str().unwrap(),
        "--target",
        "9",
    ]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("unknown target id 9") && err.contains("scene.json"),
        "{err}"
    );
}
