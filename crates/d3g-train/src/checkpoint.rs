//! Training checkpoints that a killed run resumes: each is a folder
//! `checkpoints/step-N/{model.safetensors, model.json, optim.safetensors, state.json}`
//! (layout: [`d3g_model::model_files`]).
//!
//! A checkpoint folder is written under a fresh temporary name, every file fsynced, then renamed
//! into place, and only then does `latest` (itself replaced atomically) point at it, so a
//! kill at any moment leaves the previous checkpoint intact and `latest` readable. What a
//! kill can leave besides (temporary folders and files, a checkpoint folder `latest` does
//! not name yet, more than `keep` checkpoints) is removed by [`tidy`] when the run resumes.

use std::fs;
use std::path::{Path, PathBuf};

use d3g_fsio::sync_parent;
use d3g_model::model_files::{checkpoint_name, latest_checkpoint, step_of};

use crate::error::{Result, TrainError};

/// Writes a training checkpoint folder atomically: `fill(tmp_dir)` writes the files, then
/// the folder is renamed into `dir/step-N`, `latest` is updated, and all but the newest
/// `keep` checkpoints are removed.
pub fn commit_checkpoint(
    dir: &Path,
    step: u64,
    keep: usize,
    fill: impl FnOnce(&Path) -> Result<()>,
) -> Result<PathBuf> {
    fs::create_dir_all(dir).map_err(|e| TrainError::io("creating", dir, e))?;
    let name = checkpoint_name(step);
    // A fresh folder `.tmp-step-N.<random>.tmp`: never one that exists (or a link placed
    // there), so nothing is written into a folder that is not the run's.
    // On any error, dropping `tmp` removes it: a half-written checkpoint folder is of no
    // use to a resume.
    let tmp = d3g_fsio::TempDir::create(dir, &format!("tmp-{name}"))?;
    let target = dir.join(&name);
    fill(tmp.path())?;
    sync_parent(&tmp.path().join("x"));
    if target.exists() {
        fs::remove_dir_all(&target).map_err(|e| TrainError::io("replacing", &target, e))?;
    }
    fs::rename(tmp.path(), &target)
        .map_err(|e| TrainError::io(format!("renaming {} to", tmp.path().display()), &target, e))?;
    tmp.keep();
    sync_parent(&target);
    d3g_fsio::write_atomic(&dir.join("latest"), name.as_bytes())?;
    prune(dir, keep.max(1))?;
    Ok(target)
}

/// Brings the checkpoints folder of a killed run back to what the same run, never killed,
/// holds: removes what unfinished writes left (`.tmp-*` folders, `*.tmp` files), the
/// checkpoint folders after the one `latest` names (renamed into place by a run killed
/// before `latest` moved on; the resumed run writes them again), and all but the newest
/// `keep` of the rest. Without `latest` the newest complete folder counts as latest
/// ([`latest_checkpoint`]); with no checkpoint at all the run starts at step 0. Entries of
/// other names are left alone.
pub fn tidy(dir: &Path, keep: usize) -> Result<()> {
    if !dir.is_dir() {
        return Ok(());
    }
    let latest = latest_checkpoint(dir)?.and_then(|folder| {
        folder
            .file_name()
            .and_then(|n| step_of(&n.to_string_lossy()))
    });
    let remove = |path: &Path| -> Result<()> {
        if path.is_dir() {
            fs::remove_dir_all(path)
        } else {
            fs::remove_file(path)
        }
        .map_err(|e| TrainError::io("removing", path, e))
    };
    let mut kept = Vec::new();
    for entry in fs::read_dir(dir).map_err(|e| TrainError::io("reading", dir, e))? {
        let entry = entry.map_err(|e| TrainError::io("reading", dir, e))?;
        let name = entry.file_name().to_string_lossy().into_owned();
        if name.starts_with(".tmp-") || name.ends_with(".tmp") {
            remove(&entry.path())?;
        } else if let Some(step) = step_of(&name) {
            if latest.is_some_and(|l| step <= l) {
                kept.push((step, entry.path()));
            } else {
                remove(&entry.path())?;
            }
        }
    }
    kept.sort();
    let excess = kept.len().saturating_sub(keep.max(1));
    for (_, path) in &kept[..excess] {
        remove(path)?;
    }
    Ok(())
}

