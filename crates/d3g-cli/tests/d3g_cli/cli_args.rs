//! Thresholds and batch sizes are checked where they enter: a NaN, out-of-range or zero
//! value is refused by the argument parser, before any file is read or written.

use std::process::Command;

fn refused(args: &[&str], says: &str) {
    let out = Command::new(env!("CARGO_BIN_EXE_d3g"))
        .args(args)
        .output()
        .expect("run d3g");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{args:?} was accepted");
    assert!(err.contains(says), "{args:?}: {err}");
}

#[test]
fn bad_thresholds_and_batch_sizes_are_refused() {
    let plan = ["plan", "--prediction", "missing.json"];
    for bad in ["NaN", "0", "-1", "1.5", "inf"] {
        let flag = format!("--edge-thresh={bad}");
        let args = [&plan[..], &[flag.as_str()]].concat();
        refused(&args, "edge probability in (0, 1]");
    }
    for bad in ["NaN", "-0.1", "2"] {
        let flag = format!("--score-thresh={bad}");
        let args = [&plan[..], &[flag.as_str()]].concat();
        refused(&args, "score in [0, 1]");
        let predict = ["predict", "--checkpoint", "m.safetensors", "x.png", &flag];
        refused(&predict, "score in [0, 1]");
        refused(&["eval", "--input", "x.jsonl", &flag], "score in [0, 1]");
    }
    refused(
        &[
            "predict",
            "--checkpoint",
            "m.safetensors",
            "x.png",
            "--edge-thresh",
            "0",
        ],
        "edge probability in (0, 1]",
    );
    refused(
        &["eval", "--input", "x.jsonl", "--batch-size", "0"],
        "at least one image",
    );
    refused(&["train", "--batch-size", "0"], "at least one image");
    // Valid edge values pass the parser and fail later, on the missing file.
    refused(
        &[&plan[..], &["--edge-thresh", "1"]].concat(),
        "missing.json",
    );
    refused(
        &[&plan[..], &["--score-thresh", "0"]].concat(),
        "missing.json",
    );
}
