//! Checkpoints on disk: atomic file writes, model weights (safetensors, our parameter
//! names) with a JSON "model card", and training checkpoints that a killed run resumes.
//!
//! Layout of a run folder's checkpoints:
//! ```text
//! checkpoints/step-00000500/{model.safetensors, model.json, optim.safetensors, state.json}
//! checkpoints/latest            (text: the name of the newest complete checkpoint)
//! best.safetensors + best.json  (best validation score so far)
//! ```
//! A checkpoint folder is written under a temporary name, every file fsynced, then renamed
//! into place, and only then does `latest` (itself replaced atomically) point at it, so a
//! kill at any moment leaves the previous checkpoint intact and `latest` readable. What a
//! kill can leave besides (temporary folders and files, a checkpoint folder `latest` does
//! not name yet, more than `keep` checkpoints) is removed by [`tidy`] when the run resumes.

use std::collections::BTreeMap;
#[cfg(test)]
use std::collections::HashMap;
use std::fs::{self, File};
use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use candle_core::DType;
#[cfg(test)]
use candle_core::{Device, Tensor};
use candle_nn::VarMap;
use d3g_model::config::D3gConfig;
use d3g_model::d3g::D3g;
use d3g_model::weights::{self, LoadOptions};
use serde::{de::DeserializeOwned, Deserialize, Serialize};

/// Writes a file through `write(tmp_path)`, fsyncs it, then renames it onto `path`. On any
/// error the temporary file is removed and `path` keeps its old content.
pub fn write_atomic_with(
    path: &Path,
    write: impl FnOnce(&Path) -> anyhow::Result<()>,
) -> anyhow::Result<()> {
    let tmp = tmp_path(path);
    let result = write(&tmp)
        .with_context(|| format!("writing {}", tmp.display()))
        .and_then(|()| {
            File::open(&tmp)
                .and_then(|f| f.sync_all())
                .with_context(|| format!("syncing {}", tmp.display()))
        })
        .and_then(|()| {
            fs::rename(&tmp, path)
                .with_context(|| format!("renaming {} to {}", tmp.display(), path.display()))
        });
    if result.is_err() {
        // Whatever `write` left at the temporary path is incomplete: remove it.
        let _ = fs::remove_file(&tmp);
    }
    result?;
    sync_parent(path);
    Ok(())
}

/// Writes `bytes` to `path` atomically.
pub fn write_bytes_atomic(path: &Path, bytes: &[u8]) -> anyhow::Result<()> {
    write_atomic_with(path, |tmp| {
        let mut f = File::create(tmp)?;
        f.write_all(bytes)?;
        Ok(())
    })
}

/// Writes `value` as pretty JSON to `path` atomically.
pub fn write_json_atomic<T: Serialize>(path: &Path, value: &T) -> anyhow::Result<()> {
    let mut bytes = serde_json::to_vec_pretty(value)?;
    bytes.push(b'\n');
    write_bytes_atomic(path, &bytes)
}

/// Reads and parses a JSON file, naming the file in every error.
pub fn read_json<T: DeserializeOwned>(path: &Path) -> anyhow::Result<T> {
    let text = fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))
}

/// The temporary file that the atomic writes above go through: `path` + `.tmp`.
pub fn tmp_path(path: &Path) -> PathBuf {
    let mut name = path
        .file_name()
        .map(|n| n.to_os_string())
        .unwrap_or_default();
    name.push(".tmp");
    path.with_file_name(name)
}

fn sync_parent(path: &Path) {
    if let Some(parent) = path.parent() {
        // Directory fsync makes the rename durable; not every platform allows it.
        let _ = File::open(parent).and_then(|d| d.sync_all());
    }
}

/// Where `path` lands on the file system: its canonical form where it exists; otherwise its
/// nearest existing ancestor, canonicalised, with the remaining components appended. Two
/// spellings of one file (relative, absolute, through `..` or a symbolic link) resolve
/// alike, also for a file that is yet to be written.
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
pub fn check_outputs(outputs: &[NamedPath], inputs: &[NamedPath]) -> anyhow::Result<()> {
    let resolve = |files: &[NamedPath]| -> Vec<PathBuf> {
        files.iter().map(|f| resolved_path(&f.path)).collect()
    };
    let (out_resolved, in_resolved) = (resolve(outputs), resolve(inputs));
    for (k, out) in outputs.iter().enumerate() {
        let resolved = &out_resolved[k];
        if let Some(j) = (0..k).find(|&j| out_resolved[j] == *resolved) {
            bail!(
                "{} and {} are the same file, {}: give each output its own path",
                outputs[j],
                out,
                resolved.display()
            );
        }
        if let Some(j) = in_resolved.iter().position(|r| r == resolved) {
            bail!(
                "{out} would overwrite {}, both being {}: write the output elsewhere",
                inputs[j],
                resolved.display()
            );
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
            bail!(
                "{out} is written through the temporary file {}, which would overwrite {other}: \
                 write the output elsewhere",
                tmp.display()
            );
        }
    }
    Ok(())
}

