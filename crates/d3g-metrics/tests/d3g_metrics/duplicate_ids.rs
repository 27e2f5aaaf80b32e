//! One image, one line: a repeated `image_id` in a JSONL file is an error naming the id and
//! both line numbers; `Evaluator::add` refuses it too, naming both records, and scores on as
//! if it had not been given.

use d3g_metrics::{evaluate_jsonl, EvalConfig, Evaluator, ImageRecord, MetricsError, Protocol};

const GOOD: &str = r#"{"image_id":"a","gt":{"boxes":[[0,0,10,10],[20,0,30,10]],"labels":[1,2],"graph":[[0,1],[0,0]]},"pred":{"boxes":[[0,0,10,10]],"labels":[1],"scores":[0.9],"graph":[[0.0]]}}"#;

fn with_id(id: &str) -> String {
    GOOD.replacen("\"image_id\":\"a\"", &format!("\"image_id\":\"{id}\""), 1)
}

#[test]
fn a_repeated_image_id_in_a_file_names_both_lines() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("preds.jsonl");
    // Line 3 is blank; the repeat of "sim/scene1/0" (line 2) is on line 5.
    let body = format!(
        "{}\n{}\n\n{}\n{}\n",
        with_id("sim/scene0/0"),
        with_id("sim/scene1/0"),
        with_id("sim/scene2/0"),
        with_id("sim/scene1/0"),
    );
    std::fs::write(&path, body).unwrap();
    let err = evaluate_jsonl(&path, &EvalConfig::new(Protocol::D3g)).unwrap_err();
    let msg = err.to_string();
    assert!(
        matches!(
            &err,
            MetricsError::DuplicateImage { image_id, .. } if image_id == "sim/scene1/0"
        ),
        "{msg}"
    );
    let file = path.display();
    assert_eq!(
        msg,
        format!(
            "{file} line 5: image \"sim/scene1/0\": duplicate `image_id`, first given at {file} line 2"
        )
    );
}

#[test]
fn distinct_ids_score_and_a_bad_repeat_reports_its_field_first() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("ok.jsonl");
    std::fs::write(&path, format!("{}\n{}\n", with_id("x"), with_id("y"))).unwrap();
    let report = evaluate_jsonl(&path, &EvalConfig::new(Protocol::Clean)).unwrap();
    assert!(report.overall.map.is_some());
    // A repeated id on a line that is invalid anyway: the field problem is what is named.
    let bad = GOOD.replacen("\"scores\":[0.9]", "\"scores\":[1.9]", 1);
    std::fs::write(&path, format!("{GOOD}\n{bad}\n")).unwrap();
    let err = evaluate_jsonl(&path, &EvalConfig::new(Protocol::D3g)).unwrap_err();
    assert!(matches!(err, MetricsError::InvalidRecord { .. }), "{err}");
}

#[test]
fn the_evaluator_refuses_an_image_id_it_has_scored() {
    let record = |id: &str| -> ImageRecord { serde_json::from_str(&with_id(id)).unwrap() };
    let mut ev = Evaluator::new(EvalConfig::new(Protocol::D3g));
    ev.add(&record("x")).unwrap();
    ev.add(&record("y")).unwrap();
    let err = ev.add(&record("x")).unwrap_err();
    assert_eq!(
        err.to_string(),
        "record 3: image \"x\": duplicate `image_id`, first given at record 1"
    );
    assert_eq!(ev.len(), 2, "the refused record is not counted");
    let mut twice = Evaluator::new(EvalConfig::new(Protocol::D3g));
    twice.add(&record("x")).unwrap();
    twice.add(&record("y")).unwrap();
    assert_eq!(ev.finish().unwrap(), twice.finish().unwrap());
}
