//! Every malformed COCO input (`coco_format`) is an error that names its file and the
//! entry: each case edits one of the three files of fixtures/metrics/coco.

use crate::common;

use std::path::{Path, PathBuf};

use common::{coco_fixture as fixture, workspace};
use d3g_metrics::coco_format::{read_coco, ANNOTATIONS_FILE, RESULTS_FILE};
use d3g_metrics::MetricsError;
use serde_json::{json, Value};

/// Which of the three fixture files a bad-input case edits.
#[derive(Clone, Copy, Debug)]
enum File {
    Gt,
    Dt,
    Rel,
}

/// Writes the fixture with `edit` applied to the text of `file`, reads it, and returns the
/// error and the path of the edited file.
fn error_for(file: File, edit: impl FnOnce(String) -> String) -> (MetricsError, PathBuf) {
    let dir = tempfile::tempdir().unwrap();
    let mut edit = Some(edit);
    let mut paths = Vec::new();
    for (k, from) in fixture().iter().enumerate() {
        let mut text = std::fs::read_to_string(from).unwrap();
        if k == file as usize {
            text = edit.take().unwrap()(text);
        }
        let to = dir.path().join(from.file_name().unwrap());
        std::fs::write(&to, text).unwrap();
        paths.push(to);
    }
    let err = read_coco(&paths[0], &paths[1], &paths[2]).unwrap_err();
    (err, paths[file as usize].clone())
}

/// The error for the fixture with `edit` applied to the JSON of `file`: its message names
/// that file, with `location` after it, and contains every one of `want`.
#[track_caller]
fn check(file: File, location: &str, edit: impl FnOnce(&mut Value), want: &[&str]) {
    let (err, path) = error_for(file, |text| {
        let mut v: Value = serde_json::from_str(&text).unwrap();
        edit(&mut v);
        v.to_string()
    });
    check_message(&err, &path, location, want);
}

/// As [`check`] with `from` replaced by `to` in the text of `file`.
#[track_caller]
fn check_text(file: File, from: &str, to: &str, want: &[&str]) {
    let (err, path) = error_for(file, |text| {
        assert!(text.contains(from), "{from}");
        text.replacen(from, to, 1)
    });
    check_message(&err, &path, "", want);
}

#[track_caller]
fn check_message(err: &MetricsError, path: &Path, location: &str, want: &[&str]) {
    let msg = err.to_string();
    let at = format!("{} {location}", path.display());
    assert!(
        msg.starts_with(at.trim_end()),
        "{msg}\nexpected it to start with {at}"
    );
    for w in want {
        assert!(msg.contains(w), "{msg}\nexpected it to contain {w:?}");
    }
}

fn set(v: &mut Value, pointer: &str, to: Value) {
    *v.pointer_mut(pointer)
        .unwrap_or_else(|| panic!("{pointer}")) = to;
}

#[test]
fn every_bad_ground_truth_names_the_file_and_entry() {
    use File::Gt;
    check_text(Gt, "\"images\"", "\"imgs\"", &["missing field `images`"]);
    check_text(
        Gt,
        "\"category_id\": 3",
        "\"category_id\": -3",
        &["invalid value"],
    );
    check_text(Gt, "{", "", &["malformed JSON"]);
    let (err, path) = error_for(Gt, |_| " \n".into());
    assert!(matches!(err, MetricsError::EmptyFile { .. }), "{err}");
    check_message(&err, &path, "", &["empty"]);
    check(Gt, "images", |v| set(v, "/images", json!([])), &["empty"]);
    check(
        Gt,
        "images[1]",
        |v| set(v, "/images/1/id", json!(10)),
        &["`id`", "image id 10 is also images[0]"],
    );
    check(
        Gt,
        "categories[2]",
        |v| set(v, "/categories/2/id", json!(1)),
        &["category id 1 is also categories[0]"],
    );
    check(
        Gt,
        "annotations[3]",
        |v| set(v, "/annotations/3/image_id", json!(99)),
        &["`image_id`", "no image with id 99"],
    );
    check(
        Gt,
        "annotations[1]",
        |v| set(v, "/annotations/1/category_id", json!(5)),
        &[
            "image \"scene0.png\"",
            "`category_id`",
            "category 5 is not in categories",
        ],
    );
    check(
        Gt,
        "annotations[2]",
        |v| set(v, "/annotations/2/bbox/2", json!(-16)),
        &["`bbox`", "negative width"],
    );
    check(
        Gt,
        "annotations[3]",
        |v| set(v, "/annotations/3/bbox/3", json!(-1e-9)),
        &["negative height"],
    );
    check(
        Gt,
        "annotations[1]",
        |v| set(v, "/annotations/1/id", json!(101)),
        &["annotation id 101 is also annotations[0]"],
    );
    check(
        Gt,
        "annotations[0]",
        |v| set(v, "/annotations/0/iscrowd", json!(1)),
        &["`iscrowd`", "crowd regions are not supported"],
    );
}

