//! Helpers shared by the integration tests.
#![allow(dead_code)]

use std::path::{Path, PathBuf};

use d3g_data::build::{build_manifest, BuildConfig, BuildOutput};

/// `fixtures/<rel>` at the workspace root.
pub fn fixture(rel: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../fixtures")
        .join(rel)
}

/// Builds with default settings and no progress output.
pub fn build(root: &Path) -> BuildOutput {
    build_manifest(
        root,
        &BuildConfig {
            seed: 0,
            verify_images: true,
            previous: None,
        },
        &|_, _| {},
    )
    .unwrap()
}
