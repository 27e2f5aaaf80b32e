//! The D3GD manifest: one record per labelled viewpoint (paths, boxes, labels, graph,
//! statistics, level, split), saved as JSON atomically.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::error::{DataError, Result};
use crate::fsio::write_atomic;
use crate::graph::{self, Graph, GraphStats};
use crate::level::Level;
use crate::split::Split;

/// Format version written into every manifest.
pub const MANIFEST_VERSION: u32 = 1;

/// Which MetaGraspNetV2 tree a record comes from.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[serde(rename_all = "lowercase")]
pub enum Domain {
    /// `dataset_sim/` (MGN-Sim or our synthetic scenes).
    Sim,
    /// `dataset_real/` (MGN-Real).
    Real,
}

impl Domain {
    /// `"sim" | "real"`, also the name prefix of record ids.
    pub fn as_str(self) -> &'static str {
        match self {
            Domain::Sim => "sim",
            Domain::Real => "real",
        }
    }

    /// The folder under the dataset root.
    pub fn folder(self) -> &'static str {
        match self {
            Domain::Sim => "dataset_sim",
            Domain::Real => "dataset_real",
        }
    }
}

/// One labelled viewpoint.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct ManifestRecord {
    /// `"<domain>/scene<N>/<v>"`, e.g. `"sim/scene1557/0"`.
    pub id: String,
    /// Sim or real.
    pub domain: Domain,
    /// Scene number.
    pub scene: u32,
    /// Viewpoint number.
    pub view: u32,
    /// RGB image, relative to the dataset root.
    pub rgb_path: PathBuf,
    /// Dense labels (`<v>.npz`), relative to the dataset root.
    pub npz_path: PathBuf,
    /// Order file (CSV, or JSON when the CSV is missing), relative to the dataset root.
    pub order_path: PathBuf,
    /// Image width in pixels (full frame, before any crop).
    pub width: u32,
    /// Image height in pixels.
    pub height: u32,
    /// `[x0, y0, w, h]` crop the loader applies (real images: the centred square D3G uses).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub crop: Option<[u32; 4]>,
    /// Pixel `[x1, y1, x2, y2]` per object, full-frame coordinates, x2/y2 exclusive.
    pub boxes: Vec<[f32; 4]>,
    /// Category ids (labels.csv).
    pub labels: Vec<u32>,
    /// Object ids in `instances_objects`.
    pub object_ids: Vec<u32>,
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
        {
            return Err(format!(
                "record {}: {} boxes, {} labels, {} object ids and a {}-row graph do not match",
                self.id,
                n,
                self.labels.len(),
                self.object_ids.len(),
                self.graph.len()
            ));
        }
        Ok(())
    }
}

/// The whole testbed.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct Manifest {
    /// Format version ([`MANIFEST_VERSION`]).
    pub version: u32,
    /// Dataset root that record paths are relative to.
    pub root: PathBuf,
    /// Seed of the scene split.
    pub seed: u64,
    /// One record per labelled viewpoint, sorted by (domain, scene, view).
    pub records: Vec<ManifestRecord>,
}

impl Manifest {
    /// Loads and validates a manifest.
    pub fn load(path: &Path) -> Result<Manifest> {
        let bad = |problem: String| DataError::Manifest {
            path: path.to_path_buf(),
            problem,
        };
        let bytes = std::fs::read(path).map_err(|e| DataError::io(path, e))?;
        let manifest: Manifest =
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
        Ok(manifest)
    }

    /// Saves atomically (compact JSON).
    pub fn save(&self, path: &Path) -> Result<()> {
        let bytes = serde_json::to_vec(self).map_err(|e| DataError::Manifest {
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
