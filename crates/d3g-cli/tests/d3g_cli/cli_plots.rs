//! `d3g eval --plots DIR` writes the report's pictures; `d3g train` leaves
//! `<run>/curves.png`, after an interrupted run as after a finished one.

use crate::common;

use std::path::{Path, PathBuf};

use common::{d3g, ok};

fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../fixtures/metrics")
        .join(name)
}

/// Decodes a PNG, checks its size and that it is not blank.
#[track_caller]
fn check_png(path: &Path, size: (u32, u32)) {
    let img = image::open(path)
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
        .to_rgb8();
    assert_eq!(img.dimensions(), size, "{}", path.display());
    let colours: std::collections::HashSet<[u8; 3]> = img.pixels().map(|p| p.0).collect();
    assert!(colours.len() > 20, "{} looks blank", path.display());
}

#[test]
fn eval_plots_dir() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("plots");
    let input = fixture("synthetic_subsets.jsonl");
    let out = ok(d3g(
        tmp.path(),
        &[
            "eval",
            "--input",
            input.to_str().unwrap(),
            "--plots",
            dir.to_str().unwrap(),
        ],
    ));
    // The table is printed as without --plots.
    let stdout = String::from_utf8(out.stdout).unwrap();
    assert!(stdout.contains("overall"), "{stdout}");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("wrote 6 plots in"), "{stderr}");
    for stem in ["pr_ap_rel", "pr_map50", "per_class_ap"] {
        let size = if stem == "per_class_ap" {
            (1000, 700)
        } else {
            (1000, 760)
        };
        check_png(&dir.join(format!("{stem}.png")), size);
        let svg = std::fs::read_to_string(dir.join(format!("{stem}.svg"))).unwrap();
        assert!(svg.starts_with("<svg"), "{stem}.svg");
    }
    assert_eq!(std::fs::read_dir(&dir).unwrap().count(), 6);
}

#[test]
fn train_leaves_curves_png() {
    let tmp = tempfile::tempdir().unwrap();
    let cache = tmp.path().join("cache");
    let run = tmp.path().join("run");
    let run_s = run.to_str().unwrap();
    // Interrupted after the first phase's validation: loss and one validation point.
    ok(d3g(
        &cache,
        &[
            "train",
            "--preset",
            "tiny",
            "--steps",
            "4",
            "--phase1-steps",
            "2",
            "--eval-every",
            "2",
            "--stop-after",
            "2",
            "--out",
            run_s,
        ],
    ));
    let curves = run.join("curves.png");
    check_png(&curves, (1300, 1000));
    let interrupted = std::fs::read(&curves).unwrap();
    // Resumed to the end: both phases, two validations and the test.
    ok(d3g(&cache, &["train", "--resume", run_s]));
    check_png(&curves, (1300, 1000));
    assert_ne!(
        std::fs::read(&curves).unwrap(),
        interrupted,
        "curves redrawn"
    );
    assert!(!std::fs::read_dir(&run).unwrap().any(|e| e
        .unwrap()
        .file_name()
        .to_string_lossy()
        .ends_with(".tmp")));
}
