//! A trained model on disk: its weights (safetensors, the reference code's parameter names)
//! and its JSON card beside them (the architecture and where the weights came from), and
//! finding the model of a checkpoint or run folder.
//!
//! Layout of a run folder, as `d3g train` writes it:
//! ```text
//! model.safetensors + model.json   (final weights)
//! best.safetensors + best.json     (best validation score so far)
//! checkpoints/step-00000500/{model.safetensors, model.json, optim.safetensors, state.json}
//! checkpoints/latest               (text: the name of the newest complete checkpoint)
//! ```
//! A `step-*` folder exists only once it was completely written (the training crate writes
//! it under a temporary name and renames it into place), so any of them is whole.

use std::collections::BTreeMap;
use std::fs;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device};
use candle_nn::{VarBuilder, VarMap};
use serde::{de::DeserializeOwned, Deserialize, Serialize};

use crate::config::D3gConfig;
use crate::d3g::D3g;
use crate::weights::{self, LoadOptions};
use crate::{ModelError, Result};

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
/// [`weights`]) and the card beside it.
pub fn save_model(
    varmap: &VarMap,
    path: &Path,
    card: &ModelCard,
    precision: Precision,
) -> Result<()> {
    match precision {
        Precision::F32 => weights::save(varmap, path)?,
        Precision::F16 => {
            let tensors = {
                let data = varmap.data().lock().expect("VarMap lock poisoned");
                data.iter()
                    .map(|(name, var)| {
                        Ok((name.clone(), var.as_tensor().detach().to_dtype(DType::F16)?))
                    })
                    .collect::<Result<BTreeMap<_, _>>>()?
            };
            weights::save_tensors(&tensors, path)?;
        }
    }
    write_json_atomic(&card_path(path), card)
}

/// Loads a model file into the variables of `varmap` (f16 files are converted). Every
/// variable must be present with its shape and the file must hold nothing else; the error
/// names the file and the offending keys.
pub fn load_model_into(varmap: &VarMap, path: &Path) -> Result<()> {
    weights::load_into(varmap, path, &LoadOptions::strict())?;
    Ok(())
}

/// A model file and its card, as `d3g predict --checkpoint` accepts them.
#[derive(Debug, Clone)]
pub struct ModelFiles {
    /// The safetensors weights.
    pub weights: PathBuf,
    /// The parsed card.
    pub card: ModelCard,
}

/// Builds the model of `files.card` and loads its weights (eval-ready, on the CPU).
pub fn load_model(files: &ModelFiles) -> Result<(D3g, VarMap)> {
    load_model_on(files, &Device::Cpu)
}

/// [`load_model`] onto `device`. Before the model is built, the weights file's header
/// must be sound and hold at least as many values as the card's model has parameters
/// (else the file cannot be this model's, and nothing is allocated for it).
pub fn load_model_on(files: &ModelFiles, device: &Device) -> Result<(D3g, VarMap)> {
    let header = weights::read_header(&files.weights)?;
    let needed = files.card.model.parameter_count();
    if header.values < needed {
        return Err(ModelError::checkpoint(
            &files.weights,
            format!(
                "holds {} values in {} tensors, but its card {} describes a model of {needed} \
                 parameters: the two files are not of one model",
                header.values,
                header.tensors,
                card_path(&files.weights).display()
            ),
        ));
    }
    let varmap = VarMap::new();
    // Every variable is overwritten by the strict load below, so their initial values
    // do not matter.
    let vb = VarBuilder::from_varmap(&varmap, DType::F32, device);
    let model = D3g::new(&files.card.model, vb).map_err(|source| ModelError::Card {
        path: card_path(&files.weights),
        what: "cannot build the model",
        source: Box::new(source),
    })?;
    load_model_into(&varmap, &files.weights)?;
    Ok((model, varmap))
}

/// Resolves `--checkpoint`: a model `.safetensors` (with its `.json` card), a card `.json`,
/// a checkpoint folder (`model.safetensors`), or a run folder (`best`, else the latest
/// checkpoint).
pub fn resolve_model(path: &Path) -> Result<ModelFiles> {
    let weights = resolve_weights(path)?;
    let card_file = card_path(&weights);
    if !card_file.is_file() {
        return Err(ModelError::checkpoint(
            &weights,
            format!(
                "model card {} is missing (it holds the model configuration)",
                card_file.display()
            ),
        ));
    }
    let card: ModelCard = read_json(&card_file)?;
    card.model.validate().map_err(|source| ModelError::Card {
        path: card_file.clone(),
        what: "invalid model configuration",
        source: Box::new(source),
    })?;
    Ok(ModelFiles { weights, card })
}

