//! Folders filled before they are renamed into place, and the tidying of those a killed
//! process left behind.
//!
//! A [`TempDir`] is `.<stem>.<random>.tmp` inside its parent, created new. Beside it lies
//! its owner's lock, `.<stem>.<random>.lock`: a file created before the folder and held
//! locked ([`File::lock`], an advisory lock the operating system releases when the process
//! ends, however it ends) for as long as the folder is being filled. So a folder whose lock
//! nobody holds belongs to no living process, and [`remove_stale_temp_dirs`] may remove it;
//! one whose lock is held is another process's work in progress and is left alone.
//!
//! The lock is taken before the folder exists and dropped only after the folder has been
//! renamed away or removed, so no folder ever exists unlocked while its owner lives. A
//! folder without its lock file was left by something else (a version of d3g without
//! locks, a user) and is never removed. Where the platform has no file locks, nothing is
//! ever judged stale.

use std::fs::{self, File, OpenOptions, TryLockError};
use std::io;
use std::path::{Path, PathBuf};

use crate::atomic::{random_suffix, temp_target, WriteError, ATTEMPTS};

/// A fresh folder being filled by this process. Dropped without [`TempDir::keep`], it is
/// removed with what it holds (the work failed or was abandoned); its lock is released
/// either way.
#[derive(Debug)]
pub struct TempDir {
    path: PathBuf,
    lock_path: PathBuf,
    /// Held locked while the value lives; `None` once kept.
    lock: Option<File>,
}

impl TempDir {
    /// Creates `.<stem>.<random>.tmp` inside `parent` (which must exist), after its lock
    /// `.<stem>.<random>.lock`; an existing name is never reused.
    pub fn create(parent: &Path, stem: &str) -> Result<TempDir, WriteError> {
        let mut last = None;
        for _ in 0..ATTEMPTS {
            let random = random_suffix();
            let lock_path = parent.join(format!(".{stem}.{random}.lock"));
            let lock = match OpenOptions::new()
                .write(true)
                .create_new(true)
                .open(&lock_path)
            {
                Ok(file) => file,
                Err(e) if e.kind() == io::ErrorKind::AlreadyExists => {
                    last = Some((lock_path, e));
                    continue;
                }
                Err(e) => {
                    return Err(WriteError::new(
                        "creating a temporary folder's lock in",
                        parent,
                        e,
                    ))
                }
            };
            match lock.try_lock() {
                // Unsupported here: the folder can never be judged stale, which is safe.
                Ok(()) | Err(TryLockError::Error(_)) => {}
                Err(TryLockError::WouldBlock) => {
                    // Someone locked a file we have just created: not ours to use.
                    last = Some((lock_path, io::Error::from(io::ErrorKind::WouldBlock)));
                    continue;
                }
            }
            let path = parent.join(format!(".{stem}.{random}.tmp"));
            match fs::create_dir(&path) {
                Ok(()) => {
                    return Ok(TempDir {
                        path,
                        lock_path,
                        lock: Some(lock),
                    })
                }
                Err(e) => {
                    drop(lock);
                    let _ = fs::remove_file(&lock_path);
                    if e.kind() != io::ErrorKind::AlreadyExists {
                        return Err(WriteError::new("creating a temporary folder in", parent, e));
                    }
                    last = Some((path, e));
                }
            }
        }
        let (path, e) = last.expect("at least one attempt");
        Err(WriteError::new("creating", path, e))
    }

    /// The folder.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The folder has been renamed into place (or is to stay where it is): it is not
    /// removed, and its lock is released and removed.
    pub fn keep(mut self) {
        self.release();
    }

    fn release(&mut self) {
        if let Some(lock) = self.lock.take() {
            // Removed while still held, so that no other process finds the lock free
            // while the folder is still there.
            let _ = fs::remove_file(&self.lock_path);
            drop(lock);
        }
    }
}

impl AsRef<Path> for TempDir {
    fn as_ref(&self) -> &Path {
        &self.path
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        if self.lock.is_some() {
            let _ = fs::remove_dir_all(&self.path);
            self.release();
        }
    }
}

