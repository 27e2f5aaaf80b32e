//! The D3GD manifest: one record per labelled viewpoint (paths, boxes, labels, graph,
//! statistics, level, split), saved as JSON atomically. VMRD images ([`Domain::Vmrd`]) are
//! records of the same shape: the fields MetaGraspNetV2 alone has are empty or zero there
//! (docs/dataset.md, "VMRD"), and the fields VMRD added have serde defaults, so manifests
//! written before them still load.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::error::{DataError, Result};
use crate::fsio::write_atomic;
use crate::graph::{self, Graph, GraphStats};
use crate::level::Level;
use crate::split::Split;

/// Format version written into every manifest.
pub const MANIFEST_VERSION: u32 = 1;

/// Which dataset tree a record comes from.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[serde(rename_all = "lowercase")]
pub enum Domain {
    /// `dataset_sim/` (MGN-Sim or our synthetic scenes).
    Sim,
    /// `dataset_real/` (MGN-Real).
    Real,
    /// A VMRD image (`JPEGImages/` + `Annotations/`, RGB only).
    Vmrd,
}

impl Domain {
    /// `"sim" | "real" | "vmrd"`, also the name prefix of record ids.
    pub fn as_str(self) -> &'static str {
        match self {
            Domain::Sim => "sim",
            Domain::Real => "real",
            Domain::Vmrd => "vmrd",
        }
    }

    /// The folder under the dataset root (VMRD: the root itself, `""`).
    pub fn folder(self) -> &'static str {
        match self {
            Domain::Sim => "dataset_sim",
            Domain::Real => "dataset_real",
            Domain::Vmrd => "",
        }
    }

    /// Whether the records of this domain have a depth map (VMRD is RGB only).
    pub fn has_depth(self) -> bool {
        self != Domain::Vmrd
    }
}

/// One labelled viewpoint (MetaGraspNetV2) or image (VMRD).
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct ManifestRecord {
    /// `"<domain>/scene<N>/<v>"`, e.g. `"sim/scene1557/0"`; VMRD `"vmrd/<image id>"`, e.g.
    /// `"vmrd/00035"`.
    pub id: String,
    /// Sim, real or VMRD.
    pub domain: Domain,
    /// Scene number (VMRD: the image id as a number).
    pub scene: u32,
    /// Viewpoint number (VMRD: 0).
    pub view: u32,
    /// RGB image, relative to the dataset root.
    pub rgb_path: PathBuf,
    /// Dense labels (`<v>.npz`), relative to the dataset root; empty for VMRD (no depth, no
    /// masks).
    pub npz_path: PathBuf,
    /// Order file (CSV, or JSON when the CSV is missing), relative to the dataset root; for
    /// VMRD the annotation (`Annotations/<id>.xml`) the graph comes from.
    pub order_path: PathBuf,
    /// Image width in pixels (full frame, before any crop).
    pub width: u32,
    /// Image height in pixels.
    pub height: u32,
    /// `[x0, y0, w, h]` crop the loader applies (real images: the centred square D3G uses).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub crop: Option<[u32; 4]>,
    /// Pixel `[x1, y1, x2, y2]` per object, full-frame coordinates, x2/y2 exclusive
    /// (MetaGraspNetV2). VMRD: the annotation's 1-based inclusive corners minus 1 each, as
    /// the VMRN loader reads them, so 0-based with x2/y2 the last pixel inside the box.
    pub boxes: Vec<[f32; 4]>,
    /// Category ids: MetaGraspNetV2 `labels.csv` ids, or VMRD class indices 1..=31
    /// ([`crate::vmrd::classes`]).
    pub labels: Vec<u32>,
    /// Object ids in `instances_objects` (VMRD: each object's `index`).
    pub object_ids: Vec<u32>,
    /// Per object, whether the annotation marks it `difficult` (VMRD; VOC mAP ignores such
    /// objects). Empty means none is, as for MetaGraspNetV2, which has no such flag.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub difficult: Vec<bool>,
    /// `graph[i][j] = 1`: object i is blocked by object j.
    pub graph: Graph,
    /// Statistics of `graph`.
    pub stats: GraphStats,
    /// Table I level.
    pub level: Level,
    /// Subset.
    pub split: Split,
    /// Sizes and modification times of the source files, to reuse the record on a re-run.
    #[serde(default)]
    pub fingerprint: u64,
}

impl ManifestRecord {
    /// Checks that boxes, labels, object ids and graph agree in size.
    pub fn validate(&self) -> std::result::Result<(), String> {
        let n = self.boxes.len();
        if self.labels.len() != n
            || self.object_ids.len() != n
            || self.graph.len() != n
            || !graph::is_square(&self.graph)
            || !(self.difficult.is_empty() || self.difficult.len() == n)
        {
            return Err(format!(
                "record {}: {} boxes, {} labels, {} object ids, {} difficult flags and a {}-row \
                 graph do not match",
                self.id,
                n,
                self.labels.len(),
                self.object_ids.len(),
                self.difficult.len(),
                self.graph.len()
            ));
        }
        Ok(())
    }
}

/// The folder a manifest file lies in (`.` for a bare file name).
fn folder_of(path: &Path) -> &Path {
    match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    }
}

/// The root as written into the manifest file at `path`: a relative `root` (relative to the
/// current directory) becomes relative to the file's folder. A root that does not exist is
/// written as given.
fn root_for_file(path: &Path, root: &Path) -> PathBuf {
    if root.is_absolute() {
        return root.to_path_buf();
    }
    let (Ok(root_abs), Ok(folder_abs)) = (
        std::fs::canonicalize(root),
        std::fs::canonicalize(folder_of(path)),
    ) else {
        return root.to_path_buf();
    };
    relative_path(&folder_abs, &root_abs).unwrap_or(root_abs)
}

