//! The D3GD builder: scan `dataset_sim/` and `dataset_real/` in parallel, read every labelled
//! viewpoint, and produce the manifest plus a report of every skipped sample and why.
//!
//! Sim views are every viewpoint with any file; real views are those with an order file
//! (view 3 in MGN-Real). Scene folders that are not read as a whole (a name that is not
//! `scene<N>`, a number twice, no labelled view, not listable) are reported beside the views.
//! Records of an earlier manifest whose files are unchanged (same sizes and modification
//! times) are reused, so a re-run is idempotent and cheap. [`check_output`] keeps a build from
//! writing over the dataset's own files, and [`BuildOutput::check_usable`] turns a build
//! without a single usable sample into an error.

use std::collections::{BTreeMap, HashMap, HashSet};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::error::{chain, DataError, Result};
use crate::fsio::write_atomic;
use crate::graph::{self, GraphStats};
use crate::level::Level;
use crate::manifest::{Domain, Manifest, ManifestRecord, MANIFEST_VERSION};
use crate::npz::Npz;
use crate::order;
use crate::preprocess;
use crate::sample;
use crate::split::{self, Split};

mod output_guard;
pub use output_guard::check_output;

/// A VMRD relation listed on one side only ([`crate::vmrd`]): `upper` lies on `lower`
/// (VMRD `index` values).
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq, Eq)]
pub struct OneSided {
    /// Record id (`vmrd/00035`).
    pub id: String,
    /// The child (the object on top).
    pub upper: u32,
    /// The father (the object below).
    pub lower: u32,
    /// Which list has it: `"children"` (of the lower object) or `"father"` (of the upper).
    pub listed_in: String,
}

/// Builder settings.
#[derive(Clone, Debug)]
pub struct BuildConfig {
    /// Seed of the 80:10:10 scene split (VMRD: of the validation ids taken from trainval).
    pub seed: u64,
    /// Decode every RGB image fully (catches corrupt PNGs); otherwise read only the header.
    pub verify_images: bool,
    /// An earlier manifest of the same root whose unchanged records are reused.
    pub previous: Option<Manifest>,
}

/// One sample the builder could not use.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct Skipped {
    /// Record id (`sim/scene3/0`), or `<domain>/<folder name>` (`sim/sceneabc`) for a scene
    /// folder that was not read.
    pub id: String,
    /// Short kind: `missing_file`, `cycle`, `size_mismatch`, `unreadable`, `corrupt_image`,
    /// `bad_scene_folder`, `empty_scene`, ...
    pub kind: String,
    /// The full error with its causes, naming the file.
    pub reason: String,
}

impl Skipped {
    /// Whether the entry is a whole scene folder (`sim/sceneabc`) rather than one view (or
    /// one VMRD image, `vmrd/00035`).
    pub fn is_scene_folder(&self) -> bool {
        self.id.matches('/').count() == 1 && !self.id.starts_with("vmrd/")
    }
}

/// What a build produced.
#[derive(Clone, Debug)]
pub struct BuildOutput {
    /// The testbed.
    pub manifest: Manifest,
    /// Samples and scene folders left out because of bad input.
    pub skipped: Vec<Skipped>,
    /// Ids of Trivial samples left out of the test sets (not errors).
    pub excluded_trivial: Vec<String>,
    /// Records reused from `BuildConfig::previous`.
    pub reused: usize,
    /// VMRD relations listed on one side only (in `children` of the lower object but not
    /// in `father` of the upper one, or the other way round); the union is used. Empty for
    /// MetaGraspNetV2.
    pub one_sided: Vec<OneSided>,
}