/// Removes, inside `parent`, the [`TempDir`]s of `stem` that a killed process left: each
/// `.<stem>.<random>.tmp` folder whose lock file exists and is held by no process, with
/// that lock file. Folders another process is filling, and folders without a lock file,
/// are left alone. Returns the folders removed. A missing `parent` holds nothing.
pub fn remove_stale_temp_dirs(parent: &Path, stem: &str) -> Result<Vec<PathBuf>, WriteError> {
    let entries = match fs::read_dir(parent) {
        Ok(entries) => entries,
        Err(e) if e.kind() == io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(WriteError::new("reading", parent, e)),
    };
    let mut removed = Vec::new();
    for entry in entries {
        let entry = entry.map_err(|e| WriteError::new("reading", parent, e))?;
        let name = entry.file_name().to_string_lossy().into_owned();
        // `.<stem>.<random>.tmp`, the random part being what `temp_target` checks.
        let Some(random) =
            (temp_target(&name) == Some(stem)).then(|| &name[stem.len() + 2..name.len() - 4])
        else {
            continue;
        };
        // A real folder only: a link at a temporary name is not ours to follow.
        if !entry.file_type().is_ok_and(|t| t.is_dir()) {
            continue;
        }
        let lock_path = parent.join(format!(".{stem}.{random}.lock"));
        let Ok(lock) = File::open(&lock_path) else {
            continue;
        };
        if lock.try_lock().is_err() {
            continue; // held (work in progress), or no locks on this platform
        }
        let dir = entry.path();
        fs::remove_dir_all(&dir).map_err(|e| WriteError::new("removing", &dir, e))?;
        let _ = fs::remove_file(&lock_path);
        drop(lock);
        removed.push(dir);
    }
    removed.sort();
    Ok(removed)
}

#[cfg(test)]
mod tests {
    use super::*;

    use d3g_testkit::file_names as names;

    #[test]
    fn temporary_folders_are_fresh_and_locked_beside() {
        let dir = tempfile::tempdir().unwrap();
        let a = TempDir::create(dir.path(), "dataset_sim").unwrap();
        let b = TempDir::create(dir.path(), "dataset_sim").unwrap();
        assert!(a.path().is_dir() && b.path().is_dir() && a.path() != b.path());
        let name = a.path().file_name().unwrap().to_string_lossy().into_owned();
        assert!(
            name.starts_with(".dataset_sim.") && name.ends_with(".tmp"),
            "{name}"
        );
        assert_eq!(names(dir.path()).len(), 4, "two folders and their locks");
    }

    #[test]
    fn dropped_folders_are_removed_and_kept_ones_lose_only_their_lock() {
        let dir = tempfile::tempdir().unwrap();
        let failed = TempDir::create(dir.path(), "cache").unwrap();
        fs::write(failed.path().join("half"), b"x").unwrap();
        drop(failed);
        assert!(names(dir.path()).is_empty());

        let done = TempDir::create(dir.path(), "cache").unwrap();
        let target = dir.path().join("cache");
        fs::rename(done.path(), &target).unwrap();
        done.keep();
        assert_eq!(names(dir.path()), ["cache"]);
    }

    /// A process killed while filling its folder leaves the folder and an unlocked lock
    /// file, as here; a living owner's folder (its lock held), a folder without a lock file,
    /// another stem's folder and a link at a temporary name stay.
    #[test]
    fn only_folders_whose_lock_nobody_holds_are_removed() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path();
        let killed = ".cache.0123456789abcdef";
        fs::create_dir(p.join(format!("{killed}.tmp"))).unwrap();
        fs::write(p.join(format!("{killed}.tmp/half")), b"x").unwrap();
        fs::write(p.join(format!("{killed}.lock")), b"").unwrap();
        fs::create_dir(p.join(".cache.00000000000000aa.tmp")).unwrap(); // no lock file
        fs::create_dir(p.join(".other.0123456789abcdef.tmp")).unwrap();
        fs::write(p.join(".other.0123456789abcdef.lock"), b"").unwrap();
        let living = TempDir::create(p, "cache").unwrap();
        #[cfg(unix)]
        {
            std::os::unix::fs::symlink(living.path(), p.join(".cache.fedcba9876543210.tmp"))
                .unwrap();
            fs::write(p.join(".cache.fedcba9876543210.lock"), b"").unwrap();
        }

        let removed = remove_stale_temp_dirs(p, "cache").unwrap();
        assert_eq!(removed, [p.join(format!("{killed}.tmp"))]);
        assert!(!p.join(format!("{killed}.lock")).exists());
        assert!(living.path().is_dir());
        assert!(p.join(".cache.00000000000000aa.tmp").is_dir());
        assert!(p.join(".other.0123456789abcdef.tmp").is_dir());
        assert!(remove_stale_temp_dirs(&p.join("missing"), "cache")
            .unwrap()
            .is_empty());
    }
}
