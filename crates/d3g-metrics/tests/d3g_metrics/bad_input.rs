//! Bad input never panics: every problem comes back as a `MetricsError` naming the file,
//! the line and the field; degenerate but valid datasets give `None` with a note.

use std::path::{Path, PathBuf};

use d3g_metrics::{
    evaluate_jsonl, read_jsonl, EvalConfig, Evaluator, ImageRecord, MetricsError, Protocol,
};

const GOOD: &str = r#"{"image_id":"a","gt":{"boxes":[[0,0,10,10],[20,0,30,10]],"labels":[1,2],"graph":[[0,1],[0,0]]},"pred":{"boxes":[[0,0,10,10]],"labels":[1],"scores":[0.9],"graph":[[0.0]]}}"#;

fn write(dir: &Path, name: &str, body: &str) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, body).unwrap();
    p
}

/// Evaluates `GOOD` then `bad` (line 2) and returns the error message.
fn error_for(bad: &str) -> (MetricsError, String, PathBuf) {
    let dir = tempfile::tempdir().unwrap();
    let path = write(dir.path(), "preds.jsonl", &format!("{GOOD}\n{bad}\n"));
    let err = evaluate_jsonl(&path, &EvalConfig::new(Protocol::D3g)).unwrap_err();
    let msg = err.to_string();
    (err, msg, path)
}

/// `GOOD` with `from` replaced by `to`.
fn edited(from: &str, to: &str) -> String {
    assert!(GOOD.contains(from), "{from}");
    GOOD.replacen(from, to, 1)
}

#[track_caller]
fn check(bad: &str, field: &str, problem: &str) {
    let (err, msg, path) = error_for(bad);
    assert!(matches!(err, MetricsError::InvalidRecord { .. }), "{msg}");
    assert!(msg.contains(&format!("{} line 2", path.display())), "{msg}");
    assert!(msg.contains(&format!("`{field}`")), "{msg}");
    assert!(msg.contains(problem), "{msg}");
}

#[test]
fn each_bad_field_is_named_with_its_line() {
    check(
        &edited(
            "[[0,0,10,10]],\"labels\":[1],",
            "[[10,0,0,10]],\"labels\":[1],",
        ),
        "pred.boxes[0]",
        "x2 < x1",
    );
    check(
        &edited("[20,0,30,10]", "[20,0,30,-10]"),
        "gt.boxes[1]",
        "y2 < y1",
    );
    check(
        &edited("\"scores\":[0.9]", "\"scores\":[1.5]"),
        "pred.scores[0]",
        "outside [0, 1]",
    );
    check(
        &edited("\"scores\":[0.9]", "\"scores\":[-0.1]"),
        "pred.scores[0]",
        "outside [0, 1]",
    );
    check(
        &edited("\"scores\":[0.9]", "\"scores\":[0.9,0.8]"),
        "pred.scores",
        "has 2 entries but pred.boxes has 1",
    );
    check(
        &edited("\"labels\":[1,2]", "\"labels\":[1]"),
        "gt.labels",
        "has 1 entries but gt.boxes has 2",
    );
    check(
        &edited("\"labels\":[1],", "\"labels\":[],"),
        "pred.labels",
        "has 0 entries",
    );
    check(
        &edited("\"graph\":[[0,1],[0,0]]", "\"graph\":[[0,1]]"),
        "gt.graph",
        "1 rows but there are 2 boxes",
    );
    check(
        &edited("\"graph\":[[0,1],[0,0]]", "\"graph\":[[0,1],[0]]"),
        "gt.graph[1]",
        "ragged",
    );
    check(
        &edited("\"graph\":[[0,1],[0,0]]", "\"graph\":[[0,3],[0,0]]"),
        "gt.graph[0][1]",
        "expected 0 or 1",
    );
    check(
        &edited("\"graph\":[[0.0]]", "\"graph\":[[0.0,0.5]]"),
        "pred.graph[0]",
        "ragged",
    );
    check(
        &edited("\"graph\":[[0.0]]", "\"graph\":[]"),
        "pred.graph",
        "0 rows",
    );
    check(
        &edited("\"graph\":[[0.0]]", "\"graph\":[[2.0]]"),
        "pred.graph[0][0]",
        "outside [0, 1]",
    );
}

