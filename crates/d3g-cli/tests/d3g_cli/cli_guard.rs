//! No input makes a command replace or lose a user's file (docs/outputs.md): links at
//! temporary names are never written through, every output is checked against every input
//! (eval's pictures, train's exports and run folder) before anything is written, a
//! synthetic tree is never generated into an existing one, `--export-demo` writes two
//! files, and `eval` exports exactly the records it scored, also from a pipe or FIFO.

use crate::common;

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

use common::{d3g, ok, refused};

fn fixtures() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../fixtures")
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

use d3g_testkit::{file_names as names, tree};

/// A hard link placed at the name the report's temporary file used to have, pointing at a
/// model card, is not written through: the card keeps its bytes, the report is written.
#[cfg(unix)]
#[test]
fn a_link_at_the_old_temporary_name_is_not_written_through() {
    let dir = tempfile::tempdir().unwrap();
    let card = dir.path().join("m.json");
    std::fs::copy(fixtures().join("demo/d3g-demo.json"), &card).unwrap();
    let before = std::fs::read(&card).unwrap();
    std::fs::hard_link(&card, dir.path().join("r.json.tmp")).unwrap();
    let json = dir.path().join("r.json");
    let input = fixtures().join("metrics/ex1.jsonl");
    ok(d3g(
        dir.path(),
        &["eval", "--input", s(&input), "--json", s(&json)],
    ));
    assert!(
        std::fs::read(&card).unwrap() == before,
        "the card was written through the link"
    );
    let report: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    assert!(report.get("overall").is_some(), "{report}");
}

/// `--plots DIR` is checked like every other output: an input that is one of the pictures
/// is refused before anything is scored or drawn.
#[test]
fn eval_plots_may_not_replace_an_input() {
    let dir = tempfile::tempdir().unwrap();
    let plots = dir.path().join("plots");
    std::fs::create_dir(&plots).unwrap();
    let input = plots.join("pr_map50.svg");
    std::fs::copy(fixtures().join("metrics/ex1.jsonl"), &input).unwrap();
    let before = std::fs::read(&input).unwrap();
    let out = d3g(
        dir.path(),
        &["eval", "--input", s(&input), "--plots", s(&plots)],
    );
    refused(&out, &["--plots picture", "--input predictions", s(&input)]);
    assert!(out.stdout.is_empty(), "refused before scoring");
    assert_eq!(std::fs::read(&input).unwrap(), before);
    assert_eq!(names(&plots), ["pr_map50.svg"]);
    // Also as the same file under another name (a hard link) and against --json.
    let report = dir.path().join("report.json");
    let out = d3g(
        dir.path(),
        &[
            "eval",
            "--input",
            s(&fixtures().join("metrics/ex1.jsonl")),
            "--json",
            s(&plots.join("per_class_ap.png")),
            "--plots",
            s(&plots),
        ],
    );
    refused(
        &out,
        &["--plots picture", "--json report", "per_class_ap.png"],
    );
    assert!(!report.exists());
}

/// Runs `d3g train --preset tiny` with a throwaway cache in `cache`.
fn train(cache: &Path, args: &[&str]) -> Output {
    let mut all = vec!["train", "--preset", "tiny"];
    all.extend(args);
    d3g(cache, &all)
}

/// `--export-demo NAME` writes NAME.safetensors and NAME.json; a name that would make the
/// two one file is refused; and no export, run folder file or other output of `train` may
/// replace its --init-weights, --config or each other (checked before training).
#[test]
fn train_exports_two_files_and_never_over_its_inputs() {
    let dir = tempfile::tempdir().unwrap();
    let cache = dir.path().join("cache");
    let run = dir.path().join("a");
    let export = dir.path().join("exp/demo");
    ok(train(
        &cache,
        &[
            "--steps",
            "2",
            "--phase1-steps",
            "1",
            "--out",
            s(&run),
            "--export-demo",
            s(&export),
        ],
    ));
    assert_eq!(
        names(&dir.path().join("exp")),
        ["demo.json", "demo.safetensors"]
    );
    let card: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.path().join("exp/demo.json")).unwrap()).unwrap();
    assert!(card.get("model").is_some(), "{card}");

    // A name ending in .json: refused before training, nothing written.
    let out = train(
        &cache,
        &[
            "--steps",
            "1",
            "--out",
            s(&dir.path().join("b")),
            "--export-demo",
            s(&dir.path().join("exp2/d.json")),
        ],
    );
    refused(&out, &["--export-demo", "d.json", "one file"]);
    assert!(!dir.path().join("b").exists() && !dir.path().join("exp2").exists());

    // The export onto the initial weights, spelled with or without the extension.
    let init = run.join("model.safetensors");
    let init_card = run.join("model.json");
    let kept = [
        (init.clone(), std::fs::read(&init).unwrap()),
        (init_card.clone(), std::fs::read(&init_card).unwrap()),
    ];
    for name in [init.clone(), run.join("model")] {
        let out = train(
            &cache,
            &[
                "--steps",
                "1",
                "--out",
                s(&dir.path().join("c")),
                "--init-weights",
                s(&init),
                "--export-demo",
                s(&name),
            ],
        );
        refused(&out, &["--export-demo weights", "--init-weights", s(&init)]);
        assert!(!dir.path().join("c").exists());
    }
    // A run folder that holds the initial weights under the run's own name for them.
    let d = dir.path().join("d");
    std::fs::create_dir(&d).unwrap();
    std::fs::copy(&init, d.join("model.safetensors")).unwrap();
    let out = train(
        &cache,
        &[
            "--steps",
            "1",
            "--out",
            s(&d),
            "--init-weights",
            s(&d.join("model.safetensors")),
        ],
    );
    refused(&out, &["run's final weights", "--init-weights"]);
    assert_eq!(names(&d), ["model.safetensors"]);
    // The --config file where the run writes its report.
    let e = dir.path().join("e");
    std::fs::create_dir(&e).unwrap();
    std::fs::write(e.join("report.json"), "seed = 3\n").unwrap();
    let out = train(
        &cache,
        &[
            "--steps",
            "1",
            "--out",
            s(&e),
            "--config",
            s(&e.join("report.json")),
        ],
    );
    refused(&out, &["run's test report", "--config file"]);
    assert_eq!(
        std::fs::read_to_string(e.join("report.json")).unwrap(),
        "seed = 3\n"
    );
    for (path, bytes) in kept {
        assert_eq!(std::fs::read(&path).unwrap(), bytes, "{}", path.display());
    }
}

