//! VMRD, the Visual Manipulation Relationship Dataset of VMRN (Zhang et al.), read into the
//! D3GD manifest: the builder behind `d3g data build --format vmrd`.
//!
//! The tree is PascalVOC's: `JPEGImages/<id>.jpg`, `Annotations/<id>.xml` ([`annotation`])
//! and `ImageSets/Main/{trainval,test}.txt`, one image id per line. `test.txt` is the test
//! split; `trainval.txt` is the training split less a seeded tenth held out for validation
//! ([`crate::split::carve_val`]). Records have [`Domain::Vmrd`], no depth and no masks;
//! boxes are the VMRN loader's (1-based inclusive corners minus 1), labels the VMRN class
//! indices ([`classes`]), `object_ids` the annotation's `index` values, and `difficult`
//! the annotation's flags. Levels follow Table I like every graph, and no test image is
//! left out for being Trivial: the VMRN protocol scores every test image (2–5 objects).
//!
//! Bad images (a malformed or unknown-class annotation, a `father` that names no object,
//! a missing JPEG, a cycle, ...) are skipped and reported like bad MetaGraspNetV2 views;
//! relations listed on one side only are kept (the union of both lists) and reported in
//! [`BuildOutput::one_sided`].

pub mod annotation;
pub mod classes;

use std::collections::{BTreeSet, HashMap, HashSet};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use rayon::prelude::*;

pub use crate::build::OneSided;
pub use annotation::{Annotation, Object};

use crate::build::{fingerprint, relative, same_folder, BuildConfig, BuildOutput, Skipped};
use crate::error::{chain, DataError, Result};
use crate::graph::{self, GraphStats};
use crate::level::Level;
use crate::limits::MAX_ANNOTATION_BYTES;
use crate::manifest::{Domain, Manifest, ManifestRecord, MANIFEST_VERSION};
use crate::preprocess;
use crate::split::{self, Split};

/// The training list, relative to the root.
pub const TRAINVAL_LIST: &str = "ImageSets/Main/trainval.txt";
/// The test list, relative to the root.
pub const TEST_LIST: &str = "ImageSets/Main/test.txt";

/// The record id of image `id`.
pub fn record_id(id: &str) -> String {
    format!("{}/{id}", Domain::Vmrd.as_str())
}

/// Whether a list entry can be a file stem in `JPEGImages/` and `Annotations/`.
fn is_plain_id(id: &str) -> bool {
    !id.is_empty()
        && id
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-')
}

/// The ids of one list file in order, each once; `None` when the file is absent.
fn read_list(path: &Path) -> Result<Option<Vec<String>>> {
    if !path.exists() {
        return Ok(None);
    }
    let text = std::fs::read_to_string(path).map_err(|e| DataError::io(path, e))?;
    let text = text.strip_prefix('\u{feff}').unwrap_or(&text);
    let mut seen = HashSet::new();
    Ok(Some(
        text.lines()
            .map(str::trim)
            .filter(|l| !l.is_empty())
            .filter(|l| seen.insert(l.to_string()))
            .map(str::to_string)
            .collect(),
    ))
}

/// A read image: its record, its one-sided relations, and whether it was reused.
type ReadImage = (ManifestRecord, Vec<OneSided>, bool);

struct ImageTask {
    id: String,
    split: Split,
}

/// Reads one image into a record and its one-sided relations; `true` when the record was
/// reused from the previous manifest.
fn read_image(
    root: &Path,
    task: &ImageTask,
    cfg: &BuildConfig,
    previous: &HashMap<&str, &ManifestRecord>,
) -> Result<ReadImage> {
    let id = record_id(&task.id);
    let xml = root.join("Annotations").join(format!("{}.xml", task.id));
    let jpg = root.join("JPEGImages").join(format!("{}.jpg", task.id));
    let scene: u32 = task.id.parse().map_err(|_| DataError::SplitList {
        path: root.join(match task.split {
            Split::Test => TEST_LIST,
            _ => TRAINVAL_LIST,
        }),
        problem: format!(
            "image id `{}` is not a decimal number (VMRD ids are like 00035)",
            task.id
        ),
    })?;
    for (path, what) in [(&xml, "VMRD annotation (.xml)"), (&jpg, "RGB image (.jpg)")] {
        if !path.is_file() {
            return Err(DataError::Missing {
                path: path.clone(),
                what,
            });
        }
    }
    let bytes = std::fs::metadata(&xml)
        .map_err(|e| DataError::io(&xml, e))?
        .len();
    if bytes > MAX_ANNOTATION_BYTES {
        return Err(DataError::TooLarge {
            path: xml,
            problem: format!(
                "{bytes} bytes exceed the limit of {MAX_ANNOTATION_BYTES} bytes per annotation \
                 (MAX_ANNOTATION_BYTES)"
            ),
        });
    }
    let text = std::fs::read_to_string(&xml).map_err(|e| DataError::io(&xml, e))?;
    let ann = annotation::parse(text.strip_prefix('\u{feff}').unwrap_or(&text), &xml)?;
    let (graph, one_sided) = ann.graph(&id, &xml)?;
    if let Some(cycle) = graph::find_cycle(&graph) {
        let ids: Vec<String> = cycle
            .iter()
            .map(|&p| format!("index {}", ann.objects[p - 1].index))
            .collect();
        return Err(DataError::Cycle {
            path: xml,
            cycle: ids.join(" -> "),
        });
    }
    let print = fingerprint(&[&jpg, &xml]);
    if let Some(old) = previous
        .get(id.as_str())
        .filter(|old| old.fingerprint == print)
    {
        return Ok(((*old).clone(), one_sided, true));
    }
    let (width, height) = preprocess::dimensions(&jpg)?;
    if cfg.verify_images {
        preprocess::image_reader(&jpg)?
            .decode()
            .map_err(|source| DataError::Image {
                path: jpg.clone(),
                source,
            })?;
    }
    if let Some((w, h)) = ann.size.filter(|&s| s != (width, height)) {
        return Err(DataError::SizeMismatch {
            path: xml,
            problem: format!(
                "<size> says {w}×{h} but {} is {width}×{height}",
                jpg.display()
            ),
        });
    }
    let stats = GraphStats::compute(&graph);
    let difficult: Vec<bool> = ann.objects.iter().map(|o| o.difficult).collect();
    let record = ManifestRecord {
        id,
        domain: Domain::Vmrd,
        scene,
        view: 0,
        rgb_path: relative(root, &jpg),
        npz_path: PathBuf::new(),
        order_path: relative(root, &xml),
        width,
        height,
        crop: None,
        boxes: ann.objects.iter().map(Object::box_0based).collect(),
        labels: ann.objects.iter().map(|o| o.label).collect(),
        object_ids: ann.objects.iter().map(|o| o.index).collect(),
        difficult: if difficult.contains(&true) {
            difficult
        } else {
            Vec::new()
        },
        graph,
        level: Level::classify(&stats),
        stats,
        split: task.split,
        fingerprint: print,
    };
    Ok((record, one_sided, false))
}