#[test]
fn every_bad_result_names_the_file_and_entry() {
    use File::Dt;
    check(
        Dt,
        "[3]",
        |v| set(v, "/3/image_id", json!(31)),
        &["`image_id`", "no image with id 31 in", ANNOTATIONS_FILE],
    );
    check(
        Dt,
        "[0]",
        |v| set(v, "/0/category_id", json!(2)),
        &["`category_id`", "category 2 is not in"],
    );
    check(
        Dt,
        "[2]",
        |v| set(v, "/2/bbox/3", json!(-0.5)),
        &["negative height"],
    );
    check(
        Dt,
        "[4]",
        |v| set(v, "/4/score", json!(1.5)),
        &["`score`", "is 1.5, outside [0, 1]"],
    );
    check_text(
        Dt,
        "\"score\": 0.25",
        "\"score\": NaN",
        &["line 5", "NaN and Infinity are not JSON numbers"],
    );
    check_text(
        Dt,
        "\"score\": 0.5",
        "\"score\": -Infinity",
        &["NaN and Infinity"],
    );
    check(
        Dt,
        "",
        |v| *v = json!({"results": []}),
        &["expected a sequence"],
    );
    check(
        Dt,
        "",
        |v| set(v, "/1/bbox", json!([0, 0, 1])),
        &["expected an array of length 4"],
    );
}

#[test]
fn every_bad_relation_entry_names_the_file_and_entry() {
    use File::Rel;
    let img0 = "/images/0";
    check(
        Rel,
        "images[1]",
        |v| set(v, "/images/1/image_id", json!(40)),
        &["no image with id 40"],
    );
    let (err, path) = error_for(Rel, |text| {
        text.replacen("\"image_id\": 30", "\"image_id\": 10", 1)
    });
    assert!(matches!(err, MetricsError::DuplicateImage { .. }), "{err}");
    let first = format!("first given at {} images[0]", path.display());
    check_message(&err, &path, "images[1]", &["duplicate", &first]);
    let ids = |k: usize| format!("{img0}/gt_annotation_ids/{k}");
    check(
        Rel,
        "images[0]",
        |v| set(v, &ids(0), json!(999)),
        &["`gt_annotation_ids[0]`", "no annotation with id 999"],
    );
    check(
        Rel,
        "images[0]",
        |v| set(v, &ids(1), json!(201)),
        &["annotation 201 belongs to image 20, not 10"],
    );
    check(
        Rel,
        "images[0]",
        |v| set(v, &ids(2), json!(103)),
        &[
            "`gt_annotation_ids[2]`",
            "listed twice (also gt_annotation_ids[0])",
        ],
    );
    check(
        Rel,
        "images[0]",
        |v| {
            v.pointer_mut("/images/0/gt_annotation_ids")
                .unwrap()
                .as_array_mut()
                .unwrap()
                .pop();
        },
        &[
            "`gt_annotation_ids`",
            "misses annotation 102",
            "annotations[1]",
        ],
    );
    check(
        Rel,
        "images[0]",
        |v| {
            v.pointer_mut("/images/0/gt_graph")
                .unwrap()
                .as_array_mut()
                .unwrap()
                .pop();
        },
        &[
            "`gt_graph`",
            "has 2 rows but gt_annotation_ids has 3 entries",
        ],
    );
    check(
        Rel,
        "images[0]",
        |v| {
            v.pointer_mut("/images/0/gt_graph/1")
                .unwrap()
                .as_array_mut()
                .unwrap()
                .pop();
        },
        &["`gt_graph[1]`", "ragged"],
    );
    check(
        Rel,
        "images[0]",
        |v| set(v, "/images/0/gt_graph/1/2", json!(2)),
        &["`gt_graph[1][2]`", "expected 0 or 1"],
    );
    check(
        Rel,
        "images[1]",
        |v| set(v, "/images/1/pred_graph", json!([])),
        &[
            "`pred_graph`",
            "has 0 rows but the image has 1 detections in",
            RESULTS_FILE,
        ],
    );
    check(
        Rel,
        "images[0]",
        |v| set(v, "/images/0/pred_graph/1/0", json!(1.5)),
        &["`pred_graph[1][0]`", "outside [0, 1]"],
    );
    check(
        Rel,
        "",
        |v| {
            v.pointer_mut("/images")
                .unwrap()
                .as_array_mut()
                .unwrap()
                .remove(0);
        },
        &[
            "image \"scene0.png\"",
            "no entry for image 10 (3 annotations, 3 detections)",
        ],
    );
    check_text(
        Rel,
        "\"gt_graph\": []",
        "\"gt_graph\": [[-1]]",
        &["invalid value"],
    );
}

#[test]
fn a_missing_file_is_named() {
    let [gt, dt, _] = fixture();
    let missing = workspace().join("fixtures/metrics/coco/missing.json");
    let err = read_coco(&gt, &dt, &missing).unwrap_err();
    assert!(matches!(err, MetricsError::Io { .. }), "{err}");
    assert!(err.to_string().contains("missing.json"), "{err}");
}
