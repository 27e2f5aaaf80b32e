//! End to end: `d3g compare` on reports that `d3g eval` wrote from the metrics fixture
//! prints the Table III comparison and writes it as Markdown, CSV and a chart; reports
//! scored otherwise are refused naming both files, and an output onto an input is refused.

use std::path::{Path, PathBuf};

use crate::common::{metrics_fixture as fixture, run as d3g};

fn eval_report(dir: &Path, name: &str, extra: &[&str]) -> PathBuf {
    let json = dir.join(name);
    let input = fixture("synthetic_subsets.jsonl");
    let mut args = vec![
        "eval",
        "--input",
        input.to_str().unwrap(),
        "--json",
        json.to_str().unwrap(),
    ];
    args.extend(extra);
    let out = d3g(&args);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    json
}

#[test]
fn compares_reports_into_markdown_csv_and_a_chart() {
    let dir = tempfile::tempdir().unwrap();
    let a = eval_report(dir.path(), "a.json", &[]);
    let b = eval_report(dir.path(), "b.json", &["--classless"]);
    let md = dir.path().join("table.md");
    let csv = dir.path().join("table.csv");
    let plots = dir.path().join("plots");
    let out = d3g(&[
        "compare",
        a.to_str().unwrap(),
        a.to_str().unwrap(),
        "--name",
        "first",
        "--name",
        "second",
        "--markdown",
        md.to_str().unwrap(),
        "--csv",
        csv.to_str().unwrap(),
        "--plots",
        plots.to_str().unwrap(),
    ]);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        stdout.contains("| first |") && stdout.contains("| second |"),
        "{stdout}"
    );
    assert_eq!(std::fs::read_to_string(&md).unwrap(), stdout);
    let csv_text = std::fs::read_to_string(&csv).unwrap();
    assert_eq!(csv_text.lines().count(), 3, "{csv_text}");
    assert!(csv_text.starts_with("model,source,"), "{csv_text}");
    assert!(plots.join("comparison.png").is_file());

    // Scored otherwise (class-agnostic matching): refused, naming both reports.
    let out = d3g(&["compare", a.to_str().unwrap(), b.to_str().unwrap()]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        stderr.contains("a.json")
            && stderr.contains("b.json")
            && stderr.contains("cannot be compared"),
        "{stderr}"
    );

    // An output onto an input: refused before anything is written.
    let before = std::fs::read(&a).unwrap();
    let out = d3g(&["compare", a.to_str().unwrap(), "--csv", a.to_str().unwrap()]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("would overwrite"));
    assert_eq!(std::fs::read(&a).unwrap(), before);
}