#[test]
fn nan_values_are_rejected() {
    // JSON has no NaN literal: it is a malformed line
    let (err, msg, path) = error_for(&edited("\"scores\":[0.9]", "\"scores\":[NaN]"));
    assert!(matches!(err, MetricsError::Json { .. }), "{msg}");
    assert!(msg.contains(&format!("{} line 2", path.display())), "{msg}");
    // through the library API NaN can arrive: it is named
    let mut r: ImageRecord = serde_json::from_str(GOOD).unwrap();
    r.pred.scores[0] = f64::NAN;
    let mut ev = Evaluator::new(EvalConfig::new(Protocol::D3g));
    let msg = ev.add(&r).unwrap_err().to_string();
    assert!(
        msg.contains("record 1") && msg.contains("`pred.scores[0]`") && msg.contains("NaN"),
        "{msg}"
    );
    let mut r: ImageRecord = serde_json::from_str(GOOD).unwrap();
    r.pred.graph[0][0] = f64::NAN;
    let msg = ev.add(&r).unwrap_err().to_string();
    assert!(
        msg.contains("`pred.graph[0][0]`") && msg.contains("NaN"),
        "{msg}"
    );
    let mut r: ImageRecord = serde_json::from_str(GOOD).unwrap();
    r.gt.boxes[0][1] = f64::INFINITY;
    let msg = ev.add(&r).unwrap_err().to_string();
    assert!(
        msg.contains("`gt.boxes[0]`") && msg.contains("non-finite"),
        "{msg}"
    );
}

#[test]
fn malformed_lines_name_file_and_line() {
    for (bad, want) in [
        ("{\"image_id\": \"x\", ", "EOF"),
        ("not json", "expected"),
        (
            &edited(",\"scores\":[0.9]", "") as &str,
            "missing field `scores`",
        ),
        (
            &edited("\"labels\":[1,2]", "\"labels\":[1,-2]") as &str,
            "invalid value",
        ),
    ] {
        let (err, msg, path) = error_for(bad);
        assert!(matches!(err, MetricsError::Json { .. }), "{msg}");
        assert!(
            msg.contains(&format!("{} line 2: malformed JSON record", path.display())),
            "{msg}"
        );
        assert!(msg.contains(want), "{msg}");
        assert!(!msg.contains("line 1 column"), "{msg}");
    }
}

#[test]
fn empty_and_missing_files() {
    let dir = tempfile::tempdir().unwrap();
    for body in ["", "\n\n  \n"] {
        let path = write(dir.path(), "empty.jsonl", body);
        let err = evaluate_jsonl(&path, &EvalConfig::new(Protocol::D3g)).unwrap_err();
        assert!(matches!(err, MetricsError::EmptyFile { .. }));
        assert!(err.to_string().contains(&path.display().to_string()));
    }
    let path = dir.path().join("nope.jsonl");
    let err = evaluate_jsonl(&path, &EvalConfig::new(Protocol::D3g)).unwrap_err();
    assert!(matches!(err, MetricsError::Io { .. }));
    assert!(err.to_string().contains("nope.jsonl"), "{err}");
    // The OS error is the source, not repeated in the message.
    let source = std::error::Error::source(&err).expect("the OS error");
    assert!(
        source.downcast_ref::<std::io::Error>().is_some(),
        "{source}"
    );
    assert!(!err.to_string().contains(&source.to_string()), "{err}");
    let err = Evaluator::new(EvalConfig::new(Protocol::D3g))
        .finish()
        .unwrap_err();
    assert!(matches!(err, MetricsError::NoImages));
    // blank lines between records are fine and do not shift line numbers
    let path = write(
        dir.path(),
        "gaps.jsonl",
        &format!(
            "\n{GOOD}\n\n{}\n",
            edited("\"scores\":[0.9]", "\"scores\":[9]")
        ),
    );
    let err = evaluate_jsonl(&path, &EvalConfig::new(Protocol::D3g))
        .unwrap_err()
        .to_string();
    assert!(err.contains("gaps.jsonl line 4"), "{err}");
}

#[test]
fn invalid_settings_are_reported() {
    let mut cfg = EvalConfig::new(Protocol::D3g);
    cfg.score_thresh = 1.5;
    let r: ImageRecord = serde_json::from_str(GOOD).unwrap();
    let mut ev = Evaluator::new(cfg.clone());
    let err = ev.add(&r).unwrap_err();
    assert!(
        matches!(
            err,
            MetricsError::Config {
                field: "score_thresh",
                ..
            }
        ),
        "{err}"
    );
    assert!(Evaluator::new(cfg).finish().is_err());
}