/// `d3g data synth` into a root whose dataset_sim/ holds scenes is refused without
/// `--force`; with it, the result is exactly a fresh generation (no old scene left); a
/// tree it did not write stays untouched either way.
#[test]
fn synth_never_mixes_old_and_new_scenes() {
    let dir = tempfile::tempdir().unwrap();
    let synth = |root: &Path, scenes: &str, seed: &str, force: bool| {
        let mut args = vec![
            "data",
            "synth",
            "--out",
            s(root),
            "--scenes",
            scenes,
            "--views",
            "2",
            "--size",
            "32",
            "--seed",
            seed,
        ];
        if force {
            args.push("--force");
        }
        d3g(dir.path(), &args)
    };
    let root = dir.path().join("root");
    ok(synth(&root, "3", "1", false));
    let first = tree(&root);
    let out = synth(&root, "2", "2", false);
    refused(&out, &["dataset_sim", "--force"]);
    assert_eq!(tree(&root), first);

    ok(synth(&root, "2", "2", true));
    let fresh = dir.path().join("fresh");
    ok(synth(&fresh, "2", "2", false));
    assert_eq!(tree(&root), tree(&fresh));
    assert!(!root.join("dataset_sim/scene2").exists());

    // A real tree in the root: never touched, --force or not.
    let real = dir.path().join("real");
    let scene = real.join("dataset_sim/scene7");
    std::fs::create_dir_all(&scene).unwrap();
    std::fs::copy(
        fixtures().join("synth/tiny/dataset_sim/scene0/0_order.csv"),
        scene.join("0_order.csv"),
    )
    .unwrap();
    let before = tree(&real);
    for force in [false, true] {
        refused(&synth(&real, "1", "0", force), &["did not write"]);
        assert_eq!(tree(&real), before);
    }
}

/// The records of the COCO export in `dir`: (image count, annotation count).
fn exported(dir: &Path) -> (usize, usize) {
    let gt: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("annotations.json")).unwrap()).unwrap();
    (
        gt["images"].as_array().unwrap().len(),
        gt["annotations"].as_array().unwrap().len(),
    )
}

/// Waits for `child` at most a minute (a second read of a FIFO would block for ever).
fn wait(mut child: std::process::Child) -> Output {
    let started = Instant::now();
    while child.try_wait().unwrap().is_none() {
        if started.elapsed() > Duration::from_secs(60) {
            child.kill().unwrap();
            panic!("d3g eval did not finish within a minute");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    child.wait_with_output().unwrap()
}

/// `eval --input` from a pipe (stdin) or a FIFO with `--export-coco`: the input is read
/// once, and the export holds the records that were scored, as from a plain file.
#[cfg(unix)]
#[test]
fn eval_from_a_pipe_or_fifo_exports_what_it_scored() {
    let dir = tempfile::tempdir().unwrap();
    let fixture = fixtures().join("metrics/ex2_distinct.jsonl");
    let text = std::fs::read(&fixture).unwrap();
    let file_dir = dir.path().join("from-file");
    ok(d3g(
        dir.path(),
        &[
            "eval",
            "--input",
            s(&fixture),
            "--export-coco",
            s(&file_dir),
        ],
    ));
    let expected = exported(&file_dir);
    assert!(expected.0 > 0 && expected.1 > 0, "{expected:?}");

    let spawn = |input: &str, out: &Path, stdin: Stdio| {
        Command::new(env!("CARGO_BIN_EXE_d3g"))
            .args(["eval", "--input", input, "--export-coco", s(out)])
            .env("D3G_CACHE", dir.path())
            .stdin(stdin)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap()
    };
    // A pipe.
    let pipe_dir = dir.path().join("from-pipe");
    let mut child = spawn("/dev/stdin", &pipe_dir, Stdio::piped());
    child.stdin.take().unwrap().write_all(&text).unwrap();
    let out = ok(wait(child));
    assert!(!out.stdout.is_empty());
    assert_eq!(exported(&pipe_dir), expected);

    // A FIFO, written once.
    let fifo = dir.path().join("preds.fifo");
    let made = Command::new("mkfifo").arg(&fifo).status();
    if !made.is_ok_and(|s| s.success()) {
        eprintln!("no mkfifo: FIFO case skipped");
        return;
    }
    let fifo_dir = dir.path().join("from-fifo");
    let child = spawn(s(&fifo), &fifo_dir, Stdio::null());
    // Not joined: should d3g never open the FIFO, the writer blocks, and the test fails on
    // d3g's result alone.
    std::thread::spawn({
        let (fifo, text) = (fifo.clone(), text.clone());
        move || std::fs::write(fifo, text)
    });
    ok(wait(child));
    assert_eq!(exported(&fifo_dir), expected);
}
