//! What `d3g train` writes into its run folder never lands in another file
//! (docs/outputs.md): a link placed at the metrics log, the one file a run appends to, is
//! refused rather than appended through (on a new run and on `--resume`), and a run given
//! no `--out` gets a folder of its own, created new, never one that exists.

use crate::common;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::{Duration, SystemTime};

use common::{ok, refused};

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// `d3g train --preset tiny args` run from `cwd`, with its synthetic cache in
/// `cwd/cache`.
fn train_in(cwd: &Path, args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_d3g"))
        .args(["train", "--preset", "tiny"])
        .args(args)
        .current_dir(cwd)
        .env("D3G_CACHE", cwd.join("cache"))
        .env("RAYON_NUM_THREADS", "1")
        .env("CANDLE_NUM_THREADS", "1")
        .output()
        .expect("run d3g")
}

use d3g_testkit::file_names as names;

/// A hard link or a symbolic link placed at `metrics.jsonl` in a fresh `--out` folder is
/// refused before anything is written: the file it is keeps its bytes, the folder holds
/// only the link. On `--resume`, a log with another name (a `cp -al` copy of the run) is
/// refused the same way, and the copy is left as it was.
#[cfg(unix)]
#[test]
fn a_link_at_the_metrics_log_is_refused_not_appended_through() {
    let dir = tempfile::tempdir().unwrap();
    let victim = dir.path().join("notes.txt");
    std::fs::write(&victim, b"my notes\n").unwrap();
    let hard = dir.path().join("hard");
    std::fs::create_dir(&hard).unwrap();
    std::fs::hard_link(&victim, hard.join("metrics.jsonl")).unwrap();
    let soft = dir.path().join("soft");
    std::fs::create_dir(&soft).unwrap();
    std::os::unix::fs::symlink(&victim, soft.join("metrics.jsonl")).unwrap();
    for (run, words) in [(&hard, "hard links"), (&soft, "symbolic link")] {
        let out = train_in(dir.path(), &["--steps", "1", "--out", s(run)]);
        let log = run.join("metrics.jsonl");
        refused(&out, &["refusing to append to", s(&log), words]);
        assert_eq!(names(run), ["metrics.jsonl"]);
        assert_eq!(std::fs::read(&victim).unwrap(), b"my notes\n");
    }

    // A run stopped after its first step, its log then given a second name.
    let run = dir.path().join("run");
    ok(train_in(
        dir.path(),
        &[
            "--steps",
            "2",
            "--stop-after",
            "1",
            "--checkpoint-every",
            "1",
            "--out",
            s(&run),
        ],
    ));
    let log = run.join("metrics.jsonl");
    let copy = dir.path().join("copy-of-metrics.jsonl");
    std::fs::hard_link(&log, &copy).unwrap();
    let logged = std::fs::read(&copy).unwrap();
    assert!(!logged.is_empty());
    let resume = Command::new(env!("CARGO_BIN_EXE_d3g"))
        .args(["train", "--resume", s(&run)])
        .current_dir(dir.path())
        .env("D3G_CACHE", dir.path().join("cache"))
        .env("RAYON_NUM_THREADS", "1")
        .env("CANDLE_NUM_THREADS", "1")
        .output()
        .unwrap();
    refused(&resume, &["refusing to append to", s(&log), "hard links"]);
    assert_eq!(std::fs::read(&copy).unwrap(), logged);
}

/// A run given no `--out` goes to `runs/<UTC timestamp>` only when no such folder exists:
/// folders already there for the coming minute (one with a hard link at its metrics log)
/// are skipped, left as they were, and the run gets a new folder of its own.
#[cfg(unix)]
#[test]
fn a_run_without_out_gets_a_new_folder_of_its_own() {
    let dir = tempfile::tempdir().unwrap();
    let victim = dir.path().join("notes.txt");
    std::fs::write(&victim, b"my notes\n").unwrap();
    let runs = dir.path().join("runs");
    let now = SystemTime::now();
    let mut placed = Vec::new();
    for ahead in 0..90 {
        let name = d3g_train::run_dir::timestamp(now + Duration::from_secs(ahead));
        let folder = runs.join(&name);
        std::fs::create_dir_all(&folder).unwrap();
        std::fs::hard_link(&victim, folder.join("metrics.jsonl")).unwrap();
        placed.push(name);
    }
    let out = ok(train_in(dir.path(), &["--steps", "1", "--json"]));
    let summary: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let run_dir = PathBuf::from(summary["run_dir"].as_str().unwrap());
    let name = run_dir.file_name().unwrap().to_string_lossy().into_owned();
    assert!(!placed.contains(&name), "ran in an existing folder {name}");
    // The first free name: the run's timestamp, taken, with -2.
    let stamp = name.strip_suffix("-2").unwrap_or_else(|| panic!("{name}"));
    assert!(placed.iter().any(|p| p == stamp), "{name}");
    let run_dir = dir.path().join(run_dir);
    assert!(run_dir.join("config.json").is_file() && run_dir.join("report.json").is_file());
    assert_eq!(std::fs::read(&victim).unwrap(), b"my notes\n");
    for name in &placed {
        assert_eq!(names(&runs.join(name)), ["metrics.jsonl"], "{name}");
    }
}