/// What a model file needs to be rebuilt: the architecture, and where it came from.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ModelCard {
    /// The network's configuration (`D3g::new` input).
    pub model: D3gConfig,
    /// Training step the weights are from.
    pub step: u64,
    /// Free text: how the weights were made.
    pub note: String,
}

/// Precision of a saved model file.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Precision {
    /// Full precision (training checkpoints).
    F32,
    /// Half precision (small demo files); loading converts back to f32.
    F16,
}

/// The companion card path of a model file (`x.safetensors` → `x.json`).
pub fn card_path(model: &Path) -> PathBuf {
    model.with_extension("json")
}

/// Saves every tensor of `varmap` under its name (safetensors, atomically, through
/// `d3g_model::weights`) and the card beside it.
pub fn save_model(
    varmap: &VarMap,
    path: &Path,
    card: &ModelCard,
    precision: Precision,
) -> anyhow::Result<()> {
    match precision {
        Precision::F32 => weights::save(varmap, path)?,
        Precision::F16 => {
            let data = varmap.data().lock().expect("VarMap lock poisoned");
            let mut tensors = BTreeMap::new();
            for (name, var) in data.iter() {
                tensors.insert(name.clone(), var.as_tensor().detach().to_dtype(DType::F16)?);
            }
            drop(data);
            weights::save_tensors(&tensors, path)?;
        }
    }
    write_json_atomic(&card_path(path), card)
}

/// Loads a model file into the variables of `varmap` (f16 files are converted). Every
/// variable must be present with its shape and the file must hold nothing else; the error
/// names the file and the offending keys.
pub fn load_model_into(varmap: &VarMap, path: &Path) -> anyhow::Result<()> {
    // The model crate's errors already name the file and the keys.
    weights::load_into(varmap, path, &LoadOptions::strict()).map_err(|e| anyhow::anyhow!("{e}"))?;
    Ok(())
}

/// Builds the model of `files.card` and loads its weights (eval-ready).
pub fn load_model(files: &ModelFiles) -> anyhow::Result<(D3g, VarMap)> {
    let varmap = VarMap::new();
    let vb = crate::train::init::seeded_var_builder(&varmap, 0, &candle_core::Device::Cpu);
    let model = D3g::new(&files.card.model, vb).map_err(|e| {
        anyhow::anyhow!(
            "{}: cannot build the model: {e}",
            card_path(&files.weights).display()
        )
    })?;
    load_model_into(&varmap, &files.weights)?;
    Ok((model, varmap))
}

/// A model file and its card, as `d3g predict --checkpoint` accepts them.
#[derive(Debug, Clone)]
pub struct ModelFiles {
    /// The safetensors weights.
    pub weights: PathBuf,
    /// The parsed card.
    pub card: ModelCard,
}

/// Resolves `--checkpoint`: a model `.safetensors` (with its `.json` card), a card `.json`,
/// a checkpoint folder (`model.safetensors`), or a run folder (`best`, else `latest`).
pub fn resolve_model(path: &Path) -> anyhow::Result<ModelFiles> {
    if !path.exists() {
        bail!("{}: checkpoint not found", path.display());
    }
    let weights = if path.is_dir() {
        let in_ckpt = path.join("model.safetensors");
        let best = path.join("best.safetensors");
        if in_ckpt.is_file() {
            in_ckpt
        } else if best.is_file() {
            best
        } else if let Some(latest) = latest_checkpoint(&path.join("checkpoints"))? {
            latest.join("model.safetensors")
        } else {
            bail!(
                "{}: no model.safetensors, best.safetensors or checkpoints/latest inside",
                path.display()
            );
        }
    } else if path.extension().is_some_and(|e| e == "json") {
        path.with_extension("safetensors")
    } else {
        path.to_path_buf()
    };
    let card_file = card_path(&weights);
    if !card_file.is_file() {
        bail!(
            "{}: model card {} is missing (it holds the model configuration)",
            weights.display(),
            card_file.display()
        );
    }
    let card: ModelCard = read_json(&card_file)?;
    card.model.validate().map_err(|e| {
        anyhow::anyhow!("{}: invalid model configuration: {e}", card_file.display())
    })?;
    Ok(ModelFiles { weights, card })
}