/// The weights file that `--checkpoint` names, as [`resolve_model`] finds it, whatever
/// model its card describes (D3G's or another family's).
pub fn resolve_weights(path: &Path) -> Result<PathBuf> {
    if !path.exists() {
        return Err(ModelError::checkpoint(path, "checkpoint not found"));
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
            return Err(ModelError::checkpoint(
                path,
                "no model.safetensors, best.safetensors or checkpoints/latest inside",
            ));
        }
    } else if path.extension().is_some_and(|e| e == "json") {
        path.with_extension("safetensors")
    } else {
        path.to_path_buf()
    };
    Ok(weights)
}

/// Name of the checkpoint folder of `step`.
pub fn checkpoint_name(step: u64) -> String {
    format!("step-{step:08}")
}

/// The step of a checkpoint folder's name (`step-00000500` → 500).
pub fn step_of(name: &str) -> Option<u64> {
    name.strip_prefix("step-")?.parse().ok()
}

/// The newest complete checkpoint folder under `dir`, if any: the one `latest` names, or,
/// without `latest` (a run killed between renaming its first checkpoint into place and
/// writing `latest`, or a pointer deleted by hand), the highest-numbered `step-*` folder
/// with a `state.json`.
pub fn latest_checkpoint(dir: &Path) -> Result<Option<PathBuf>> {
    let pointer = dir.join("latest");
    if !pointer.is_file() {
        if !dir.is_dir() {
            return Ok(None);
        }
        let mut newest: Option<(u64, PathBuf)> = None;
        let entries = fs::read_dir(dir).map_err(|e| ModelError::io(dir, e))?;
        for entry in entries {
            let entry = entry.map_err(|e| ModelError::io(dir, e))?;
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
    let name = fs::read_to_string(&pointer).map_err(|e| ModelError::io(&pointer, e))?;
    let folder = dir.join(name.trim());
    if !folder.join("state.json").is_file() {
        return Err(ModelError::checkpoint(
            &pointer,
            format!("points at {}, which has no state.json", folder.display()),
        ));
    }
    Ok(Some(folder))
}

/// Writes `value` as pretty JSON (with a final newline) to `path` atomically
/// (`d3g_fsio::write_atomic`).
fn write_json_atomic<T: Serialize>(path: &Path, value: &T) -> Result<()> {
    let mut bytes = serde_json::to_vec_pretty(value).map_err(|source| ModelError::Json {
        path: path.to_path_buf(),
        source,
    })?;
    bytes.push(b'\n');
    Ok(d3g_fsio::write_atomic(path, &bytes)?)
}

/// Reads and parses a JSON file, naming the file in every error.
fn read_json<T: DeserializeOwned>(path: &Path) -> Result<T> {
    let text = fs::read_to_string(path).map_err(|e| ModelError::io(path, e))?;
    serde_json::from_str(&text).map_err(|source| ModelError::Json {
        path: path.to_path_buf(),
        source,
    })
}

#[cfg(test)]
mod tests {
    use std::collections::HashMap;

    use candle_core::Tensor;

    use super::*;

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
        assert!(err.to_string().contains("m.safetensors"), "{err}");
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

    #[test]
    fn latest_checkpoint_follows_the_pointer_or_the_newest_complete_folder() {
        let dir = tempfile::tempdir().unwrap();
        let ck = dir.path().join("checkpoints");
        assert!(latest_checkpoint(&ck).unwrap().is_none());
        for step in [10, 30] {
            let folder = ck.join(checkpoint_name(step));
            fs::create_dir_all(&folder).unwrap();
            fs::write(folder.join("state.json"), b"{}").unwrap();
        }
        // A folder without state.json is not a checkpoint.
        fs::create_dir_all(ck.join(checkpoint_name(99))).unwrap();
        assert_eq!(
            latest_checkpoint(&ck).unwrap().unwrap(),
            ck.join("step-00000030")
        );
        fs::write(ck.join("latest"), b"step-00000010").unwrap();
        assert_eq!(
            latest_checkpoint(&ck).unwrap().unwrap(),
            ck.join("step-00000010")
        );
        fs::write(ck.join("latest"), b"step-00000099").unwrap();
        let err = latest_checkpoint(&ck).unwrap_err().to_string();
        assert!(
            err.contains("latest") && err.contains("state.json"),
            "{err}"
        );
        assert_eq!(step_of("step-00000500"), Some(500));
        assert_eq!(step_of("latest"), None);
    }
}
