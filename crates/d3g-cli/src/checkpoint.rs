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
//! kill at any moment leaves the previous checkpoint intact and `latest` readable.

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

/// Writes a file through `write(tmp_path)`, fsyncs it, then renames it onto `path`.
pub fn write_atomic_with(
    path: &Path,
    write: impl FnOnce(&Path) -> anyhow::Result<()>,
) -> anyhow::Result<()> {
    let tmp = tmp_path(path);
    write(&tmp).with_context(|| format!("writing {}", tmp.display()))?;
    File::open(&tmp)
        .and_then(|f| f.sync_all())
        .with_context(|| format!("syncing {}", tmp.display()))?;
    fs::rename(&tmp, path)
        .with_context(|| format!("renaming {} to {}", tmp.display(), path.display()))?;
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

fn tmp_path(path: &Path) -> PathBuf {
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

/// The newest complete checkpoint folder under `dir` (from `latest`), if any.
pub fn latest_checkpoint(dir: &Path) -> anyhow::Result<Option<PathBuf>> {
    let pointer = dir.join("latest");
    if !pointer.is_file() {
        return Ok(None);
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
    fs::create_dir_all(&tmp)?;
    fill(&tmp)?;
    sync_parent(&tmp.join("x"));
    let target = dir.join(&name);
    if target.exists() {
        fs::remove_dir_all(&target).with_context(|| format!("replacing {}", target.display()))?;
    }
    fs::rename(&tmp, &target).with_context(|| format!("renaming {} into place", tmp.display()))?;
    sync_parent(&target);
    write_bytes_atomic(&dir.join("latest"), name.as_bytes())?;
    prune(dir, keep.max(1))?;
    Ok(target)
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
        // A crash while filling leaves the previous checkpoint as latest.
        let crashed = commit_checkpoint(&ck, 40, 2, |_| bail!("killed"));
        assert!(crashed.is_err());
        assert_eq!(
            latest_checkpoint(&ck).unwrap().unwrap(),
            ck.join("step-00000030")
        );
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
