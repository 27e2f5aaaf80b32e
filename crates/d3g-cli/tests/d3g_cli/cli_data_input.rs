//! `d3g data build` refuses or reports bad input: an `--out` on the dataset's own files, a
//! build with no usable sample (non-zero exit, the reasons), scene folders it cannot read
//! (listed on stderr and in the report); a relative `--root` works from any directory; an
//! OS error is printed once.

use crate::common;

use std::path::Path;
use std::process::{Command, Output};

use common::{d3g, ok};

fn path(p: &Path) -> &str {
    p.to_str().expect("utf-8 temp path")
}

fn stderr(out: &Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

/// `d3g args` run from the folder `cwd`.
fn d3g_in(cwd: &Path, args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_d3g"))
        .args(args)
        .current_dir(cwd)
        .env("RAYON_NUM_THREADS", "1")
        .output()
        .expect("run d3g")
}

/// A small synthetic tree at `<dir>/data` (3 scenes × 2 views).
fn synth(dir: &Path) -> std::path::PathBuf {
    let root = dir.join("data");
    ok(d3g(
        dir,
        &[
            "data",
            "synth",
            "--out",
            path(&root),
            "--scenes",
            "3",
            "--views",
            "2",
            "--size",
            "48",
        ],
    ));
    root
}

#[test]
fn an_out_on_a_dataset_file_is_refused_and_a_manifest_is_rebuilt() {
    let dir = tempfile::tempdir().unwrap();
    let root = synth(dir.path());
    let order = root.join("dataset_sim/scene0/0_order.csv");
    let before = std::fs::read(&order).unwrap();
    let out = d3g(
        dir.path(),
        &[
            "data",
            "build",
            "--root",
            path(&root),
            "--out",
            path(&order),
        ],
    );
    assert!(!out.status.success());
    let err = stderr(&out);
    assert!(
        err.contains("0_order.csv: refusing to overwrite: it lies inside the dataset"),
        "{err}"
    );
    assert_eq!(std::fs::read(&order).unwrap(), before);
    // A manifest inside the tree is rebuilt in place, twice.
    let manifest = root.join("d3gd.json");
    for _ in 0..2 {
        let out = ok(d3g(
            dir.path(),
            &[
                "data",
                "build",
                "--root",
                path(&root),
                "--out",
                path(&manifest),
            ],
        ));
        assert!(
            stderr(&out).contains("no samples skipped"),
            "{}",
            stderr(&out)
        );
    }
}

#[test]
fn a_relative_root_works_from_another_directory() {
    let dir = tempfile::tempdir().unwrap();
    synth(dir.path());
    let out = ok(d3g_in(
        dir.path(),
        &["data", "build", "--root", "data", "--out", "out/d3gd.json"],
    ));
    assert!(stderr(&out).contains("(0 reused"), "{}", stderr(&out));
    let manifest = dir.path().join("out/d3gd.json");
    let stored: serde_json::Value =
        serde_json::from_slice(&std::fs::read(&manifest).unwrap()).unwrap();
    assert_eq!(stored["root"], "../data");
    // This test runs in the crate's folder, not in `dir`.
    let loaded = d3g_data::Manifest::load(&manifest).unwrap();
    assert!(!loaded.records.is_empty());
    for r in &loaded.records {
        assert!(loaded.resolve(&r.rgb_path).is_file(), "{}", r.id);
    }
    // From the manifest's folder, with the root spelled from there: every record reused.
    let n = loaded.records.len();
    let out = ok(d3g_in(
        &dir.path().join("out"),
        &["data", "build", "--root", "../data", "--out", "d3gd.json"],
    ));
    assert!(
        stderr(&out).contains(&format!("({n} reused")),
        "{}",
        stderr(&out)
    );
}

#[test]
fn a_build_with_no_usable_sample_fails_and_says_why() {
    let dir = tempfile::tempdir().unwrap();
    let root = synth(dir.path());
    for scene in 0..3 {
        for view in 0..2 {
            let csv = root.join(format!("dataset_sim/scene{scene}/{view}_order.csv"));
            std::fs::write(csv, "0,0\n0\n").unwrap();
        }
    }
    let manifest = dir.path().join("d3gd.json");
    let out = d3g(
        dir.path(),
        &[
            "data",
            "build",
            "--root",
            path(&root),
            "--out",
            path(&manifest),
        ],
    );
    assert!(!out.status.success(), "a build without samples must fail");
    let err = stderr(&out);
    for part in [
        "no usable sample found: all 6 views skipped (6 bad_order)",
        "0_order.csv: line 2: ragged row",
    ] {
        assert!(err.contains(part), "stderr lacks `{part}`:\n{err}");
    }
    assert!(!manifest.exists(), "no empty manifest is written");
    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.path().join("d3gd.json.skipped.json")).unwrap())
            .unwrap();
    assert_eq!(report.as_array().unwrap().len(), 6);
}

#[test]
fn scene_folders_that_cannot_be_read_are_listed() {
    let dir = tempfile::tempdir().unwrap();
    let root = synth(dir.path());
    std::fs::create_dir(root.join("dataset_sim/sceneabc")).unwrap();
    std::fs::write(root.join("dataset_sim/sceneabc/0_rgb.png"), b"x").unwrap();
    std::fs::create_dir(root.join("dataset_sim/scene9")).unwrap();
    let manifest = dir.path().join("d3gd.json");
    let out = ok(d3g(
        dir.path(),
        &[
            "data",
            "build",
            "--root",
            path(&root),
            "--out",
            path(&manifest),
        ],
    ));
    let err = stderr(&out);
    for part in [
        "skipped 0 samples and 2 scene folders (1 bad_scene_folder, 1 empty_scene)",
        "  scene folder sim/scene9: ",
        "scene9: no labelled view",
        "  scene folder sim/sceneabc: ",
        "sceneabc: folder name is not scene<N>",
    ] {
        assert!(err.contains(part), "stderr lacks `{part}`:\n{err}");
    }
    let report: Vec<serde_json::Value> =
        serde_json::from_slice(&std::fs::read(dir.path().join("d3gd.json.skipped.json")).unwrap())
            .unwrap();
    let ids: Vec<&str> = report.iter().map(|s| s["id"].as_str().unwrap()).collect();
    assert_eq!(ids, ["sim/scene9", "sim/sceneabc"]);
}

#[test]
fn an_os_error_is_printed_once() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("nope.json");
    let out = d3g(dir.path(), &["data", "stats", path(&missing)]);
    assert!(!out.status.success());
    let err = stderr(&out);
    let os = std::fs::read(&missing).unwrap_err().to_string();
    assert!(err.contains(&format!("nope.json: {os}")), "{err}");
    assert_eq!(err.matches(&os).count(), 1, "{err}");
}