/// The root a manifest file at `path` means: relative roots are relative to its folder,
/// unless only the current-directory reading exists.
fn root_from_file(path: &Path, stored: &Path) -> PathBuf {
    if stored.is_absolute() {
        return stored.to_path_buf();
    }
    let from_folder = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.join(stored),
        _ => stored.to_path_buf(),
    };
    if !from_folder.exists() && stored.exists() {
        stored.to_path_buf()
    } else {
        from_folder
    }
}

/// The path from folder `from` to `to` (both absolute and canonical): `..` for each
/// component of `from` past their common prefix, then the rest of `to`; `.` when they are
/// the same. `None` when they share no root (different drives).
fn relative_path(from: &Path, to: &Path) -> Option<PathBuf> {
    let from: Vec<_> = from.components().collect();
    let to: Vec<_> = to.components().collect();
    let common = from.iter().zip(&to).take_while(|(a, b)| a == b).count();
    if common == 0 {
        return None;
    }
    let mut out = PathBuf::new();
    for _ in common..from.len() {
        out.push("..");
    }
    for c in &to[common..] {
        out.push(c);
    }
    if out.as_os_str().is_empty() {
        out.push(".");
    }
    Some(out)
}

/// The whole testbed.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct Manifest {
    /// Format version ([`MANIFEST_VERSION`]).
    pub version: u32,
    /// Dataset root that record paths are relative to. In memory it is a path as usable from
    /// the current directory; in the file a relative root is relative to the manifest file's
    /// folder, so the manifest works from any directory ([`Manifest::save`],
    /// [`Manifest::load`]).
    pub root: PathBuf,
    /// Seed of the scene split.
    pub seed: u64,
    /// One record per labelled viewpoint, sorted by (domain, scene, view).
    pub records: Vec<ManifestRecord>,
}

impl Manifest {
    /// Loads and validates a manifest. A relative `root` in the file is resolved against the
    /// manifest file's folder; when that folder does not exist there but the root does
    /// relative to the current directory (manifests written with the root as given on the
    /// command line), that one is used.
    pub fn load(path: &Path) -> Result<Manifest> {
        let bad = |problem: String| DataError::Manifest {
            path: path.to_path_buf(),
            problem,
        };
        let bytes = std::fs::read(path).map_err(|e| DataError::io(path, e))?;
        let mut manifest: Manifest =
            serde_json::from_slice(&bytes).map_err(|e| bad(format!("not a d3g manifest: {e}")))?;
        if manifest.version != MANIFEST_VERSION {
            return Err(bad(format!(
                "manifest version {} (this build reads {MANIFEST_VERSION})",
                manifest.version
            )));
        }
        for record in &manifest.records {
            record.validate().map_err(bad)?;
        }
        manifest.root = root_from_file(path, &manifest.root);
        Ok(manifest)
    }

    /// Saves atomically (compact JSON). A relative root is written relative to the folder of
    /// `path` (an absolute one as it is), so [`Manifest::load`] finds the data from any
    /// current directory.
    pub fn save(&self, path: &Path) -> Result<()> {
        let folder = folder_of(path);
        std::fs::create_dir_all(folder).map_err(|e| DataError::io(folder, e))?;
        let stored = Manifest {
            root: root_for_file(path, &self.root),
            ..self.clone()
        };
        let bytes = serde_json::to_vec(&stored).map_err(|e| DataError::Manifest {
            path: path.to_path_buf(),
            problem: format!("serialize: {e}"),
        })?;
        write_atomic(path, &bytes)
    }

    /// The records of one split.
    pub fn split(&self, split: Split) -> impl Iterator<Item = &ManifestRecord> {
        self.records.iter().filter(move |r| r.split == split)
    }

    /// Absolute path of a record's file.
    pub fn resolve(&self, relative: &Path) -> PathBuf {
        self.root.join(relative)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn relative_paths_between_folders() {
        let rel = |a: &str, b: &str| relative_path(Path::new(a), Path::new(b));
        assert_eq!(rel("/w/out", "/w/data"), Some(PathBuf::from("../data")));
        assert_eq!(rel("/w", "/w/data/x"), Some(PathBuf::from("data/x")));
        assert_eq!(rel("/w/data", "/w/data"), Some(PathBuf::from(".")));
        assert_eq!(rel("/w/a/b", "/w"), Some(PathBuf::from("../..")));
    }

    fn empty(root: &Path) -> Manifest {
        Manifest {
            version: MANIFEST_VERSION,
            root: root.to_path_buf(),
            seed: 0,
            records: Vec::new(),
        }
    }

    fn stored_root(path: &Path) -> serde_json::Value {
        let v: serde_json::Value = serde_json::from_slice(&std::fs::read(path).unwrap()).unwrap();
        v["root"].clone()
    }

    #[test]
    fn absolute_roots_stay_absolute_and_missing_ones_as_given() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("out/m.json");
        let abs = dir.path().join("data");
        empty(&abs).save(&path).unwrap();
        assert_eq!(stored_root(&path), serde_json::json!(abs));
        assert_eq!(Manifest::load(&path).unwrap().root, abs);
        empty(Path::new("no/such/root")).save(&path).unwrap();
        assert_eq!(stored_root(&path), serde_json::json!("no/such/root"));
    }
}
