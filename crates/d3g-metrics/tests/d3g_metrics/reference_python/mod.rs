//! The Python interpreter that the pycocotools cross-checks run: `$D3G_PYTHON`, else the
//! workspace's `.venv/bin/python` (which `scripts/test.sh` creates), if it imports
//! pycocotools and numpy. Without one a check is skipped with a note, and under `$CI` it
//! fails instead, so that CI never passes without the reference.

use std::path::PathBuf;
use std::process::Command;

/// The interpreter for the check `what`, or `None` (after printing why) to skip it.
pub fn python(what: &str) -> Option<PathBuf> {
    let workspace = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..");
    let py = std::env::var_os("D3G_PYTHON")
        .map(PathBuf::from)
        .unwrap_or_else(|| workspace.join(".venv/bin/python"));
    let ok = Command::new(&py)
        .args(["-c", "import pycocotools, numpy"])
        .output()
        .is_ok_and(|o| o.status.success());
    if ok {
        return Some(py);
    }
    if std::env::var_os("CI").is_some() {
        panic!(
            "CI is set but {} cannot import pycocotools (run scripts/test.sh)",
            py.display()
        );
    }
    eprintln!(
        "SKIPPED {what}: {} cannot import pycocotools; run scripts/test.sh or set D3G_PYTHON \
         to an interpreter that has it",
        py.display()
    );
    None
}