/// Scans the VMRD tree at `root` and builds the manifest. `progress(done, total)` is called
/// after each image (from worker threads). Only an unusable root (no `Annotations/`, no
/// split list) is an error; bad images are reported in [`BuildOutput::skipped`].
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
    if !root.join("Annotations").is_dir() {
        return Err(DataError::Missing {
            path: root.join("Annotations"),
            what: "VMRD Annotations/ folder (is --root the folder that holds JPEGImages/, \
                   Annotations/ and ImageSets/?)",
        });
    }
    let trainval = read_list(&root.join(TRAINVAL_LIST))?;
    let test = read_list(&root.join(TEST_LIST))?;
    if trainval.is_none() && test.is_none() {
        return Err(DataError::Missing {
            path: root.join(TRAINVAL_LIST),
            what: "VMRD split list (ImageSets/Main/trainval.txt and/or test.txt)",
        });
    }
    let (trainval, test) = (trainval.unwrap_or_default(), test.unwrap_or_default());
    let mut skipped = Vec::new();
    let mut skip = |id: &str, e: DataError| {
        skipped.push(Skipped {
            id: record_id(id),
            kind: e.kind().into(),
            reason: chain(&e),
        })
    };
    let in_test: BTreeSet<&String> = test.iter().collect();
    let mut unusable: HashSet<&String> = HashSet::new();
    for (list, ids) in [(TRAINVAL_LIST, &trainval), (TEST_LIST, &test)] {
        for id in ids.iter().filter(|id| !is_plain_id(id)) {
            let e = DataError::SplitList {
                path: root.join(list),
                problem: format!(
                    "entry `{id}` is not an image id (letters, digits, `_` and `-` only); \
                     not read"
                ),
            };
            skip(id, e);
            unusable.insert(id);
        }
    }
    for id in trainval.iter().filter(|id| in_test.contains(id)) {
        if unusable.insert(id) {
            let e = DataError::SplitList {
                path: root.join(TEST_LIST),
                problem: format!("image {id} is also listed in {TRAINVAL_LIST}; not read"),
            };
            skip(id, e);
        }
    }
    let train_ids: Vec<String> = trainval
        .iter()
        .filter(|id| !unusable.contains(id))
        .cloned()
        .collect();
    let val = split::carve_val(&train_ids, cfg.seed);
    let tasks: Vec<ImageTask> = train_ids
        .iter()
        .map(|id| ImageTask {
            id: id.clone(),
            split: if val.contains(id) {
                Split::Val
            } else {
                Split::Train
            },
        })
        .chain(
            test.iter()
                .filter(|id| !unusable.contains(id))
                .map(|id| ImageTask {
                    id: id.clone(),
                    split: Split::Test,
                }),
        )
        .collect();
    let previous: HashMap<&str, &ManifestRecord> = cfg
        .previous
        .iter()
        .filter(|m| same_folder(&m.root, root))
        .flat_map(|m| m.records.iter().map(|r| (r.id.as_str(), r)))
        .collect();
    let total = tasks.len() as u64;
    let done = AtomicU64::new(0);
    progress(0, total);
    let results: Vec<(&ImageTask, Result<ReadImage>)> = tasks
        .par_iter()
        .map(|task| {
            let result = read_image(root, task, cfg, &previous);
            progress(done.fetch_add(1, Ordering::Relaxed) + 1, total);
            (task, result)
        })
        .collect();
    let mut records = Vec::new();
    let mut one_sided = Vec::new();
    let mut reused = 0;
    for (task, result) in results {
        match result {
            Ok((mut record, sides, was_reused)) => {
                reused += usize::from(was_reused);
                record.split = task.split;
                records.push(record);
                one_sided.extend(sides);
            }
            Err(e) => skip(&task.id, e),
        }
    }
    records.sort_by(|a, b| (a.scene, &a.id).cmp(&(b.scene, &b.id)));
    skipped.sort_by(|a, b| a.id.cmp(&b.id));
    one_sided.sort_by(|a, b| (&a.id, a.upper, a.lower).cmp(&(&b.id, b.upper, b.lower)));
    Ok(BuildOutput {
        manifest: Manifest {
            version: MANIFEST_VERSION,
            root: root.to_path_buf(),
            seed: cfg.seed,
            records,
        },
        skipped,
        excluded_trivial: Vec::new(),
        reused,
        one_sided,
    })
}
