//! The file writes of every d3g crate that writes files, in one place (docs/outputs.md):
//!
//! - [`write_atomic`] / [`write_atomic_with`]: a file is replaced through a temporary file
//!   that is created fresh (`create_new`) under an unpredictable name beside it
//!   (`.<name>.<random>.tmp`), written, fsynced and renamed over the target. A reader sees
//!   the old file or the whole new one; a failed write removes the temporary file; and as
//!   no existing name is ever opened for writing, a link placed at any name (the target's,
//!   a guessed temporary name) is replaced, never written through.
//! - [`write_new`] and [`TempDir`]: files and folders that must not exist yet (the inside
//!   of a fresh folder, the folder itself), with the same refusal to open an existing name.
//!   A `TempDir` is held locked by its process while it is filled, so that
//!   [`remove_stale_temp_dirs`] can remove the folders of killed processes and only those.
//! - [`open_append`]: the one write that opens an existing name, a log a command extends
//!   (a run's `metrics.jsonl`); it opens only a plain file with no other name, never a
//!   symbolic link or a file with other hard links ([`check_append`] refuses those early).
//! - [`check_outputs`]: the guard a command runs before it writes anything. Every output is
//!   compared with every input and every other output as files (device and inode on unix,
//!   links resolved; canonical paths elsewhere and for files yet to be written), and a
//!   clash is an [`OutputClash`] naming both paths and their roles.
//!
//! Invariant: std and thiserror only, so any crate may depend on it.
#![deny(missing_docs)]

mod append;
mod atomic;
mod guard;
mod temp_dir;

pub use append::{check_append, open_append};
pub use atomic::{
    create_parent, sync_parent, temp_name, temp_target, write_atomic, write_atomic_with, write_new,
    WriteError,
};
pub use guard::{
    check_outputs, is_hard_linked, resolved_path, same_file, FileKey, NamedPath, OutputClash,
};
pub use temp_dir::{remove_stale_temp_dirs, TempDir};
