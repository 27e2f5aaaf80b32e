//! Writing files without ever opening an existing name for writing.

use std::collections::hash_map::RandomState;
use std::fs::{self, File, OpenOptions};
use std::hash::{BuildHasher, Hasher};
use std::io::{self, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{SystemTime, UNIX_EPOCH};

/// A file or folder that could not be created, written, synced or renamed.
#[derive(Debug, thiserror::Error)]
#[error("{action} {}", path.display())]
#[non_exhaustive]
pub struct WriteError {
    /// What was being done (`"creating"`, `"writing"`, `"renaming … to"`).
    pub action: String,
    /// The file or folder.
    pub path: PathBuf,
    /// The OS error.
    #[source]
    pub source: io::Error,
}

impl WriteError {
    /// `action` on `path` failed with `source`.
    pub fn new(action: impl Into<String>, path: impl Into<PathBuf>, source: io::Error) -> Self {
        Self {
            action: action.into(),
            path: path.into(),
            source,
        }
    }
}

/// How many fresh names are tried before giving up (each clash means another process made
/// that very name, so more than one in a row is already unlikely).
pub(crate) const ATTEMPTS: usize = 32;

/// 16 hex digits no other process can guess: std's per-process random hash keys over a
/// counter, the process id and the time.
pub(crate) fn random_suffix() -> String {
    static COUNTER: AtomicU64 = AtomicU64::new(0);
    let mut h = RandomState::new().build_hasher();
    h.write_u64(COUNTER.fetch_add(1, Ordering::Relaxed));
    h.write_u32(std::process::id());
    if let Ok(t) = SystemTime::now().duration_since(UNIX_EPOCH) {
        h.write_u128(t.as_nanos());
    }
    format!("{:016x}", h.finish())
}

/// A fresh temporary name for `path`, in its folder: `.<name>.<random>.tmp` (the name cut
/// to 64 characters, so the temporary name stays within every file system's limit).
pub fn temp_name(path: &Path) -> PathBuf {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().chars().take(64).collect::<String>())
        .unwrap_or_default();
    path.with_file_name(format!(".{name}.{}.tmp", random_suffix()))
}

/// The file name whose [`temp_name`] `name` is (cut to 64 characters as there), when
/// `name` has that form (`.<name>.<16 hex digits>.tmp`): what a write killed before its
/// rename leaves, for a command that tidies up after one.
pub fn temp_target(name: &str) -> Option<&str> {
    let inner = name.strip_prefix('.')?.strip_suffix(".tmp")?;
    let (target, suffix) = inner.rsplit_once('.')?;
    let random = suffix.len() == 16 && suffix.bytes().all(|b| b.is_ascii_hexdigit());
    (random && !target.is_empty()).then_some(target)
}

/// Creates the folder that will hold `path`, when `path` names one.
pub fn create_parent(path: &Path) -> Result<(), WriteError> {
    match path.parent().filter(|p| !p.as_os_str().is_empty()) {
        Some(parent) => {
            fs::create_dir_all(parent).map_err(|e| WriteError::new("creating", parent, e))
        }
        None => Ok(()),
    }
}

/// Creates a file at a fresh [`temp_name`] of `path`, failing rather than opening a name
/// that exists.
fn create_temp_file(path: &Path) -> Result<(PathBuf, File), WriteError> {
    let mut last = None;
    for _ in 0..ATTEMPTS {
        let tmp = temp_name(path);
        match OpenOptions::new().write(true).create_new(true).open(&tmp) {
            Ok(file) => return Ok((tmp, file)),
            Err(e) if e.kind() == io::ErrorKind::AlreadyExists => last = Some((tmp, e)),
            Err(e) => return Err(WriteError::new("creating a temporary file for", path, e)),
        }
    }
    let (tmp, e) = last.expect("at least one attempt");
    Err(WriteError::new("creating", tmp, e))
}

/// Writes a file atomically: `write` fills a fresh temporary file beside `path` (see
/// [`temp_name`]), which is then fsynced and renamed over `path`, and the folder is
/// fsynced. On any error the temporary file is removed and `path` keeps its old content.
/// The folder of `path` must exist ([`create_parent`]). `write` may fail with any error
/// that a [`WriteError`] converts into.
pub fn write_atomic_with<E: From<WriteError>>(
    path: &Path,
    write: impl FnOnce(&mut File) -> Result<(), E>,
) -> Result<(), E> {
    let (tmp, mut file) = create_temp_file(path)?;
    let written = write(&mut file).and_then(|()| {
        file.sync_all()
            .map_err(|e| E::from(WriteError::new("syncing", &tmp, e)))
    });
    drop(file);
    let placed = written.and_then(|()| {
        fs::rename(&tmp, path).map_err(|e| {
            E::from(WriteError::new(
                format!("renaming {} to", tmp.display()),
                path,
                e,
            ))
        })
    });
    if placed.is_err() {
        // The temporary file is ours and incomplete: remove it.
        let _ = fs::remove_file(&tmp);
    }
    placed?;
    sync_parent(path);
    Ok(())
}

/// Writes `bytes` to `path` atomically ([`write_atomic_with`]).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), WriteError> {
    write_atomic_with(path, |file| {
        file.write_all(bytes)
            .map_err(|e| WriteError::new("writing", path, e))
    })
}

