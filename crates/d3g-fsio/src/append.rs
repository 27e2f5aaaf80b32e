//! Appending to a log (a run's `metrics.jsonl`): the one write that opens an existing name,
//! so it opens only a plain file that nothing else is, never a link.

use std::fs::{self, File, Metadata, OpenOptions};
use std::io;
use std::path::Path;

use crate::atomic::WriteError;

/// How often a name that appears or is replaced while it is being opened is looked at
/// again before giving up.
const ATTEMPTS: usize = 8;

/// The refusal to append to `path`, for `reason`.
fn refusal(path: &Path, reason: String) -> WriteError {
    WriteError::new("refusing to append to", path, io::Error::other(reason))
}

/// Why appending to the file described by `meta` (links not followed) would write into
/// another file, if it would.
fn shared(meta: &Metadata) -> Option<String> {
    let kind = meta.file_type();
    if kind.is_symlink() {
        return Some(
            "it is a symbolic link, and appending would write into the file it points to: \
             remove the link"
                .to_string(),
        );
    }
    if !kind.is_file() {
        return Some("it is not a plain file".to_string());
    }
    #[cfg(unix)]
    {
        use std::os::unix::fs::MetadataExt;
        if meta.nlink() > 1 {
            return Some(format!(
                "the file has {} names (hard links), and appending would change it under the \
                 others too: replace it with a copy of its own, or remove it",
                meta.nlink()
            ));
        }
    }
    None
}

/// Refuses a `path` that [`open_append`] would refuse as it is now: a symbolic link, a file
/// with other hard links, or anything but a plain file. A missing `path` is fine. A command
/// calls it before it writes anything, so that a refusal leaves everything as it was.
pub fn check_append(path: &Path) -> Result<(), WriteError> {
    match fs::symlink_metadata(path) {
        Err(e) if e.kind() == io::ErrorKind::NotFound => Ok(()),
        Err(e) => Err(WriteError::new("inspecting", path, e)),
        Ok(meta) => shared(&meta).map_or(Ok(()), |reason| Err(refusal(path, reason))),
    }
}

#[cfg(unix)]
fn same_inode(a: &Metadata, b: &Metadata) -> bool {
    use std::os::unix::fs::MetadataExt;
    (a.dev(), a.ino()) == (b.dev(), b.ino())
}

#[cfg(not(unix))]
fn same_inode(_: &Metadata, _: &Metadata) -> bool {
    true
}

/// Opens `path` for appending, creating it when missing: the log a command extends, and
/// the one write that opens an existing name. So that it never writes into another file,
/// it opens only a plain file with no other name: a symbolic link at `path`, a file with
/// other hard links and anything but a plain file are refused ([`check_append`]); the file
/// opened must be the one looked at (device and inode), so a link swapped in meanwhile is
/// refused too; and a missing file is created with `create_new`, which fails rather than
/// follow a link placed at the name in the meantime.
pub fn open_append(path: &Path) -> Result<File, WriteError> {
    for _ in 0..ATTEMPTS {
        let looked = match fs::symlink_metadata(path) {
            Err(e) if e.kind() == io::ErrorKind::NotFound => {
                match OpenOptions::new().append(true).create_new(true).open(path) {
                    Ok(file) => return Ok(file),
                    // Made meanwhile: look at it.
                    Err(e) if e.kind() == io::ErrorKind::AlreadyExists => continue,
                    Err(e) => return Err(WriteError::new("creating", path, e)),
                }
            }
            Err(e) => return Err(WriteError::new("inspecting", path, e)),
            Ok(meta) => meta,
        };
        if let Some(reason) = shared(&looked) {
            return Err(refusal(path, reason));
        }
        let file = match OpenOptions::new().append(true).open(path) {
            Ok(file) => file,
            // Removed meanwhile: look again.
            Err(e) if e.kind() == io::ErrorKind::NotFound => continue,
            Err(e) => return Err(WriteError::new("opening", path, e)),
        };
        let opened = file
            .metadata()
            .map_err(|e| WriteError::new("inspecting", path, e))?;
        if !same_inode(&looked, &opened) {
            return Err(refusal(
                path,
                "it was replaced by another file while it was being opened".to_string(),
            ));
        }
        if let Some(reason) = shared(&opened) {
            return Err(refusal(path, reason));
        }
        return Ok(file);
    }
    Err(refusal(
        path,
        "it kept appearing and disappearing while it was being opened".to_string(),
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Write;

    #[test]
    fn creates_a_missing_log_and_appends_to_its_own() {
        let dir = tempfile::tempdir().unwrap();
        let log = dir.path().join("metrics.jsonl");
        check_append(&log).unwrap();
        open_append(&log).unwrap().write_all(b"one\n").unwrap();
        check_append(&log).unwrap();
        open_append(&log).unwrap().write_all(b"two\n").unwrap();
        assert_eq!(fs::read(&log).unwrap(), b"one\ntwo\n");
    }

    #[cfg(unix)]
    #[test]
    fn links_and_other_files_are_refused_and_left_as_they_are() {
        let dir = tempfile::tempdir().unwrap();
        let victim = dir.path().join("victim.txt");
        fs::write(&victim, b"keep").unwrap();
        let hard = dir.path().join("hard.jsonl");
        fs::hard_link(&victim, &hard).unwrap();
        let soft = dir.path().join("soft.jsonl");
        std::os::unix::fs::symlink(&victim, &soft).unwrap();
        let dangling = dir.path().join("dangling.jsonl");
        std::os::unix::fs::symlink(dir.path().join("nowhere"), &dangling).unwrap();
        let folder = dir.path().join("folder.jsonl");
        fs::create_dir(&folder).unwrap();
        for (path, words) in [
            (&hard, "2 names (hard links)"),
            (&soft, "symbolic link"),
            (&dangling, "symbolic link"),
            (&folder, "not a plain file"),
        ] {
            for err in [
                check_append(path).unwrap_err(),
                open_append(path).unwrap_err(),
            ] {
                let shown = format!("{err}: {}", std::error::Error::source(&err).unwrap());
                assert!(
                    shown.contains("refusing to append to")
                        && shown.contains(&path.display().to_string())
                        && shown.contains(words),
                    "{shown}"
                );
            }
        }
        assert_eq!(fs::read(&victim).unwrap(), b"keep");
        assert!(!dir.path().join("nowhere").exists());
    }
}
