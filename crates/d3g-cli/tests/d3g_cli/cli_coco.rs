//! End to end: `d3g eval --coco-gt --coco-dt --relations` scores COCO files as the library
//! does; `--export-coco DIR` writes COCO files that score as the input they came from; an
//! export never replaces an input; bad COCO input exits non-zero naming the file.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use d3g_metrics::coco_format::{evaluate_coco, read_coco};
use d3g_metrics::{evaluate_jsonl, EvalConfig, Protocol, Report};

fn fixtures() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../fixtures/metrics")
}

/// fixtures/metrics/coco: annotations.json, results.json, relations.json.
fn coco_fixture() -> [PathBuf; 3] {
    let dir = fixtures().join("coco");
    ["annotations.json", "results.json", "relations.json"].map(|name| dir.join(name))
}

fn d3g(args: &[&Path]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_d3g"))
        .args(args)
        .output()
        .expect("run d3g")
}

#[track_caller]
fn ok(out: Output) -> Output {
    assert!(
        out.status.success(),
        "d3g failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// `eval --coco-gt GT --coco-dt DT --relations REL` followed by `more`.
fn eval_coco(files: &[PathBuf; 3], more: &[&Path]) -> Output {
    let mut args: Vec<&Path> = vec![Path::new("eval")];
    for (flag, file) in ["--coco-gt", "--coco-dt", "--relations"].iter().zip(files) {
        args.extend([Path::new(flag), file.as_path()]);
    }
    args.extend(more);
    d3g(&args)
}

fn read_report(path: &Path) -> Report {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

fn exported(dir: &Path) -> [PathBuf; 3] {
    ["annotations.json", "results.json", "relations.json"].map(|name| dir.join(name))
}

#[test]
fn coco_inputs_score_as_the_library_scores_them() {
    let dir = tempfile::tempdir().unwrap();
    let json = dir.path().join("report.json");
    let files = coco_fixture();
    let out = ok(eval_coco(
        &files,
        &[
            Path::new("--json"),
            &json,
            Path::new("--protocol"),
            Path::new("clean"),
        ],
    ));
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.starts_with("protocol: clean"), "{stdout}");
    for row in ["easy", "hard", "overall"] {
        assert!(
            stdout.lines().any(|l| l.starts_with(row)),
            "{row}: {stdout}"
        );
    }
    let [gt, dt, rel] = &files;
    let want = evaluate_coco(gt, dt, rel, &EvalConfig::new(Protocol::Clean)).unwrap();
    assert_eq!(read_report(&json), want);
}

#[test]
fn jsonl_exported_as_coco_scores_the_same() {
    let dir = tempfile::tempdir().unwrap();
    let input = fixtures().join("synthetic_subsets.jsonl");
    let export = dir.path().join("coco");
    let (json_a, json_b) = (dir.path().join("a.json"), dir.path().join("b.json"));
    let out = ok(d3g(&[
        Path::new("eval"),
        Path::new("--input"),
        &input,
        Path::new("--json"),
        &json_a,
        Path::new("--export-coco"),
        &export,
    ]));
    assert!(String::from_utf8_lossy(&out.stderr).contains("relations.json"));
    let files = exported(&export);
    let names: Vec<_> = std::fs::read_dir(&export)
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(names.len(), 3, "{names:?}");
    ok(eval_coco(&files, &[Path::new("--json"), &json_b]));
    let (a, b) = (read_report(&json_a), read_report(&json_b));
    assert_eq!(
        a,
        evaluate_jsonl(&input, &EvalConfig::new(Protocol::D3g)).unwrap()
    );
    assert_eq!(
        serde_json::to_value(&a).unwrap(),
        serde_json::to_value(&b).unwrap()
    );
    // The files are COCO: a ground truth object and a results array.
    let gt: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&files[0]).unwrap()).unwrap();
    assert_eq!(gt["images"].as_array().unwrap().len(), 24);
    assert_eq!(gt["images"][0]["file_name"], "synthetic/0");
    let results: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&files[1]).unwrap()).unwrap();
    assert_eq!(results.as_array().unwrap().len(), 24 * 20);
}

#[test]
fn coco_inputs_export_as_the_records_they_hold() {
    let dir = tempfile::tempdir().unwrap();
    let files = coco_fixture();
    ok(eval_coco(&files, &[Path::new("--export-coco"), dir.path()]));
    let [gt, dt, rel] = &files;
    let [gt2, dt2, rel2] = exported(dir.path());
    assert_eq!(
        read_coco(&gt2, &dt2, &rel2).unwrap(),
        read_coco(gt, dt, rel).unwrap()
    );
    // Again over the export itself, into a new folder: the same bytes.
    let again = dir.path().join("again");
    ok(eval_coco(
        &exported(dir.path()),
        &[Path::new("--export-coco"), &again],
    ));
    for (a, b) in exported(dir.path()).iter().zip(exported(&again)) {
        assert_eq!(std::fs::read(a).unwrap(), std::fs::read(b).unwrap());
    }
}

#[test]
fn an_export_never_replaces_an_input() {
    let dir = tempfile::tempdir().unwrap();
    let copies = exported(dir.path());
    for (from, to) in coco_fixture().iter().zip(&copies) {
        std::fs::copy(from, to).unwrap();
    }
    let before: Vec<Vec<u8>> = copies.iter().map(|p| std::fs::read(p).unwrap()).collect();
    let out = eval_coco(&copies, &[Path::new("--export-coco"), dir.path()]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(stderr.contains("would overwrite"), "{stderr}");
    assert!(out.stdout.is_empty());
    let after: Vec<Vec<u8>> = copies.iter().map(|p| std::fs::read(p).unwrap()).collect();
    assert_eq!(before, after);

    // The --json report may not be one of the export files either.
    let input = fixtures().join("ex1.jsonl");
    let json = dir.path().join("out/results.json");
    let out = d3g(&[
        Path::new("eval"),
        Path::new("--input"),
        &input,
        Path::new("--json"),
        &json,
        Path::new("--export-coco"),
        &dir.path().join("out"),
    ]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(stderr.contains("are the same file"), "{stderr}");
}

#[test]
fn bad_coco_input_exits_nonzero_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let [gt, dt, rel] = coco_fixture();
    let bad = dir.path().join("results.json");
    let text = std::fs::read_to_string(&dt).unwrap();
    std::fs::write(
        &bad,
        text.replacen("\"image_id\": 30", "\"image_id\": 31", 1),
    )
    .unwrap();
    let out = eval_coco(&[gt.clone(), bad.clone(), rel.clone()], &[]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        stderr.contains(&format!("{} [3]", bad.display())),
        "{stderr}"
    );
    assert!(stderr.contains("no image with id 31"), "{stderr}");
    assert!(out.stdout.is_empty());

    // The three COCO flags go together, and not with --input.
    let out = d3g(&[
        Path::new("eval"),
        Path::new("--coco-gt"),
        &gt,
        Path::new("--coco-dt"),
        &dt,
    ]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--relations"));
    let input = fixtures().join("ex1.jsonl");
    let out = eval_coco(&[gt, dt, rel], &[Path::new("--input"), &input]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("cannot be used with"));
}