/// Writes `bytes` to a file that must not exist yet (the inside of a folder being filled
/// before it is renamed into place): an existing name, link or not, is an error and is
/// left as it is. A failed write removes the file. Not fsynced.
pub fn write_new(path: &Path, bytes: &[u8]) -> Result<(), WriteError> {
    let mut file = OpenOptions::new()
        .write(true)
        .create_new(true)
        .open(path)
        .map_err(|e| WriteError::new("creating", path, e))?;
    let written = file
        .write_all(bytes)
        .map_err(|e| WriteError::new("writing", path, e));
    drop(file);
    if written.is_err() {
        let _ = fs::remove_file(path);
    }
    written
}

/// Fsyncs the folder holding `path`, which makes a rename into it durable. Not every
/// platform allows opening a folder, so a failure is ignored.
pub fn sync_parent(path: &Path) {
    let parent = match path.parent() {
        Some(p) if p.as_os_str().is_empty() => Path::new("."),
        Some(p) => p,
        None => return,
    };
    let _ = File::open(parent).and_then(|d| d.sync_all());
}

#[cfg(test)]
mod tests {
    use super::*;

    use d3g_testkit::file_names as names;

    #[test]
    fn temporary_names_are_fresh_hidden_and_beside_the_target() {
        let a = temp_name(Path::new("out/report.json"));
        let b = temp_name(Path::new("out/report.json"));
        assert_ne!(a, b);
        assert_eq!(a.parent(), Some(Path::new("out")));
        let name = a.file_name().unwrap().to_string_lossy().into_owned();
        assert!(
            name.starts_with(".report.json.") && name.ends_with(".tmp"),
            "{name}"
        );
        let long = temp_name(Path::new(&"x".repeat(250)));
        assert!(long.as_os_str().len() < 100);
        assert_eq!(temp_target(&name), Some("report.json"));
        for other in [
            "report.json",
            ".report.json.tmp",
            ".report.json.0123456789abcdeg.tmp",
            "..0123456789abcdef.tmp",
            "report.json.0123456789abcdef.tmp",
        ] {
            assert_eq!(temp_target(other), None, "{other}");
        }
    }

    #[test]
    fn replaces_the_whole_file_and_leaves_nothing_else() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.json");
        write_atomic(&p, b"first version").unwrap();
        write_atomic(&p, b"2nd").unwrap();
        assert_eq!(fs::read(&p).unwrap(), b"2nd");
        assert_eq!(names(dir.path()), ["a.json"]);
    }

    #[test]
    fn a_failed_write_or_rename_keeps_the_old_file_and_removes_the_temporary() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.txt");
        write_atomic(&p, b"good").unwrap();
        let err = write_atomic_with(&p, |f| {
            f.write_all(b"half").unwrap();
            Err(WriteError::new(
                "writing",
                "disk",
                io::Error::other("disk full"),
            ))
        });
        assert!(err.is_err());
        assert_eq!(fs::read(&p).unwrap(), b"good");
        assert_eq!(names(dir.path()), ["a.txt"]);

        // A non-empty folder cannot be replaced by a file: the rename fails.
        let q = dir.path().join("report.json");
        fs::create_dir(&q).unwrap();
        fs::write(q.join("inside"), b"x").unwrap();
        let err = write_atomic(&q, b"{}").unwrap_err().to_string();
        assert!(
            err.contains("renaming") && err.contains("report.json"),
            "{err}"
        );
        assert_eq!(names(dir.path()), ["a.txt", "report.json"]);
        assert_eq!(fs::read(q.join("inside")).unwrap(), b"x");

        // A missing folder names the target.
        let err = write_atomic(&dir.path().join("no/such.json"), b"x")
            .unwrap_err()
            .to_string();
        assert!(err.contains("such.json"), "{err}");
    }

    #[cfg(unix)]
    #[test]
    fn links_at_the_target_are_replaced_not_written_through() {
        let dir = tempfile::tempdir().unwrap();
        let card = dir.path().join("card.json");
        fs::write(&card, b"the card").unwrap();
        let hard = dir.path().join("out.json");
        fs::hard_link(&card, &hard).unwrap();
        let soft = dir.path().join("soft.json");
        std::os::unix::fs::symlink(&card, &soft).unwrap();
        write_atomic(&hard, b"new").unwrap();
        write_atomic(&soft, b"new").unwrap();
        assert_eq!(fs::read(&card).unwrap(), b"the card");
        assert_eq!(fs::read(&hard).unwrap(), b"new");
        assert!(!fs::symlink_metadata(&soft)
            .unwrap()
            .file_type()
            .is_symlink());
    }

    /// A hard link where a temporary file used to be written (`<name>.tmp`), pointing at a
    /// model card, is not written through: the card keeps its bytes.
    #[cfg(unix)]
    #[test]
    fn a_link_at_the_old_temporary_name_is_not_written_through() {
        let dir = tempfile::tempdir().unwrap();
        let card = dir.path().join("m.json");
        fs::write(&card, b"{\"card\": 1}").unwrap();
        fs::hard_link(&card, dir.path().join("report.json.tmp")).unwrap();
        write_atomic(&dir.path().join("report.json"), b"[1]").unwrap();
        assert_eq!(fs::read(&card).unwrap(), b"{\"card\": 1}");
        assert_eq!(fs::read(dir.path().join("report.json")).unwrap(), b"[1]");
    }

    #[test]
    fn write_new_refuses_an_existing_name_and_leaves_it() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("0_rgb.png");
        write_new(&p, b"one").unwrap();
        let err = write_new(&p, b"two").unwrap_err().to_string();
        assert!(
            err.contains("creating") && err.contains("0_rgb.png"),
            "{err}"
        );
        assert_eq!(fs::read(&p).unwrap(), b"one");
    }
}