#[test]
fn no_gt_relation_or_object_gives_undefined_metrics_not_a_crash() {
    let dir = tempfile::tempdir().unwrap();
    let no_rel = edited("\"graph\":[[0,1],[0,0]]", "\"graph\":[[0,0],[0,0]]");
    let path = write(dir.path(), "norel.jsonl", &format!("{no_rel}\n"));
    for protocol in [Protocol::D3g, Protocol::Clean] {
        let report = evaluate_jsonl(&path, &EvalConfig::new(protocol)).unwrap();
        let g = &report.overall;
        assert_eq!(
            (g.ap_rel, g.phrase_ap, g.recall_at_k, g.score),
            (None, None, None, None)
        );
        assert!(
            g.notes.iter().any(|n| n.contains("no GT relation")),
            "{:?}",
            g.notes
        );
        assert!(g.map.is_some() && g.or.is_some());
        assert!(report.to_table().contains("note (overall): no GT relation"));
    }
    let empty_gt = r#"{"image_id":"e","gt":{"boxes":[],"labels":[],"graph":[]},"pred":{"boxes":[[0,0,5,5]],"labels":[3],"scores":[0.7],"graph":[[0]]}}"#;
    let path = write(dir.path(), "nogt.jsonl", &format!("{empty_gt}\n"));
    let g = evaluate_jsonl(&path, &EvalConfig::new(Protocol::D3g))
        .unwrap()
        .overall;
    assert_eq!((g.map, g.ap_rel, g.or, g.ia), (None, None, None, None));
    assert_eq!(g.notes.len(), 3, "{:?}", g.notes);
}

#[test]
fn a_byte_order_mark_is_not_an_error() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = EvalConfig::new(Protocol::D3g);
    let plain = evaluate_jsonl(&write(dir.path(), "plain.jsonl", GOOD), &cfg).unwrap();
    let bom = write(dir.path(), "bom.jsonl", &format!("\u{feff}{GOOD}\n"));
    let with_bom = evaluate_jsonl(&bom, &cfg).unwrap();
    assert_eq!(
        serde_json::to_string(&with_bom).unwrap(),
        serde_json::to_string(&plain).unwrap()
    );
    // Only at the start of the file: elsewhere it is bad JSON, named with its line.
    let late = write(
        dir.path(),
        "late.jsonl",
        &format!("{GOOD}\n\u{feff}{GOOD}\n"),
    );
    let msg = evaluate_jsonl(&late, &cfg).unwrap_err().to_string();
    assert!(msg.contains("late.jsonl line 2"), "{msg}");
}

#[test]
fn records_read_first_are_refused_as_the_file_is() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = EvalConfig::new(Protocol::D3g);
    let same_error = |path: &Path, err: MetricsError| {
        let want = evaluate_jsonl(path, &cfg).unwrap_err();
        assert_eq!(err.to_string(), want.to_string());
        err.to_string()
    };
    // A blank line 2: the bad record is line 3; checks fail when scoring.
    let bad = edited("\"scores\":[0.9]", "\"scores\":[1.5]");
    let path = write(dir.path(), "bad.jsonl", &format!("{GOOD}\n\n{bad}\n"));
    let records = read_jsonl(&path).unwrap();
    assert_eq!((records.len(), records.lines()), (2, &[1, 3][..]));
    assert_eq!(records.path(), path);
    let msg = same_error(&path, records.evaluate(&cfg).unwrap_err());
    assert!(msg.contains(&format!("{} line 3", path.display())), "{msg}");
    let path = write(dir.path(), "twice.jsonl", &format!("{GOOD}\n{GOOD}\n"));
    let err = read_jsonl(&path).unwrap().evaluate(&cfg).unwrap_err();
    assert!(matches!(err, MetricsError::DuplicateImage { .. }), "{err}");
    same_error(&path, err);
    // A line that does not parse, an empty file and a missing one: when reading.
    let path = write(
        dir.path(),
        "broken.jsonl",
        &format!("{GOOD}\n{{\"image_id\": \n"),
    );
    let err = read_jsonl(&path).unwrap_err();
    assert!(matches!(err, MetricsError::Json { .. }), "{err}");
    same_error(&path, err);
    let path = write(dir.path(), "empty.jsonl", "\n \n");
    let err = read_jsonl(&path).unwrap_err();
    assert!(matches!(err, MetricsError::EmptyFile { .. }), "{err}");
    same_error(&path, err);
    let path = dir.path().join("absent.jsonl");
    let err = read_jsonl(&path).unwrap_err();
    assert!(matches!(err, MetricsError::Io { .. }), "{err}");
    same_error(&path, err);
}
