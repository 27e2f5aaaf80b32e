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

/// Recursively copies a folder.
pub fn copy_tree(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for entry in std::fs::read_dir(from).unwrap() {
        let entry = entry.unwrap();
        let target = to.join(entry.file_name());
        if entry.file_type().unwrap().is_dir() {
            copy_tree(&entry.path(), &target);
        } else {
            std::fs::copy(entry.path(), &target).unwrap();
        }
    }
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