impl BuildOutput {
    /// An error when the build found no usable sample: it says why (the skip reasons by
    /// kind, the first few in full, scene folders that were not read, Trivial samples left
    /// out of the test sets), so that an empty manifest is never taken for a result.
    pub fn check_usable(&self) -> Result<()> {
        if !self.manifest.records.is_empty() {
            return Ok(());
        }
        let mut why = Vec::new();
        let views: Vec<&Skipped> = self
            .skipped
            .iter()
            .filter(|s| !s.is_scene_folder())
            .collect();
        let folders: Vec<&Skipped> = self
            .skipped
            .iter()
            .filter(|s| s.is_scene_folder())
            .collect();
        if views.is_empty() && self.excluded_trivial.is_empty() {
            why.push("no labelled view in dataset_sim/ or dataset_real/".to_string());
        }
        if !views.is_empty() {
            let mut counts: BTreeMap<&str, usize> = BTreeMap::new();
            for s in &views {
                *counts.entry(s.kind.as_str()).or_insert(0) += 1;
            }
            let kinds: Vec<String> = counts
                .into_iter()
                .map(|(k, n)| format!("{n} {k}"))
                .collect();
            let mut text = format!("all {} views skipped ({})", views.len(), kinds.join(", "));
            for s in views.iter().take(5) {
                text.push_str(&format!("; {}: {}", s.id, s.reason));
            }
            if views.len() > 5 {
                text.push_str(&format!("; and {} more", views.len() - 5));
            }
            why.push(text);
        }
        if !folders.is_empty() {
            let list: Vec<String> = folders
                .iter()
                .map(|s| format!("{}: {}", s.id, s.reason))
                .collect();
            why.push(format!(
                "{} scene folders not read ({})",
                folders.len(),
                list.join("; ")
            ));
        }
        if !self.excluded_trivial.is_empty() {
            why.push(format!(
                "{} Trivial samples left out of the test sets",
                self.excluded_trivial.len()
            ));
        }
        Err(DataError::NoSamples {
            root: self.manifest.root.clone(),
            problem: why.join("; "),
        })
    }
}

/// Whether two paths name the same folder (compared after resolving links and `..`; as
/// given when either does not exist).
pub(crate) fn same_folder(a: &Path, b: &Path) -> bool {
    match (std::fs::canonicalize(a), std::fs::canonicalize(b)) {
        (Ok(a), Ok(b)) => a == b,
        _ => a == b,
    }
}

struct ViewTask {
    domain: Domain,
    scene: u32,
    view: u32,
    dir: PathBuf,
}

impl ViewTask {
    fn id(&self) -> String {
        format!("{}/scene{}/{}", self.domain.as_str(), self.scene, self.view)
    }
}

/// Leading decimal number of a file name (`12_rgb.png` → 12, `3.npz` → 3).
fn view_of(name: &str) -> Option<u32> {
    let digits: &str = &name[..name
        .find(|c: char| !c.is_ascii_digit())
        .unwrap_or(name.len())];
    let rest = &name[digits.len()..];
    if digits.is_empty() || !(rest.starts_with('_') || rest.starts_with('.')) {
        return None;
    }
    digits.parse().ok()
}

fn list_dir(dir: &Path) -> Result<Vec<String>> {
    let entries = std::fs::read_dir(dir).map_err(|e| DataError::io(dir, e))?;
    let mut names = Vec::new();
    for entry in entries {
        let entry = entry.map_err(|e| DataError::io(dir, e))?;
        names.push(entry.file_name().to_string_lossy().into_owned());
    }
    names.sort();
    Ok(names)
}

/// A skipped entry for a whole scene folder (id `<domain>/<folder name>`).
fn folder_skip(domain: Domain, name: &str, error: &DataError) -> Skipped {
    Skipped {
        id: format!("{}/{name}", domain.as_str()),
        kind: error.kind().into(),
        reason: chain(error),
    }
}

/// The scene number of a folder name `scene<N>` (decimal digits only).
fn scene_of(name: &str) -> Option<u32> {
    let digits = name.strip_prefix("scene")?;
    if digits.is_empty() || !digits.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    digits.parse().ok()
}

