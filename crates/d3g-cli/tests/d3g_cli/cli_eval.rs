//! End to end: `d3g eval --input` on the committed fixture prints the table and writes a
//! parseable JSON report; bad input exits non-zero naming the file.

use d3g_metrics::{evaluate_jsonl, EvalConfig, Protocol, Report};

use crate::common::{metrics_fixture as fixture, run as d3g};

#[test]
fn prints_table_and_writes_json() {
    let dir = tempfile::tempdir().unwrap();
    let json = dir.path().join("report.json");
    let input = fixture("synthetic_subsets.jsonl");
    let out = d3g(&[
        "eval",
        "--input",
        input.to_str().unwrap(),
        "--json",
        json.to_str().unwrap(),
    ]);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(stdout.starts_with("protocol: d3g"), "{stdout}");
    for word in ["mAP", "AP_rel", "R@50", "OR", "OP", "IA"] {
        assert!(stdout.lines().nth(1).unwrap().contains(word), "{stdout}");
    }
    for row in ["easy", "medium", "hard", "overall"] {
        assert!(
            stdout.lines().any(|l| l.starts_with(row)),
            "{row} missing: {stdout}"
        );
    }
    let report: Report = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let want = evaluate_jsonl(&input, &EvalConfig::new(Protocol::D3g)).unwrap();
    assert_eq!(report, want);
    assert!(!std::fs::read_dir(dir.path()).unwrap().any(|e| e
        .unwrap()
        .file_name()
        .to_string_lossy()
        .ends_with(".tmp")));
}

#[test]
fn protocol_and_options_reach_the_evaluator() {
    let input = fixture("ex3.jsonl");
    let out = d3g(&[
        "eval",
        "--input",
        input.to_str().unwrap(),
        "--protocol",
        "clean",
        "--score-thresh",
        "0.6",
        "--classless",
    ]);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(stdout.starts_with("protocol: clean"), "{stdout}");
    assert!(
        stdout.contains("score > 0.6") && stdout.contains("classless: yes"),
        "{stdout}"
    );
    let out = d3g(&[
        "eval",
        "--input",
        input.to_str().unwrap(),
        "--protocol",
        "pycoco",
    ]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("pycoco"));
}

#[test]
fn bad_input_exits_nonzero_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("broken.jsonl");
    let good = std::fs::read_to_string(fixture("ex1.jsonl")).unwrap();
    std::fs::write(
        &bad,
        format!("{}{}\n", good, good.trim().replace("0.9,0.8", "0.9,1.8")),
    )
    .unwrap();
    let out = d3g(&["eval", "--input", bad.to_str().unwrap()]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        stderr.contains(&format!("{} line 2", bad.display())),
        "{stderr}"
    );
    assert!(stderr.contains("pred.scores[1]"), "{stderr}");
    assert!(out.stdout.is_empty());

    let out = d3g(&[
        "eval",
        "--input",
        dir.path().join("missing.jsonl").to_str().unwrap(),
    ]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("missing.jsonl"));

    let out = d3g(&["eval"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--input"));
}
