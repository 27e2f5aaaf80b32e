//! Synthetic training data for the tests: a tree from the project's generator and its
//! manifest.

use std::path::Path;

use d3g_data::{build_manifest, synth, BuildConfig, Manifest, SynthConfig};

/// Generates `scenes` × `views` synthetic views of side `size` into `dir` and builds their
/// manifest (the builder's own splits).
pub fn generate(dir: &Path, scenes: u32, views: u32, size: u32, seed: u64) -> Manifest {
    synth::generate(
        dir,
        &SynthConfig {
            scenes,
            views,
            size,
            seed,
        },
    )
    .unwrap();
    build_manifest(
        dir,
        &BuildConfig {
            seed: 0,
            verify_images: false,
            previous: None,
        },
        &|_, _| {},
    )
    .unwrap()
    .manifest
}
