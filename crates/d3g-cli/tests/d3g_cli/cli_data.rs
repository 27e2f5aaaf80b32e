//! `d3g data` end to end: synth → build → stats → graph on a temporary directory.

use std::path::Path;
use std::process::Command;

fn d3g(args: &[&str]) -> (String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_d3g"))
        .args(args)
        .output()
        .expect("run d3g");
    let (stdout, stderr) = (
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    );
    assert!(out.status.success(), "d3g {args:?} failed:\n{stderr}");
    (stdout, stderr)
}

fn path(p: &Path) -> &str {
    p.to_str().expect("utf-8 temp path")
}

#[test]
fn synth_build_stats_graph() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("data");
    let manifest = dir.path().join("d3gd.json");
    let (_, synth_err) = d3g(&[
        "data",
        "synth",
        "--out",
        path(&root),
        "--scenes",
        "30",
        "--views",
        "3",
        "--seed",
        "4",
    ]);
    assert!(
        synth_err.contains("wrote 90 views of 30 scenes"),
        "{synth_err}"
    );
    assert!(root.join("dataset_sim/scene29/2_rgb.png").is_file());

    let (_, build_err) = d3g(&[
        "data",
        "build",
        "--root",
        path(&root),
        "--out",
        path(&manifest),
        "--seed",
        "1",
    ]);
    assert!(build_err.contains("no samples skipped"), "{build_err}");
    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.path().join("d3gd.json.skipped.json")).unwrap())
            .unwrap();
    assert_eq!(report, serde_json::json!([]));
    let m: serde_json::Value = serde_json::from_slice(&std::fs::read(&manifest).unwrap()).unwrap();
    let records = m["records"].as_array().unwrap();
    let test_records = records.iter().filter(|r| r["split"] == "test").count();
    assert!(test_records > 0 && (80..=90).contains(&records.len()));

    let (stats_json, _) = d3g(&["data", "stats", path(&manifest), "--json"]);
    let stats: serde_json::Value = serde_json::from_str(&stats_json).unwrap();
    let levels = &stats["total"]["levels"];
    for (k, name) in [(1, "easy"), (2, "medium"), (3, "hard")] {
        assert!(
            levels[k].as_u64().unwrap() > 0,
            "no {name} samples: {stats_json}"
        );
    }
    let splits: Vec<&str> = stats["splits"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["split"].as_str().unwrap())
        .collect();
    assert_eq!(splits, ["train", "val", "test"]);
    let (table, _) = d3g(&["data", "stats", path(&manifest)]);
    assert!(
        table.contains("Table I") && table.contains("Table II") && table.contains("hard"),
        "{table}"
    );

    let (graph_json, _) = d3g(&[
        "data",
        "graph",
        path(&root.join("dataset_sim/scene0/0_order.csv")),
        "--json",
    ]);
    let g: serde_json::Value = serde_json::from_str(&graph_json).unwrap();
    let first = &records[records
        .iter()
        .position(|r| r["id"] == "sim/scene0/0")
        .unwrap()];
    for key in ["objects", "edges", "depth", "width", "relative_width"] {
        assert_eq!(g[key], first["stats"][key], "{key}");
    }
    assert_eq!(g["is_dag"], true);
    assert_eq!(g["level"], first["level"]);

    // A re-run reuses everything and writes the same bytes.
    let before = std::fs::read(&manifest).unwrap();
    let (_, rerun_err) = d3g(&[
        "data",
        "build",
        "--root",
        path(&root),
        "--out",
        path(&manifest),
        "--seed",
        "1",
    ]);
    assert!(
        rerun_err.contains(&format!("({} reused", records.len())),
        "{rerun_err}"
    );
    assert_eq!(std::fs::read(&manifest).unwrap(), before);
}

#[test]
fn graph_of_a_cyclic_file_says_so_and_bad_files_fail_with_their_name() {
    let dir = tempfile::tempdir().unwrap();
    let cyc = dir.path().join("c_order.csv");
    std::fs::write(&cyc, "0,-1\n-1,0\n").unwrap();
    let (text, _) = d3g(&["data", "graph", path(&cyc)]);
    assert!(text.contains("is_dag         no (cycle "), "{text}");
    let ragged = dir.path().join("r_order.csv");
    std::fs::write(&ragged, "0,0\n0\n").unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_d3g"))
        .args(["data", "graph", path(&ragged)])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("r_order.csv: line 2: ragged row"), "{err}");
}

/// The names in `dir` that a generation in progress (or killed) holds: its temporary
/// folder `.dataset_sim.<random>.tmp` and its lock `.dataset_sim.<random>.lock`.
fn temporaries(dir: &Path) -> Vec<String> {
    let mut names: Vec<String> = std::fs::read_dir(dir)
        .map(|entries| {
            entries
                .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
                .filter(|n| n.starts_with(".dataset_sim."))
                .collect()
        })
        .unwrap_or_default();
    names.sort();
    names
}

/// `data synth` killed (SIGKILL) in the middle of a generation leaves its temporary folder;
/// the next generation into the same root removes it, and ends with the tree alone.
#[test]
fn a_killed_synth_leaves_nothing_after_the_next_one() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("data");
    let mut child = Command::new(env!("CARGO_BIN_EXE_d3g"))
        .args(["data", "synth", "--out", path(&root), "--scenes", "100000"])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .expect("start d3g data synth");
    // Wait for the generation to be under way: its temporary folder holds a first scene.
    let started = std::time::Instant::now();
    let under_way = loop {
        let tmp = temporaries(&root)
            .into_iter()
            .find(|n| n.ends_with(".tmp"))
            .map(|n| root.join(n));
        if tmp.is_some_and(|t| t.join("scene0").is_dir()) {
            break true;
        }
        if started.elapsed() > std::time::Duration::from_secs(60)
            || child.try_wait().unwrap().is_some()
        {
            break false;
        }
        std::thread::sleep(std::time::Duration::from_millis(20));
    };
    child.kill().unwrap();
    child.wait().unwrap();
    assert!(under_way, "the generation never started");
    assert_eq!(temporaries(&root).len(), 2, "{:?}", temporaries(&root));

    d3g(&["data", "synth", "--out", path(&root), "--scenes", "2"]);
    assert_eq!(temporaries(&root), Vec::<String>::new());
    let mut names: Vec<String> = std::fs::read_dir(&root)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    assert_eq!(names, ["dataset_sim"]);
    assert!(root.join("dataset_sim/scene1").is_dir());
    assert!(!root.join("dataset_sim/scene2").exists());
}
