//! The default training data: the synthetic D3GD testbed, generated once into a cache
//! folder (`$D3G_CACHE`, else `~/.cache/d3g`) under `synth-v1/<parameters>/`, with its
//! manifest. Generation goes to a fresh temporary folder of its own (random name, created
//! new) that is renamed into place when complete, so an interrupted generation is redone
//! rather than half-used, and generations of one testbed at the same time do not mix
//! ([`ensure`]).

use std::path::{Path, PathBuf};

use d3g_data::build::{build_manifest, BuildConfig};
use d3g_data::manifest::Manifest;
use d3g_data::synth::{self, SynthConfig};

use d3g_data::Progress;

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
///
/// The testbed is generated, with its manifest, into a fresh folder
/// `synth-v1/.<parameters>.<random>.tmp` ([`d3g_fsio::TempDir`]: created new, so a
/// folder or link placed at any name is never written into) and renamed into place whole.
/// The folders of generations that were killed (their lock free) are removed first.
/// Generations of one testbed at the same time (two runs starting together) do not
/// disturb each other: the first rename wins, and the others remove their copy and use the
/// winner's, the same scenes. A failed generation removes its folder.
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
    let parent = dir.parent().unwrap_or(root);
    std::fs::create_dir_all(parent).map_err(|e| TrainError::io("creating", parent, e))?;
    let name = dir
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    for stale in d3g_fsio::remove_stale_temp_dirs(parent, &name)? {
        tracing::info!("removed {}, left by a killed generation", stale.display());
    }
    let tmp = d3g_fsio::TempDir::create(parent, &name)?;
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
    // On any error below, dropping `tmp` removes the copy.
    generate(tmp.path(), p)?;
    match std::fs::rename(tmp.path(), &dir) {
        Ok(()) => {
            tmp.keep();
            d3g_fsio::sync_parent(&dir)
        }
        Err(e) => {
            // Ours or not, this copy is not used now: remove it.
            let tmp_path = tmp.path().to_path_buf();
            drop(tmp);
            if !manifest_path.is_file() {
                // No complete testbed won the race: something else is at `dir`.
                return Err(TrainError::io(
                    format!(
                        "renaming the generated testbed {} to (remove what is there to \
                         generate it anew)",
                        tmp_path.display()
                    ),
                    &dir,
                    e,
                ));
            }
            tracing::info!(
                "{} was generated meanwhile by another process: using it",
                dir.display()
            );
        }
    }
    let manifest = Manifest::load(&manifest_path)?;
    Ok((manifest_path, manifest))
}

/// Generates the testbed of `p` into the fresh folder `tmp`, with its manifest
/// `tmp/manifest.json`, whose root is the manifest's own folder: the testbed may be
/// renamed as a whole.
fn generate(tmp: &Path, p: &SynthParams) -> Result<()> {
    synth::generate(
        tmp,
        &SynthConfig {
            scenes: p.scenes,
            views: p.views,
            size: p.size,
            seed: p.seed,
        },
    )?;
    let built = build_manifest(
        tmp,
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
    let manifest = Manifest {
        root: PathBuf::from("."),
        ..built.manifest
    };
    let path = tmp.join("manifest.json");
    let bytes = serde_json::to_vec(&manifest)
        .map_err(|e| TrainError::run(&path, format!("serialising the synthetic manifest: {e}")))?;
    d3g_fsio::write_new(&path, &bytes)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use d3g_data::Silent;

    fn params() -> SynthParams {
        SynthParams {
            scenes: 3,
            views: 1,
            size: 32,
            seed: 7,
        }
    }

    /// `m` without the file fingerprints (file sizes and times, which differ between two
    /// generations of the same scenes).
    fn scenes(m: &Manifest) -> Manifest {
        let mut m = m.clone();
        for record in &mut m.records {
            record.fingerprint = 0;
        }
        m
    }

    /// The names in `dir`, sorted.
    use d3g_testkit::file_names as names;

    /// What was at the fixed work folder name `<dir>.tmp` that generation used: a dangling
    /// link is not followed (nothing is created where it points), another process's folder
    /// there is left alone, and the testbed is generated all the same and then reused.
    #[cfg(unix)]
    #[test]
    fn things_at_the_old_work_folder_name_are_left_alone() {
        let root = tempfile::tempdir().unwrap();
        let p = params();
        let dir = synth_dir(root.path(), &p);
        let parent = dir.parent().unwrap();
        std::fs::create_dir_all(parent).unwrap();
        let target = root.path().join("elsewhere");
        let link = dir.with_extension("tmp");
        std::os::unix::fs::symlink(&target, &link).unwrap();
        let (path, manifest) = ensure(root.path(), &p, &Silent).unwrap();
        assert_eq!(path, dir.join("manifest.json"));
        assert_eq!(manifest.records.len(), 3);
        assert!(!target.exists(), "written through the link");
        assert!(std::fs::symlink_metadata(&link)
            .unwrap()
            .file_type()
            .is_symlink());

        // A folder at the old name, such as another generation's work, is not removed.
        std::fs::remove_file(&link).unwrap();
        std::fs::create_dir(&link).unwrap();
        std::fs::write(link.join("theirs"), b"half a testbed").unwrap();
        std::fs::remove_dir_all(&dir).unwrap();
        let (_, again) = ensure(root.path(), &p, &Silent).unwrap();
        assert_eq!(scenes(&again), scenes(&manifest));
        assert_eq!(
            std::fs::read(link.join("theirs")).unwrap(),
            b"half a testbed"
        );
        let name = dir.file_name().unwrap().to_string_lossy().into_owned();
        assert_eq!(names(parent), [name.clone(), format!("{name}.tmp")]);

        // A complete testbed is reused as it is.
        let before = std::fs::read(dir.join("manifest.json")).unwrap();
        let (_, reused) = ensure(root.path(), &p, &Silent).unwrap();
        assert_eq!(reused, again);
        assert_eq!(std::fs::read(dir.join("manifest.json")).unwrap(), before);
    }

    /// Two generations of one testbed at once both succeed with the same manifest, and
    /// leave one complete testbed and no work folder.
    #[test]
    fn concurrent_generations_of_one_testbed_agree() {
        let root = tempfile::tempdir().unwrap();
        let p = params();
        let barrier = std::sync::Barrier::new(2);
        let results: Vec<Result<(PathBuf, Manifest)>> = std::thread::scope(|scope| {
            let handles: Vec<_> = (0..2)
                .map(|_| {
                    scope.spawn(|| {
                        barrier.wait();
                        ensure(root.path(), &p, &Silent)
                    })
                })
                .collect();
            handles.into_iter().map(|h| h.join().unwrap()).collect()
        });
        let results: Vec<(PathBuf, Manifest)> = results
            .into_iter()
            .map(|r| r.unwrap_or_else(|e| panic!("{e}")))
            .collect();
        assert_eq!(results[0], results[1]);
        let dir = synth_dir(root.path(), &p);
        let loaded = Manifest::load(&dir.join("manifest.json")).unwrap();
        assert_eq!(loaded, results[0].1);
        for record in &loaded.records {
            assert!(loaded.root.join(&record.rgb_path).is_file());
        }
        let name = dir.file_name().unwrap().to_string_lossy().into_owned();
        assert_eq!(names(dir.parent().unwrap()), [name]);
    }
}