/// The newest complete checkpoint folder under `dir`, if any: the one `latest` names, or,
/// without `latest` (a run killed between renaming its first checkpoint into place and
/// writing `latest`, or a pointer deleted by hand), the highest-numbered `step-*` folder
/// with a `state.json`. A `step-*` folder exists only after its temporary folder was
/// completely written and renamed, so either is a whole checkpoint.
pub fn latest_checkpoint(dir: &Path) -> anyhow::Result<Option<PathBuf>> {
    let pointer = dir.join("latest");
    if !pointer.is_file() {
        if !dir.is_dir() {
            return Ok(None);
        }
        let mut newest: Option<(u64, PathBuf)> = None;
        for entry in fs::read_dir(dir).with_context(|| format!("reading {}", dir.display()))? {
            let entry = entry.with_context(|| format!("reading {}", dir.display()))?;
            let name = entry.file_name().to_string_lossy().into_owned();
            if let Some(step) = step_of(&name) {
                let path = entry.path();
                if path.join("state.json").is_file()
                    && newest.as_ref().is_none_or(|(s, _)| step > *s)
                {
                    newest = Some((step, path));
                }
            }
        }
        return Ok(newest.map(|(_, path)| path));
    }
    let name =
        fs::read_to_string(&pointer).with_context(|| format!("reading {}", pointer.display()))?;
    let folder = dir.join(name.trim());
    if !folder.join("state.json").is_file() {
        bail!(
            "{}: points at {}, which has no state.json",
            pointer.display(),
            folder.display()
        );
    }
    Ok(Some(folder))
}

/// Name of the checkpoint folder of `step`.
pub fn checkpoint_name(step: u64) -> String {
    format!("step-{step:08}")
}

