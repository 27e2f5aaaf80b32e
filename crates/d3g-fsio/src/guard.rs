//! Refusing outputs that would replace an input or each other, compared as files: two
//! spellings of one path (relative, absolute, through `..` or a symbolic link) and two hard
//! links to one file are the same file.

use std::fs;
use std::path::{Path, PathBuf};

/// Where `path` lands on the file system: its canonical form where it exists; otherwise its
/// nearest existing ancestor, canonicalised, with the remaining components appended. Two
/// spellings of one path resolve alike, also for a file that is yet to be written.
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

/// What identifies the file at a path: its device and inode where it exists (unix, links
/// followed), and its [`resolved_path`] in any case.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FileKey {
    resolved: PathBuf,
    id: Option<(u64, u64)>,
}

impl FileKey {
    /// The key of the file at `path` (or of the file that will be written there).
    pub fn of(path: &Path) -> Self {
        Self {
            resolved: resolved_path(path),
            id: file_id(path),
        }
    }

    /// Whether the two keys name one file: the same device and inode when both exist,
    /// else the same resolved path.
    pub fn same(&self, other: &Self) -> bool {
        match (self.id, other.id) {
            (Some(a), Some(b)) => a == b,
            _ => self.resolved == other.resolved,
        }
    }

    /// The resolved path.
    pub fn resolved(&self) -> &Path {
        &self.resolved
    }
}

#[cfg(unix)]
fn file_id(path: &Path) -> Option<(u64, u64)> {
    use std::os::unix::fs::MetadataExt;
    fs::metadata(path).ok().map(|m| (m.dev(), m.ino()))
}

#[cfg(not(unix))]
fn file_id(_: &Path) -> Option<(u64, u64)> {
    None
}

/// Whether the file at `path` (links followed) has other hard links, so that a file of
/// any name may be it. False where it does not exist, and off unix.
pub fn is_hard_linked(path: &Path) -> bool {
    #[cfg(unix)]
    {
        use std::os::unix::fs::MetadataExt;
        fs::metadata(path).is_ok_and(|m| m.is_file() && m.nlink() > 1)
    }
    #[cfg(not(unix))]
    {
        let _ = path;
        false
    }
}

/// Whether `a` and `b` are one file ([`FileKey::same`]).
pub fn same_file(a: &Path, b: &Path) -> bool {
    FileKey::of(a).same(&FileKey::of(b))
}

/// A file a command reads or writes, with what it is for error messages (for example
/// `"--json report"`, `"model card"`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct NamedPath {
    /// What the file is.
    pub role: String,
    /// The path as given.
    pub path: PathBuf,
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

/// `path (role)`.
impl std::fmt::Display for NamedPath {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{} ({})", self.path.display(), self.role)
    }
}

/// Outputs that would destroy an input or each other; the message names both files and
/// their roles. (The files are boxed to keep the error small in the enums that wrap it.)
#[derive(Debug, Clone, thiserror::Error)]
#[non_exhaustive]
pub enum OutputClash {
    /// An output is the same file as an input.
    #[error(
        "{output} would overwrite {input}, both being {}: write the output elsewhere",
        file.display()
    )]
    ReplacesInput {
        /// The output.
        output: Box<NamedPath>,
        /// The input it would replace.
        input: Box<NamedPath>,
        /// The file both name.
        file: PathBuf,
    },
    /// Two outputs are the same file.
    #[error(
        "{first} and {second} are the same file, {}: give each output its own path",
        file.display()
    )]
    SameOutput {
        /// The output listed first.
        first: Box<NamedPath>,
        /// The other.
        second: Box<NamedPath>,
        /// The file both name.
        file: PathBuf,
    },
}

/// Refuses a set of outputs that would destroy an input or each other: an error when an
/// output is the same file ([`FileKey::same`]) as an input or as another output. Run it
/// before anything is read or written, with every file the command writes as an output
/// and every file it reads (or that belongs to the user, such as a model's card) as an
/// input.
pub fn check_outputs(outputs: &[NamedPath], inputs: &[NamedPath]) -> Result<(), OutputClash> {
    let keys = |files: &[NamedPath]| -> Vec<FileKey> {
        files.iter().map(|f| FileKey::of(&f.path)).collect()
    };
    let (out_keys, in_keys) = (keys(outputs), keys(inputs));
    for (k, key) in out_keys.iter().enumerate() {
        if let Some(j) = (0..k).find(|&j| out_keys[j].same(key)) {
            return Err(OutputClash::SameOutput {
                first: Box::new(outputs[j].clone()),
                second: Box::new(outputs[k].clone()),
                file: key.resolved.clone(),
            });
        }
        if let Some(j) = in_keys.iter().position(|i| i.same(key)) {
            return Err(OutputClash::ReplacesInput {
                output: Box::new(outputs[k].clone()),
                input: Box::new(inputs[j].clone()),
                file: key.resolved.clone(),
            });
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
        .unwrap_err();
        assert!(matches!(err, OutputClash::SameOutput { .. }));
        let err = err.to_string();
        assert!(err.contains("first") && err.contains("second"), "{err}");

        check_outputs(
            &[
                NamedPath::new("report", dir.path().join("new/r.json")),
                NamedPath::new("predictions", &a),
            ],
            &inputs,
        )
        .unwrap();
    }

    #[cfg(unix)]
    #[test]
    fn hard_and_symbolic_links_are_the_file_they_name() {
        let dir = tempfile::tempdir().unwrap();
        let card = dir.path().join("m.json");
        fs::write(&card, b"{}").unwrap();
        let hard = dir.path().join("report.json");
        fs::hard_link(&card, &hard).unwrap();
        let soft = dir.path().join("soft.json");
        std::os::unix::fs::symlink(&card, &soft).unwrap();
        let inputs = [NamedPath::new("model card", &card)];
        for out in [&hard, &soft] {
            let err = check_outputs(&[NamedPath::new("--json report", out)], &inputs)
                .unwrap_err()
                .to_string();
            assert!(err.contains("model card") && err.contains("--json report"));
        }
        let err = check_outputs(
            &[
                NamedPath::new("first", &hard),
                NamedPath::new("second", &soft),
            ],
            &[],
        )
        .unwrap_err()
        .to_string();
        assert!(err.contains("first") && err.contains("second"), "{err}");
        assert!(same_file(&hard, &card) && !same_file(&hard, &dir.path().join("x")));
    }
}
