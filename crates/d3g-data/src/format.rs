//! The dataset layouts a manifest is built from, and the one entry point that builds any of
//! them: MetaGraspNetV2 ([`crate::build`]) or VMRD ([`crate::vmrd`]).

use std::path::Path;

use crate::build::{build_manifest, BuildConfig, BuildOutput};
use crate::error::Result;

/// The layout of a dataset root.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Format {
    /// MetaGraspNetV2: `dataset_sim/` and `dataset_real/` ([`crate::build::build_manifest`]).
    MetaGraspNet,
    /// VMRD: `JPEGImages/`, `Annotations/`, `ImageSets/Main/` ([`crate::vmrd`]).
    Vmrd,
}

/// Builds the manifest of `root` read as `format` ([`crate::build::build_manifest`] or
/// [`crate::vmrd::build_manifest`]).
pub fn build_format(
    format: Format,
    root: &Path,
    cfg: &BuildConfig,
    progress: &(dyn Fn(u64, u64) + Sync),
) -> Result<BuildOutput> {
    match format {
        Format::MetaGraspNet => build_manifest(root, cfg, progress),
        Format::Vmrd => crate::vmrd::build_manifest(root, cfg, progress),
    }
}
