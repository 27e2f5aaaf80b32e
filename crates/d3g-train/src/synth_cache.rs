//! The default training data: the synthetic D3GD testbed, generated once into a cache
//! folder (`$D3G_CACHE`, else `~/.cache/d3g`) under `synth-v1/<parameters>/`, with its
//! manifest. Generation goes to a temporary folder that is renamed when complete, so an
//! interrupted generation is redone rather than half-used.

use std::path::{Path, PathBuf};

use d3g_data::build::{build_manifest, BuildConfig};
use d3g_data::manifest::Manifest;
use d3g_data::synth::{self, SynthConfig};

use d3g_infer::Progress;

use crate::config::SynthParams;
use crate::error::{Result, TrainError};

/// The cache root: `$D3G_CACHE`, else `$HOME/.cache/d3g`, else `./.d3g-cache`.
pub fn cache_root() -> PathBuf {
    if let Some(dir) = std::env::var_os("D3G_CACHE") {
        return PathBuf::from(dir);
    }
    match std::env::var_os("HOME") {
        Some(home) => PathBuf::from(home).join(".cache").join("d3g"),
        None => PathBuf::from(".d3g-cache"),
    }
}

/// Folder of the synthetic testbed with these parameters.
pub fn synth_dir(root: &Path, p: &SynthParams) -> PathBuf {
    root.join("synth-v1").join(format!(
        "scenes{}-views{}-size{}-seed{}",
        p.scenes, p.views, p.size, p.seed
    ))
}

/// The manifest of the synthetic testbed, generating and building it when absent (and
/// telling `progress` so, as it takes minutes).
pub fn ensure(
    root: &Path,
    p: &SynthParams,
    progress: &dyn Progress,
) -> Result<(PathBuf, Manifest)> {
    let dir = synth_dir(root, p);
    let manifest_path = dir.join("manifest.json");
    if manifest_path.is_file() {
        let manifest = Manifest::load(&manifest_path)?;
        return Ok((manifest_path, manifest));
    }
    let tmp = dir.with_extension("tmp");
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).map_err(|e| TrainError::io("removing stale", &tmp, e))?;
    }
    std::fs::create_dir_all(&tmp).map_err(|e| TrainError::io("creating", &tmp, e))?;
    tracing::info!(
        "generating {} synthetic scenes × {} views into {}",
        p.scenes,
        p.views,
        dir.display()
    );
    progress.note(&format!(
        "generating synthetic data ({} scenes × {} views) into {}",
        p.scenes,
        p.views,
        dir.display()
    ));
    synth::generate(
        &tmp,
        &SynthConfig {
            scenes: p.scenes,
            views: p.views,
            size: p.size,
            seed: p.seed,
        },
    )?;
    let built = build_manifest(
        &tmp,
        &BuildConfig {
            seed: p.seed,
            verify_images: false,
            previous: None,
        },
        &|_, _| {},
    )?;
    if !built.skipped.is_empty() {
        tracing::warn!(
            "{} synthetic samples skipped by the builder",
            built.skipped.len()
        );
    }
    std::fs::rename(&tmp, &dir)
        .map_err(|e| TrainError::io(format!("renaming {} to", tmp.display()), &dir, e))?;
    let mut manifest = built.manifest;
    manifest.root = dir.clone();
    manifest.save(&manifest_path)?;
    Ok((manifest_path, manifest))
}
