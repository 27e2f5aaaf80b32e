//! Helpers shared by the tests that run the built binary with a synthetic-data cache.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// Runs `d3g args` as it is, in the test's environment (for commands that touch no
/// synthetic-data cache).
pub fn run(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_d3g"))
        .args(args)
        .output()
        .expect("run d3g")
}

/// A file of `fixtures/metrics/`.
pub fn metrics_fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../fixtures/metrics")
        .join(name)
}

/// Runs `d3g args` with `$D3G_CACHE = cache` on one kernel thread.
pub fn d3g(cache: &Path, args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_d3g"))
        .args(args)
        .env("D3G_CACHE", cache)
        .env("RAYON_NUM_THREADS", "1")
        .env("CANDLE_NUM_THREADS", "1")
        .output()
        .expect("run d3g")
}

/// [`d3g`] with the process's address space limited to `gib` GiB (`ulimit -v`): an
/// allocation sized by a forged input then fails at once (an abort, which a test sees as
/// a failure) instead of exhausting the machine.
pub fn d3g_capped(cache: &Path, gib: u64, args: &[&str]) -> Output {
    Command::new("sh")
        .arg("-c")
        .arg(format!("ulimit -v {} && exec \"$0\" \"$@\"", gib << 20))
        .arg(env!("CARGO_BIN_EXE_d3g"))
        .args(args)
        .env("D3G_CACHE", cache)
        .env("RAYON_NUM_THREADS", "1")
        .env("CANDLE_NUM_THREADS", "1")
        .output()
        .expect("run d3g")
}

/// `out`, after checking that the command succeeded (else its stderr is the message).
pub fn ok(out: Output) -> Output {
    assert!(
        out.status.success(),
        "d3g failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// The first file under `dir` (depth first, names in order) for which `wanted` holds.
pub fn first_file(dir: &Path, wanted: impl Fn(&Path) -> bool) -> PathBuf {
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        let mut entries: Vec<_> = std::fs::read_dir(&d)
            .unwrap()
            .map(|e| e.unwrap().path())
            .collect();
        entries.sort();
        for p in entries {
            if p.is_dir() {
                stack.push(p);
            } else if wanted(&p) {
                return p;
            }
        }
    }
    panic!("no such file under {}", dir.display());
}

/// The command failed, without a panic, and its stderr names every one of `names`; returns
/// that stderr.
pub fn refused(out: &Output, names: &[&str]) -> String {
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(!out.status.success(), "expected a refusal: {err}");
    assert!(!err.contains("panicked"), "{err}");
    for name in names {
        assert!(err.contains(name), "stderr does not name {name}: {err}");
    }
    err
}