/// Finds all scenes and their labelled views. Scene folders that cannot be listed, whose
/// name is not `scene<N>`, whose number another folder already has, or that hold no labelled
/// view are reported.
fn discover(root: &Path, skipped: &mut Vec<Skipped>) -> Result<(Vec<ViewTask>, Vec<u32>)> {
    let mut tasks = Vec::new();
    let mut sim_scenes = Vec::new();
    let mut any_tree = false;
    for domain in [Domain::Sim, Domain::Real] {
        let tree = root.join(domain.folder());
        if !tree.is_dir() {
            continue;
        }
        any_tree = true;
        let names: Vec<String> = list_dir(&tree)?
            .into_iter()
            .filter(|name| name.starts_with("scene") && tree.join(name).is_dir())
            .collect();
        // Of two folders with one number, the plain spelling (`scene5`, not `scene05`) is read.
        let plain: HashSet<u32> = names
            .iter()
            .filter_map(|name| scene_of(name).filter(|n| *name == format!("scene{n}")))
            .collect();
        let mut seen: HashMap<u32, String> = HashMap::new();
        for name in names {
            let dir = tree.join(&name);
            let Some(scene) = scene_of(&name) else {
                let e = DataError::SceneFolder {
                    path: dir,
                    problem: "folder name is not scene<N> with a decimal N; not read".into(),
                };
                skipped.push(folder_skip(domain, &name, &e));
                continue;
            };
            let other = match seen.get(&scene) {
                Some(first) => Some(first.clone()),
                None if plain.contains(&scene) && name != format!("scene{scene}") => {
                    Some(format!("scene{scene}"))
                }
                None => None,
            };
            if let Some(other) = other {
                let e = DataError::SceneFolder {
                    path: dir,
                    problem: format!("scene number {scene} is also {other}; not read"),
                };
                skipped.push(folder_skip(domain, &name, &e));
                continue;
            }
            seen.insert(scene, name.clone());
            if domain == Domain::Sim {
                sim_scenes.push(scene);
            }
            let files = match list_dir(&dir) {
                Ok(files) => files,
                Err(e) => {
                    skipped.push(folder_skip(domain, &format!("scene{scene}"), &e));
                    continue;
                }
            };
            let mut views: Vec<u32> = files
                .iter()
                .filter(|f| match domain {
                    Domain::Sim | Domain::Vmrd => {
                        f.ends_with(".npz") || f.ends_with("_rgb.png") || f.contains("_order.")
                    }
                    Domain::Real => f.ends_with("_order.csv") || f.ends_with("_order.json"),
                })
                .filter(|f| {
                    !f.ends_with("_amodal.npz")
                        && !f.ends_with("_grasps.npz")
                        && !f.ends_with("_mats.npz")
                })
                .filter_map(|f| view_of(f))
                .collect();
            views.sort_unstable();
            views.dedup();
            if views.is_empty() {
                let problem = match domain {
                    Domain::Sim | Domain::Vmrd => {
                        "no labelled view (no <v>_rgb.png, <v>.npz or <v>_order file)"
                    }
                    Domain::Real => "no labelled view (no <v>_order.csv or <v>_order.json)",
                };
                let e = DataError::SceneFolder {
                    path: dir,
                    problem: problem.into(),
                };
                skipped.push(Skipped {
                    kind: "empty_scene".into(),
                    ..folder_skip(domain, &name, &e)
                });
                continue;
            }
            tasks.extend(views.into_iter().map(|view| ViewTask {
                domain,
                scene,
                view,
                dir: dir.clone(),
            }));
        }
    }
    if !any_tree {
        return Err(DataError::Missing {
            path: root.join("dataset_sim"),
            what: "dataset_sim/ or dataset_real/ folder",
        });
    }
    Ok((tasks, sim_scenes))
}

pub(crate) fn fingerprint(paths: &[&Path]) -> u64 {
    // FNV-1a over (length, mtime) of each file: stable across runs and Rust versions.
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for path in paths {
        let (len, mtime) = std::fs::metadata(path)
            .map(|m| {
                let t = m
                    .modified()
                    .ok()
                    .and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok());
                (m.len(), t.map_or(0, |d| d.as_nanos() as u64))
            })
            .unwrap_or((u64::MAX, 0));
        for byte in len.to_le_bytes().into_iter().chain(mtime.to_le_bytes()) {
            h = (h ^ u64::from(byte)).wrapping_mul(0x0100_0000_01b3);
        }
    }
    h
}

