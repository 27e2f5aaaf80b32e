//! Keeping a build from writing over the dataset's own files ([`check_output`]).

use std::path::{Path, PathBuf};

use d3g_fsio::{FileKey, NamedPath, OutputClash};
use serde::Deserialize;

use super::{report_path, Skipped};
use crate::error::{DataError, Result};
use crate::manifest::Domain;

/// The folders that make up the dataset tree under `root`, links resolved: the root, its
/// `dataset_sim/` and `dataset_real/`, and every folder directly inside those (the scenes);
/// and VMRD's `JPEGImages/`, `Annotations/`, `ImageSets/`, `ImageSets/Main/` and `Grasps/`.
fn dataset_folders(root: &Path) -> Vec<PathBuf> {
    let mut folders: Vec<PathBuf> = std::fs::canonicalize(root).into_iter().collect();
    for vmrd in [
        "JPEGImages",
        "Annotations",
        "ImageSets",
        "ImageSets/Main",
        "Grasps",
    ] {
        folders.extend(std::fs::canonicalize(root.join(vmrd)));
    }
    for domain in [Domain::Sim, Domain::Real] {
        let tree = root.join(domain.folder());
        folders.extend(std::fs::canonicalize(&tree));
        if let Ok(entries) = std::fs::read_dir(&tree) {
            folders.extend(
                entries
                    .flatten()
                    .filter_map(|e| std::fs::canonicalize(e.path()).ok())
                    .filter(|p| p.is_dir()),
            );
        }
    }
    folders
}

/// Whether `path` holds a manifest this builder wrote (any format version).
fn is_manifest_file(path: &Path) -> bool {
    #[derive(Deserialize)]
    struct Header {
        #[allow(dead_code)]
        version: u32,
        #[allow(dead_code)]
        root: PathBuf,
        #[allow(dead_code)]
        records: Vec<serde::de::IgnoredAny>,
    }
    std::fs::read(path).is_ok_and(|bytes| serde_json::from_slice::<Header>(&bytes).is_ok())
}

/// Whether `path` holds a skipped-sample report this builder wrote.
fn is_report_file(path: &Path) -> bool {
    std::fs::read(path).is_ok_and(|bytes| serde_json::from_slice::<Vec<Skipped>>(&bytes).is_ok())
}

/// Refuses output paths that would overwrite the dataset itself: an existing `out` that
/// lies inside the tree under `root` (the root, `dataset_sim/`, `dataset_real/` or a scene
/// folder, links resolved, so every input file of the build counts) and is not a manifest
/// this builder wrote, and likewise its report [`report_path`] unless it is a report this
/// builder wrote. A previous manifest (and report) may be replaced wherever it lies; paths
/// that do not exist yet are fine. An existing output that is a hard link to a file of the
/// tree is refused too, and so are a manifest and report that are one file.
pub fn check_output(root: &Path, out: &Path) -> Result<()> {
    let report = report_path(out);
    let targets = [
        (out, "a manifest written by `d3g data build`"),
        (
            report.as_path(),
            "a skipped-sample report written by `d3g data build`",
        ),
    ];
    let mut tree: Option<Vec<PathBuf>> = None;
    for (k, (path, what)) in targets.into_iter().enumerate() {
        let Ok(target) = std::fs::canonicalize(path) else {
            continue;
        };
        let ours = match k {
            0 => is_manifest_file(path),
            _ => is_report_file(path),
        };
        if ours {
            continue;
        }
        let folders = tree.get_or_insert_with(|| dataset_folders(root));
        if folders.iter().any(|f| target.starts_with(f)) {
            return Err(DataError::Output {
                path: path.to_path_buf(),
                problem: format!(
                    "it lies inside the dataset under {} and is not {what}; \
                     choose an output path outside the dataset's files",
                    root.display()
                ),
            });
        }
        // Outside the tree by its path, but perhaps a hard link to one of its files.
        let key = FileKey::of(path);
        for folder in folders.iter() {
            let Ok(entries) = std::fs::read_dir(folder) else {
                continue;
            };
            for entry in entries.flatten() {
                if entry.file_type().is_ok_and(|t| t.is_file())
                    && FileKey::of(&entry.path()).same(&key)
                {
                    return Err(DataError::OutputClash(OutputClash::ReplacesInput {
                        output: Box::new(NamedPath::new(ROLES[k], path)),
                        input: Box::new(NamedPath::new("dataset file", entry.path())),
                        file: key.resolved().to_path_buf(),
                    }));
                }
            }
        }
    }
    d3g_fsio::check_outputs(
        &[
            NamedPath::new(ROLES[0], out),
            NamedPath::new(ROLES[1], &report),
        ],
        &[],
    )?;
    Ok(())
}

/// The roles of the manifest and of its report in error messages.
const ROLES: [&str; 2] = ["manifest output", "skipped-sample report"];
