//! `d3g data build --format vmrd` end to end on `fixtures/vmrd/`: the manifest it writes is
//! one `d3g data stats` reads, relations listed on one side only are reported, and a bad
//! annotation is skipped with its file named.

use std::path::{Path, PathBuf};
use std::process::Output;

use crate::common::run as d3g;

fn path(p: &Path) -> &str {
    p.to_str().expect("utf-8 temp path")
}

fn stderr(out: &Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

fn vmrd_fixture() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../fixtures/vmrd")
}

fn build(root: &Path, manifest: &Path) -> Output {
    d3g(&[
        "data",
        "build",
        "--format",
        "vmrd",
        "--root",
        path(root),
        "--out",
        path(manifest),
    ])
}

#[test]
fn a_vmrd_tree_builds_into_a_manifest_that_stats_reads() {
    let dir = tempfile::tempdir().unwrap();
    let manifest = dir.path().join("vmrd.json");
    let out = build(&vmrd_fixture(), &manifest);
    let err = stderr(&out);
    assert!(out.status.success(), "{err}");
    assert!(err.contains("wrote 5 records"), "{err}");
    assert!(err.contains("no samples skipped"), "{err}");
    assert!(
        err.contains("2 relations listed on one side only, in 2 images"),
        "{err}"
    );
    assert!(
        err.contains("vmrd/00001: index 3 on index 2 is only under <father>"),
        "{err}"
    );
    let stats = d3g(&["data", "stats", path(&manifest), "--json"]);
    assert!(stats.status.success(), "{}", stderr(&stats));
    let stats: serde_json::Value = serde_json::from_slice(&stats.stdout).unwrap();
    assert_eq!(stats["total"]["samples"], 5);
    // trivial, easy, medium, hard: two 2-object images, three of 3–4 objects.
    assert_eq!(stats["total"]["levels"], serde_json::json!([2, 3, 0, 0]));
    let samples = |split: &str| {
        stats["splits"]
            .as_array()
            .unwrap()
            .iter()
            .find(|s| s["split"] == split)
            .map(|s| s["samples"].as_u64().unwrap())
    };
    assert_eq!(
        (samples("train"), samples("val"), samples("test")),
        (Some(3), Some(1), Some(1))
    );
    // The default format on a VMRD tree finds no MetaGraspNetV2 folder.
    let wrong = d3g(&[
        "data",
        "build",
        "--root",
        path(&vmrd_fixture()),
        "--out",
        path(&dir.path().join("mgn.json")),
    ]);
    assert!(!wrong.status.success());
    assert!(stderr(&wrong).contains("dataset_sim"), "{}", stderr(&wrong));
}

#[test]
fn a_bad_annotation_is_skipped_with_its_file_named() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("vmrd");
    d3g_testkit::copy_tree(&vmrd_fixture(), &root);
    let xml = root.join("Annotations/00003.xml");
    let text = std::fs::read_to_string(&xml).unwrap();
    std::fs::write(
        &xml,
        text.replacen("<name>banana</name>", "<name>kiwi</name>", 1),
    )
    .unwrap();
    let manifest = dir.path().join("vmrd.json");
    let out = build(&root, &manifest);
    let err = stderr(&out);
    assert!(out.status.success(), "{err}");
    assert!(err.contains("wrote 4 records"), "{err}");
    assert!(err.contains("skipped 1 samples (1 unknown_class)"), "{err}");
    assert!(
        err.contains(&format!(
            "vmrd/00003: {}: object 1 (index 1): unknown class `kiwi`",
            xml.display()
        )),
        "{err}"
    );
    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.path().join("vmrd.json.skipped.json")).unwrap())
            .unwrap();
    assert_eq!(report[0]["kind"], "unknown_class");
}