/// Writes a training checkpoint folder atomically: `fill(tmp_dir)` writes the files, then
/// the folder is renamed into `dir/step-N`, `latest` is updated, and all but the newest
/// `keep` checkpoints are removed.
pub fn commit_checkpoint(
    dir: &Path,
    step: u64,
    keep: usize,
    fill: impl FnOnce(&Path) -> anyhow::Result<()>,
) -> anyhow::Result<PathBuf> {
    fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let name = checkpoint_name(step);
    let tmp = dir.join(format!(".tmp-{name}"));
    if tmp.exists() {
        fs::remove_dir_all(&tmp).with_context(|| format!("removing stale {}", tmp.display()))?;
    }
    fs::create_dir_all(&tmp).with_context(|| format!("creating {}", tmp.display()))?;
    let target = dir.join(&name);
    let placed = fill(&tmp)
        .and_then(|()| {
            sync_parent(&tmp.join("x"));
            if target.exists() {
                fs::remove_dir_all(&target)
                    .with_context(|| format!("replacing {}", target.display()))?;
            }
            fs::rename(&tmp, &target)
                .with_context(|| format!("renaming {} into place", tmp.display()))
        })
        .inspect_err(|_| {
            // A half-written checkpoint folder is of no use to a resume: remove it.
            let _ = fs::remove_dir_all(&tmp);
        });
    placed?;
    sync_parent(&target);
    write_bytes_atomic(&dir.join("latest"), name.as_bytes())?;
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
pub fn tidy(dir: &Path, keep: usize) -> anyhow::Result<()> {
    if !dir.is_dir() {
        return Ok(());
    }
    let latest = latest_checkpoint(dir)?.and_then(|folder| {
        folder
            .file_name()
            .and_then(|n| step_of(&n.to_string_lossy()))
    });
    let remove = |path: &Path| -> anyhow::Result<()> {
        if path.is_dir() {
            fs::remove_dir_all(path)
        } else {
            fs::remove_file(path)
        }
        .with_context(|| format!("removing {}", path.display()))
    };
    let mut kept = Vec::new();
    for entry in fs::read_dir(dir).with_context(|| format!("reading {}", dir.display()))? {
        let entry = entry.with_context(|| format!("reading {}", dir.display()))?;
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

/// The step of a checkpoint folder's name (`step-00000500` → 500).
fn step_of(name: &str) -> Option<u64> {
    name.strip_prefix("step-")?.parse().ok()
}

fn prune(dir: &Path, keep: usize) -> anyhow::Result<()> {
    let mut names: Vec<String> = fs::read_dir(dir)?
        .filter_map(|e| e.ok())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with("step-"))
        .collect();
    names.sort();
    let excess = names.len().saturating_sub(keep);
    for name in &names[..excess] {
        fs::remove_dir_all(dir.join(name)).with_context(|| format!("pruning {name}"))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn atomic_write_replaces_and_leaves_no_tmp() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.json");
        write_json_atomic(&p, &vec![1, 2]).unwrap();
        write_json_atomic(&p, &vec![3]).unwrap();
        assert_eq!(read_json::<Vec<i32>>(&p).unwrap(), vec![3]);
        assert!(!dir.path().join("a.json.tmp").exists());
    }

    #[test]
    fn failed_write_keeps_the_old_file() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.txt");
        write_bytes_atomic(&p, b"good").unwrap();
        let err = write_atomic_with(&p, |_| bail!("disk full"));
        assert!(err.is_err());
        assert_eq!(fs::read(&p).unwrap(), b"good");
    }

    #[test]
    fn failed_rename_sync_or_write_removes_the_tmp() {
        let dir = tempfile::tempdir().unwrap();
        // A non-empty folder cannot be replaced by a file: the rename fails.
        let p = dir.path().join("report.json");
        fs::create_dir(&p).unwrap();
        fs::write(p.join("inside"), b"x").unwrap();
        let err = format!("{:#}", write_json_atomic(&p, &vec![1]).unwrap_err());
        assert!(
            err.contains("renaming") && err.contains("report.json"),
            "{err}"
        );
        assert!(!dir.path().join("report.json.tmp").exists());
        assert_eq!(fs::read(p.join("inside")).unwrap(), b"x");

        // A writer that fails after creating the temporary file.
        let q = dir.path().join("a.bin");
        let err = write_atomic_with(&q, |tmp| {
            fs::write(tmp, b"half")?;
            bail!("disk full")
        });
        assert!(err.is_err());
        assert!(!dir.path().join("a.bin.tmp").exists() && !q.exists());

        // A writer that reports success without writing: syncing fails.
        let err = format!("{:#}", write_atomic_with(&q, |_| Ok(())).unwrap_err());
        assert!(
            err.contains("syncing") && err.contains("a.bin.tmp"),
            "{err}"
        );
        assert!(!dir.path().join("a.bin.tmp").exists() && !q.exists());
    }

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
            fs::write(tmp.join("model.safetensors"), b"partial")?;
            bail!("killed")
        });
        assert!(crashed.is_err());
        assert_eq!(
            latest_checkpoint(&ck).unwrap().unwrap(),
            ck.join("step-00000030")
        );
        assert!(!ck.join(".tmp-step-00000040").exists());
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

    #[test]
    fn model_weights_round_trip_in_f16_and_report_mismatches() {
        let dir = tempfile::tempdir().unwrap();
        let vm = VarMap::new();
        vm.get(
            (2, 2),
            "a.weight",
            candle_nn::Init::Const(0.5),
            DType::F32,
            &Device::Cpu,
        )
        .unwrap();
        let path = dir.path().join("m.safetensors");
        let tensors = HashMap::from([(
            "a.weight".to_string(),
            Tensor::new(&[[1f32, 2.0], [3.0, 0.25]], &Device::Cpu)
                .unwrap()
                .to_dtype(DType::F16)
                .unwrap(),
        )]);
        candle_core::safetensors::save(&tensors, &path).unwrap();
        load_model_into(&vm, &path).unwrap();
        let got = vm.data().lock().unwrap()["a.weight"]
            .as_tensor()
            .to_vec2::<f32>()
            .unwrap();
        assert_eq!(got, vec![vec![1.0, 2.0], vec![3.0, 0.25]]);

        let other = VarMap::new();
        other
            .get(
                (2, 2),
                "b.weight",
                candle_nn::Init::Const(0.0),
                DType::F32,
                &Device::Cpu,
            )
            .unwrap();
        let err = load_model_into(&other, &path).unwrap_err().to_string();
        assert!(
            err.contains("m.safetensors") && err.contains("b.weight") && err.contains("a.weight"),
            "{err}"
        );

        fs::write(&path, b"\x08\0\0\0\0\0\0\0{\"a\":").unwrap();
        let err = load_model_into(&vm, &path).unwrap_err();
        assert!(format!("{err:#}").contains("m.safetensors"), "{err:#}");
    }

    #[test]
    fn resolve_reports_missing_files_by_name() {
        let dir = tempfile::tempdir().unwrap();
        let err = resolve_model(&dir.path().join("nope.safetensors"))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("nope.safetensors") && err.contains("not found"),
            "{err}"
        );
        let w = dir.path().join("w.safetensors");
        fs::write(&w, b"x").unwrap();
        let err = resolve_model(&w).unwrap_err().to_string();
        assert!(err.contains("w.json"), "{err}");
    }
}