fn prune(dir: &Path, keep: usize) -> Result<()> {
    let mut names: Vec<String> = fs::read_dir(dir)
        .map_err(|e| TrainError::io("reading", dir, e))?
        .filter_map(|e| e.ok())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with("step-"))
        .collect();
    names.sort();
    let excess = names.len().saturating_sub(keep);
    for name in &names[..excess] {
        let path = dir.join(name);
        fs::remove_dir_all(&path).map_err(|e| TrainError::io("pruning", &path, e))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::json::write_json_atomic;

    fn killed() -> TrainError {
        TrainError::run("model.safetensors", "killed")
    }

    #[test]
    fn checkpoints_commit_point_latest_and_prune() {
        let dir = tempfile::tempdir().unwrap();
        let ck = dir.path().join("checkpoints");
        for step in [10, 20, 30] {
            commit_checkpoint(&ck, step, 2, |tmp| {
                write_json_atomic(&tmp.join("state.json"), &step)
            })
            .unwrap();
        }
        let latest = latest_checkpoint(&ck).unwrap().unwrap();
        assert_eq!(latest, ck.join("step-00000030"));
        assert!(!ck.join("step-00000010").exists());
        assert!(ck.join("step-00000020").exists());
        // A failure while filling leaves the previous checkpoint as latest, and no
        // half-written folder.
        let crashed = commit_checkpoint(&ck, 40, 2, |tmp| {
            fs::write(tmp.join("model.safetensors"), b"partial").unwrap();
            Err(killed())
        });
        assert!(crashed.is_err());
        assert_eq!(
            latest_checkpoint(&ck).unwrap().unwrap(),
            ck.join("step-00000030")
        );
        assert!(!fs::read_dir(&ck).unwrap().any(|e| e
            .unwrap()
            .file_name()
            .to_string_lossy()
            .starts_with(".tmp-")));
        assert!(!ck.join("step-00000040").exists());
    }

    #[test]
    fn tidy_leaves_what_an_uninterrupted_run_holds() {
        let dir = tempfile::tempdir().unwrap();
        let ck = dir.path().join("checkpoints");
        for step in [10, 20, 30] {
            commit_checkpoint(&ck, step, 3, |tmp| {
                write_json_atomic(&tmp.join("state.json"), &step)
            })
            .unwrap();
        }
        // A kill after step 40 was renamed into place, before `latest` named it; another
        // in the middle of writing step 50 and of replacing `latest`.
        fs::create_dir(ck.join("step-00000040")).unwrap();
        fs::write(ck.join("step-00000040/state.json"), b"40").unwrap();
        fs::create_dir(ck.join(".tmp-step-00000050")).unwrap();
        fs::write(ck.join(".tmp-step-00000050/model.safetensors"), b"half").unwrap();
        fs::write(ck.join("latest.tmp"), b"step-").unwrap();
        fs::write(ck.join("notes.txt"), b"mine").unwrap();
        tidy(&ck, 2).unwrap();
        let mut names: Vec<String> = fs::read_dir(&ck)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        names.sort();
        assert_eq!(
            names,
            ["latest", "notes.txt", "step-00000020", "step-00000030"]
        );
        assert_eq!(
            latest_checkpoint(&ck).unwrap().unwrap(),
            ck.join("step-00000030")
        );

        // No `latest`: the newest complete folder counts (a folder without state.json is
        // not a checkpoint), and nothing complete is removed.
        fs::remove_file(ck.join("latest")).unwrap();
        fs::create_dir(ck.join("step-00000099")).unwrap();
        assert_eq!(
            latest_checkpoint(&ck).unwrap().unwrap(),
            ck.join("step-00000030")
        );
        fs::remove_dir(ck.join("step-00000099")).unwrap();
        tidy(&ck, 2).unwrap();
        assert!(ck.join("step-00000020").exists() && ck.join("step-00000030").exists());
        assert!(ck.join("notes.txt").exists());
        tidy(&dir.path().join("absent"), 2).unwrap();
        assert!(latest_checkpoint(&dir.path().join("absent"))
            .unwrap()
            .is_none());
    }
}
