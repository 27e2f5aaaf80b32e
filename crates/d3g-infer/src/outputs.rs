//! Refusing outputs that would destroy an input or each other, whatever the spelling of
//! their paths (relative, absolute, through `..` or a symbolic link).

use std::fs;
use std::path::{Path, PathBuf};

use crate::error::{InferError, Result};
use crate::fsio::tmp_path;

/// Where `path` lands on the file system: its canonical form where it exists; otherwise its
/// nearest existing ancestor, canonicalised, with the remaining components appended. Two
/// spellings of one file resolve alike, also for a file that is yet to be written.
pub fn resolved_path(path: &Path) -> PathBuf {
    if let Ok(canonical) = fs::canonicalize(path) {
        return canonical;
    }
    let absolute = if path.is_absolute() {
        path.to_path_buf()
    } else {
        match std::env::current_dir() {
            Ok(cwd) => cwd.join(path),
            Err(_) => return path.to_path_buf(),
        }
    };
    let mut rest = Vec::new();
    let mut current = absolute.as_path();
    loop {
        if let Ok(canonical) = fs::canonicalize(current) {
            return rest.iter().rev().fold(canonical, |p, name| p.join(name));
        }
        match (current.parent(), current.file_name()) {
            (Some(parent), Some(name)) => {
                rest.push(name.to_os_string());
                current = parent;
            }
            _ => return absolute,
        }
    }
}

/// A file a command reads or writes, with what it is for error messages (for example
/// `"--json report"`, `"model card"`).
#[derive(Debug, Clone)]
pub struct NamedPath {
    /// What the file is.
    pub role: String,
    /// The path as given.
    pub path: PathBuf,
}

/// `path (role)`.
impl std::fmt::Display for NamedPath {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{} ({})", self.path.display(), self.role)
    }
}

impl NamedPath {
    /// `role` at `path`.
    pub fn new(role: impl Into<String>, path: impl Into<PathBuf>) -> Self {
        Self {
            role: role.into(),
            path: path.into(),
        }
    }
}

/// Refuses a set of outputs that would destroy an input or each other: an error when two
/// outputs resolve to the same file, or when an output, or the temporary file it is written
/// through ([`tmp_path`]), resolves to an input or to another output. The error names both
/// paths.
pub fn check_outputs(outputs: &[NamedPath], inputs: &[NamedPath]) -> Result<()> {
    let resolve = |files: &[NamedPath]| -> Vec<PathBuf> {
        files.iter().map(|f| resolved_path(&f.path)).collect()
    };
    let (out_resolved, in_resolved) = (resolve(outputs), resolve(inputs));
    for (k, out) in outputs.iter().enumerate() {
        let resolved = &out_resolved[k];
        if let Some(j) = (0..k).find(|&j| out_resolved[j] == *resolved) {
            return Err(InferError::OutputClash(format!(
                "{} and {} are the same file, {}: give each output its own path",
                outputs[j],
                out,
                resolved.display()
            )));
        }
        if let Some(j) = in_resolved.iter().position(|r| r == resolved) {
            return Err(InferError::OutputClash(format!(
                "{out} would overwrite {}, both being {}: write the output elsewhere",
                inputs[j],
                resolved.display()
            )));
        }
        let tmp = tmp_path(&out.path);
        let tmp_resolved = resolved_path(&tmp);
        let clash = in_resolved
            .iter()
            .position(|r| *r == tmp_resolved)
            .map(|j| &inputs[j])
            .or_else(|| {
                out_resolved
                    .iter()
                    .position(|r| *r == tmp_resolved)
                    .map(|j| &outputs[j])
            });
        if let Some(other) = clash {
            return Err(InferError::OutputClash(format!(
                "{out} is written through the temporary file {}, which would overwrite {other}: \
                 write the output elsewhere",
                tmp.display()
            )));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn resolved_paths_agree_across_spellings_of_new_files() {
        let dir = tempfile::tempdir().unwrap();
        fs::create_dir(dir.path().join("sub")).unwrap();
        fs::write(dir.path().join("in.json"), b"{}").unwrap();
        let canonical = fs::canonicalize(dir.path()).unwrap();
        assert_eq!(
            resolved_path(&dir.path().join("sub/../in.json")),
            canonical.join("in.json")
        );
        assert_eq!(
            resolved_path(&dir.path().join("sub/../new/deeper/x.json")),
            canonical.join("new/deeper/x.json")
        );
    }

    #[test]
    fn outputs_may_not_replace_inputs_or_each_other() {
        let dir = tempfile::tempdir().unwrap();
        let input = dir.path().join("in.jsonl");
        fs::write(&input, b"").unwrap();
        fs::create_dir(dir.path().join("sub")).unwrap();
        let inputs = [NamedPath::new("--input file", &input)];
        let same = dir.path().join("sub/../in.jsonl");
        let err = check_outputs(&[NamedPath::new("--json report", &same)], &inputs)
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("--json report")
                && err.contains(&same.display().to_string())
                && err.contains(&input.display().to_string()),
            "{err}"
        );

        let a = dir.path().join("a.json");
        let err = check_outputs(
            &[NamedPath::new("first", &a), NamedPath::new("second", &a)],
            &inputs,
        )
        .unwrap_err()
        .to_string();
        assert!(err.contains("first") && err.contains("second"), "{err}");

        // The temporary file of an output is an input, or another output.
        let tmp_input = dir.path().join("r.json.tmp");
        fs::write(&tmp_input, b"keep").unwrap();
        let err = check_outputs(
            &[NamedPath::new("report", dir.path().join("r.json"))],
            &[NamedPath::new("input", &tmp_input)],
        )
        .unwrap_err()
        .to_string();
        assert!(err.contains("r.json.tmp"), "{err}");
        let err = check_outputs(
            &[
                NamedPath::new("predictions", dir.path().join("p.tmp")),
                NamedPath::new("report", dir.path().join("p")),
            ],
            &[],
        )
        .unwrap_err()
        .to_string();
        assert!(
            err.contains("predictions") && err.contains("p.tmp"),
            "{err}"
        );

        check_outputs(
            &[
                NamedPath::new("report", dir.path().join("new/r.json")),
                NamedPath::new("predictions", &a),
            ],
            &inputs,
        )
        .unwrap();
    }
}