pub(crate) fn relative(root: &Path, path: &Path) -> PathBuf {
    path.strip_prefix(root).unwrap_or(path).to_path_buf()
}

/// A `.npy` shape as `A×B` (`A×B×C`, ...; `scalar` for none).
fn shape_text(shape: &[usize]) -> String {
    match shape {
        [] => "a scalar".into(),
        _ => shape
            .iter()
            .map(|d| d.to_string())
            .collect::<Vec<_>>()
            .join("×"),
    }
}

/// Reads one viewpoint into a record (split is filled in later).
fn read_view(
    root: &Path,
    task: &ViewTask,
    cfg: &BuildConfig,
    previous: &HashMap<&str, &ManifestRecord>,
) -> Result<(ManifestRecord, bool)> {
    let rgb = task.dir.join(format!("{}_rgb.png", task.view));
    let npz_path = task.dir.join(format!("{}.npz", task.view));
    for (path, what) in [(&rgb, "RGB image"), (&npz_path, "label arrays (.npz)")] {
        if !path.exists() {
            return Err(DataError::Missing {
                path: path.clone(),
                what,
            });
        }
    }
    let order_path = order::find(&task.dir, task.view).ok_or_else(|| DataError::Missing {
        path: task.dir.join(format!("{}_order.csv", task.view)),
        what: "order matrix (_order.csv or _order.json)",
    })?;
    let print = fingerprint(&[&rgb, &npz_path, &order_path]);
    let id = task.id();
    if let Some(old) = previous
        .get(id.as_str())
        .filter(|old| old.fingerprint == print)
    {
        return Ok(((*old).clone(), true));
    }
    // By content: the file name says PNG, the bytes decide. The header's size is checked
    // against the limits before anything is decoded.
    let (width, height) = preprocess::dimensions(&rgb)?;
    let (width, height) = if cfg.verify_images {
        let img = preprocess::image_reader(&rgb)?
            .decode()
            .map_err(|source| DataError::Image {
                path: rgb.clone(),
                source,
            })?;
        (img.width(), img.height())
    } else {
        (width, height)
    };
    let graph = order::read(&order_path)?;
    let mut npz = Npz::open(&npz_path)?;
    // The masks' shapes, from their headers, before their values are inflated.
    for key in ["instances_objects", "instances_semantic"] {
        let shape = npz.shape(key)?;
        if shape != [height as usize, width as usize] {
            return Err(DataError::SizeMismatch {
                path: npz_path.clone(),
                problem: format!(
                    "{key} is {} (H×W) but {} is {height}×{width}",
                    shape_text(&shape),
                    rgb.display()
                ),
            });
        }
    }
    let instances = npz.array_i64("instances_objects")?;
    let semantic = npz.array_i64("instances_semantic")?;
    let labels = sample::extract(&instances, &semantic, &graph, &npz_path, &order_path)?;
    if let Some(cycle) = graph::find_cycle(&labels.graph) {
        return Err(DataError::Cycle {
            path: order_path.clone(),
            cycle: graph::format_cycle(&cycle),
        });
    }
    let stats = GraphStats::compute(&labels.graph);
    let crop = (task.domain == Domain::Real && width > height)
        .then(|| [(width - height) / 2, 0, height, height]);
    let record = ManifestRecord {
        id,
        domain: task.domain,
        scene: task.scene,
        view: task.view,
        rgb_path: relative(root, &rgb),
        npz_path: relative(root, &npz_path),
        order_path: relative(root, &order_path),
        width,
        height,
        crop,
        boxes: labels.boxes,
        labels: labels.labels,
        object_ids: labels.object_ids,
        difficult: Vec::new(),
        graph: labels.graph,
        level: Level::classify(&stats),
        stats,
        split: Split::Train,
        fingerprint: print,
    };
    Ok((record, false))
}

/// Scans `root` and builds the manifest. `progress(done, total)` is called after each view
/// (from worker threads). Only an unusable root is an error; bad samples are reported.
pub fn build_manifest(
    root: &Path,
    cfg: &BuildConfig,
    progress: &(dyn Fn(u64, u64) + Sync),
) -> Result<BuildOutput> {
    if !root.is_dir() {
        return Err(DataError::Missing {
            path: root.to_path_buf(),
            what: "dataset root folder",
        });
    }
    let mut skipped = Vec::new();
    let (tasks, sim_scenes) = discover(root, &mut skipped)?;
    let previous: HashMap<&str, &ManifestRecord> = cfg
        .previous
        .iter()
        .filter(|m| same_folder(&m.root, root))
        .flat_map(|m| m.records.iter().map(|r| (r.id.as_str(), r)))
        .collect();
    let total = tasks.len() as u64;
    let done = AtomicU64::new(0);
    progress(0, total);
    let results: Vec<(String, Result<(ManifestRecord, bool)>)> = tasks
        .par_iter()
        .map(|task| {
            let result = read_view(root, task, cfg, &previous);
            progress(done.fetch_add(1, Ordering::Relaxed) + 1, total);
            (task.id(), result)
        })
        .collect();
    let splits: BTreeMap<u32, Split> = split::assign_scenes(&sim_scenes, cfg.seed);
    let mut records = Vec::new();
    let mut excluded_trivial = Vec::new();
    let mut reused = 0;
    for (id, result) in results {
        match result {
            Ok((mut record, was_reused)) => {
                reused += usize::from(was_reused);
                record.split = match record.domain {
                    Domain::Real => Split::Real,
                    Domain::Sim | Domain::Vmrd => {
                        splits.get(&record.scene).copied().unwrap_or(Split::Train)
                    }
                };
                if record.split.is_test() && record.level == Level::Trivial {
                    excluded_trivial.push(record.id);
                } else {
                    records.push(record);
                }
            }
            Err(e) => skipped.push(Skipped {
                id,
                kind: e.kind().into(),
                reason: chain(&e),
            }),
        }
    }
    records.sort_by_key(|r| (r.domain == Domain::Real, r.scene, r.view));
    skipped.sort_by(|a, b| a.id.cmp(&b.id));
    let manifest = Manifest {
        version: MANIFEST_VERSION,
        root: root.to_path_buf(),
        seed: cfg.seed,
        records,
    };
    Ok(BuildOutput {
        manifest,
        skipped,
        excluded_trivial,
        reused,
        one_sided: Vec::new(),
    })
}

/// Where the skipped-sample report of `manifest_path` goes: `<manifest>.skipped.json`.
pub fn report_path(manifest_path: &Path) -> PathBuf {
    let mut p = manifest_path.as_os_str().to_owned();
    p.push(".skipped.json");
    p.into()
}

/// Writes the skipped-sample report (pretty JSON list) atomically.
pub fn write_report(path: &Path, skipped: &[Skipped]) -> Result<()> {
    let bytes = serde_json::to_vec_pretty(skipped).map_err(|e| DataError::Manifest {
        path: path.to_path_buf(),
        problem: format!("serialize report: {e}"),
    })?;
    write_atomic(path, &bytes)
}

/// Counts of skipped samples per kind, for a one-line summary.
pub fn skipped_by_kind(skipped: &[Skipped]) -> BTreeMap<String, usize> {
    let mut counts = BTreeMap::new();
    for s in skipped {
        *counts.entry(s.kind.clone()).or_insert(0) += 1;
    }
    counts
}

#[cfg(test)]
mod tests {
    use super::view_of;

    #[test]
    fn view_numbers_from_file_names() {
        assert_eq!(view_of("12_rgb.png"), Some(12));
        assert_eq!(view_of("3.npz"), Some(3));
        assert_eq!(view_of("0_order.json"), Some(0));
        assert_eq!(view_of("scene_gt.json"), None);
        assert_eq!(view_of("12a.png"), None);
    }
}
