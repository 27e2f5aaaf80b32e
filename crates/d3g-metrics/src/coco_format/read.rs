//! Reading and checking the three files: indices of images, annotations and detections,
//! graphs over them, and the box conversions.

use crate::error::{FieldError, MetricsError};
use crate::record::{probability_problem, GroundTruth, ImageRecord, Prediction};
use serde::de::DeserializeOwned;
use std::collections::HashMap;
use std::path::Path;

use super::*;

/// The three files, for error messages.
pub(super) struct Files<'a> {
    pub(super) gt: &'a Path,
    pub(super) dt: &'a Path,
    pub(super) rel: &'a Path,
}

pub(super) fn read_json<T: DeserializeOwned>(path: &Path) -> Result<T, MetricsError> {
    let text = std::fs::read_to_string(path).map_err(|source| MetricsError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let text = text.strip_prefix('\u{feff}').unwrap_or(&text);
    if text.trim().is_empty() {
        return Err(MetricsError::EmptyFile {
            path: path.to_path_buf(),
        });
    }
    serde_json::from_str(text).map_err(|e| MetricsError::Json {
        location: path.display().to_string(),
        message: json_message(&e, text),
    })
}

/// The parser's message, with a hint where it stopped at `NaN` or `Infinity` (which some
/// writers emit but JSON does not have).
pub(super) fn json_message(e: &serde_json::Error, text: &str) -> String {
    let at = text
        .lines()
        .nth(e.line().saturating_sub(1))
        .and_then(|line| line.get(e.column().saturating_sub(1)..))
        .unwrap_or("");
    let at = at.strip_prefix('-').unwrap_or(at);
    if ["NaN", "Infinity", "inf", "nan"]
        .iter()
        .any(|w| at.starts_with(w))
    {
        format!("{e} (NaN and Infinity are not JSON numbers: every value must be finite)")
    } else {
        e.to_string()
    }
}

/// The problem `e` of the entry at `location`, which concerns image `image_id`.
pub(super) fn invalid(location: impl Into<String>, image_id: &str, e: FieldError) -> MetricsError {
    MetricsError::InvalidRecord {
        location: location.into(),
        image_id: image_id.to_string(),
        field: e.field,
        problem: e.problem,
    }
}

pub(super) fn records(
    gt: &CocoGroundTruth,
    results: &[CocoResult],
    rel: &CocoRelations,
    files: &Files,
) -> Result<Vec<ImageRecord>, MetricsError> {
    let index = Index::new(gt, files)?;
    let detections = index.detections(results)?;
    let entries = index.entries(rel)?;
    (0..gt.images.len())
        .map(|img| {
            let entry = entries[img].map(|k| (k, &rel.images[k]));
            index.record(img, &detections[img], results, entry)
        })
        .collect()
}

/// The ground truth, checked and indexed, against which the other two files are read.
pub(super) struct Index<'a> {
    files: &'a Files<'a>,
    gt: &'a CocoGroundTruth,
    /// The record `image_id` of each image.
    names: Vec<String>,
    /// COCO image id → index in `gt.images`.
    images: HashMap<u64, usize>,
    /// Category id → index in `gt.categories`.
    categories: HashMap<u32, usize>,
    /// Annotation id → index in `gt.annotations`.
    annotations: HashMap<u64, usize>,
    /// The annotations of each image (indices into `gt.annotations`), in file order.
    annotations_of: Vec<Vec<usize>>,
}

impl<'a> Index<'a> {
    fn new(gt: &'a CocoGroundTruth, files: &'a Files<'a>) -> Result<Self, MetricsError> {
        let gt_file = files.gt.display();
        if gt.images.is_empty() {
            return Err(MetricsError::Json {
                location: format!("{gt_file} images"),
                message: "the list is empty: there is no image to score".into(),
            });
        }
        let names = gt.images.iter().map(|img| match img.file_name.as_str() {
            "" => img.id.to_string(),
            name => name.to_string(),
        });
        let mut index = Index {
            files,
            gt,
            names: names.collect(),
            images: HashMap::new(),
            categories: HashMap::new(),
            annotations: HashMap::new(),
            annotations_of: vec![Vec::new(); gt.images.len()],
        };
        for (k, c) in gt.categories.iter().enumerate() {
            if let Some(first) = index.categories.insert(c.id, k) {
                return Err(MetricsError::Json {
                    location: format!("{gt_file} categories[{k}]"),
                    message: format!("category id {} is also categories[{first}]", c.id),
                });
            }
        }
        for (k, img) in gt.images.iter().enumerate() {
            if let Some(first) = index.images.insert(img.id, k) {
                let problem = format!("image id {} is also images[{first}]", img.id);
                let location = format!("{gt_file} images[{k}]");
                return Err(invalid(
                    location,
                    &index.names[k],
                    FieldError::new("id", problem),
                ));
            }
        }
        for (k, a) in gt.annotations.iter().enumerate() {
            let location = format!("{gt_file} annotations[{k}]");
            let img = index.image(a.image_id, &location, "images")?;
            let problem = if let Some(first) = index.annotations.insert(a.id, k) {
                let problem = format!("annotation id {} is also annotations[{first}]", a.id);
                Some(FieldError::new("id", problem))
            } else if a.iscrowd != 0 {
                let problem = format!("is {}: crowd regions are not supported", a.iscrowd);
                Some(FieldError::new("iscrowd", problem))
            } else {
                index.object_problem(a.category_id, &a.bbox, "categories")
            };
            if let Some(e) = problem {
                return Err(invalid(location, &index.names[img], e));
            }
            index.annotations_of[img].push(k);
        }
        Ok(index)
    }

    /// The index of the image with COCO id `id`, named by the entry at `location`;
    /// `listed_in` says where the images are.
    fn image(&self, id: u64, location: &str, listed_in: &str) -> Result<usize, MetricsError> {
        self.images.get(&id).copied().ok_or_else(|| {
            let problem = format!("no image with id {id} in {listed_in}");
            invalid(
                location,
                &id.to_string(),
                FieldError::new("image_id", problem),
            )
        })
    }

    /// What is wrong with the category or the box of an annotation or a detection.
    fn object_problem(
        &self,
        category: u32,
        bbox: &[f64; 4],
        listed_in: &str,
    ) -> Option<FieldError> {
        if !self.categories.contains_key(&category) {
            let problem = format!("category {category} is not in {listed_in}");
            Some(FieldError::new("category_id", problem))
        } else {
            to_xyxy(bbox)
                .err()
                .map(|problem| FieldError::new("bbox", problem))
        }
    }

    /// The detections of each image (indices into `results`), in file order.
    fn detections(&self, results: &[CocoResult]) -> Result<Vec<Vec<usize>>, MetricsError> {
        let gt_file = self.files.gt.display().to_string();
        let mut detections_of = vec![Vec::new(); self.gt.images.len()];
        for (k, d) in results.iter().enumerate() {
            let location = format!("{} [{k}]", self.files.dt.display());
            let img = self.image(d.image_id, &location, &gt_file)?;
            let problem = self
                .object_problem(d.category_id, &d.bbox, &gt_file)
                .or_else(|| {
                    probability_problem(d.score).map(|problem| FieldError::new("score", problem))
                });
            if let Some(e) = problem {
                return Err(invalid(location, &self.names[img], e));
            }
            detections_of[img].push(k);
        }
        Ok(detections_of)
    }

    /// The relation entry of each image, if any (an index into `rel.images`).
    fn entries(&self, rel: &CocoRelations) -> Result<Vec<Option<usize>>, MetricsError> {
        let (gt_file, rel_file) = (self.files.gt.display(), self.files.rel.display());
        let mut entry_of = vec![None; self.gt.images.len()];
        for (k, e) in rel.images.iter().enumerate() {
            let location = format!("{rel_file} images[{k}]");
            let img = self.image(e.image_id, &location, &gt_file.to_string())?;
            if let Some(first) = entry_of[img].replace(k) {
                return Err(MetricsError::DuplicateImage {
                    location,
                    image_id: self.names[img].clone(),
                    first: format!("{rel_file} images[{first}]"),
                });
            }
        }
        Ok(entry_of)
    }

    /// The record of image `img`, whose detections are `detections` and whose relation
    /// entry is `entry` (its index in the relation file and itself).
    fn record(
        &self,
        img: usize,
        detections: &[usize],
        results: &[CocoResult],
        entry: Option<(usize, &CocoImageRelations)>,
    ) -> Result<ImageRecord, MetricsError> {
        let (name, annotations) = (&self.names[img], &self.annotations_of[img]);
        let (n, m) = (annotations.len(), detections.len());
        let rel_file = self.files.rel.display();
        let (order, gt_graph, pred_graph, subset) = match entry {
            Some((k, e)) => {
                let order = self
                    .annotation_order(e, annotations)
                    .and_then(|order| {
                        let what = format!("gt_annotation_ids has {n} entries");
                        check_graph("gt_graph", &e.gt_graph, n, &what, |v| {
                            (*v > 1).then(|| format!("is {v}, expected 0 or 1"))
                        })?;
                        let what = format!(
                            "the image has {m} detections in {}",
                            self.files.dt.display()
                        );
                        check_graph("pred_graph", &e.pred_graph, m, &what, |p| {
                            probability_problem(*p)
                        })?;
                        Ok(order)
                    })
                    .map_err(|err| invalid(format!("{rel_file} images[{k}]"), name, err))?;
                let graphs = (e.gt_graph.clone(), e.pred_graph.clone());
                (order, graphs.0, graphs.1, e.subset.clone())
            }
            None if n <= 1 && m <= 1 => {
                let (gt_graph, pred_graph) = (vec![vec![0; n]; n], vec![vec![0.0; m]; m]);
                (annotations.clone(), gt_graph, pred_graph, None)
            }
            None => {
                let problem = format!(
                    "no entry for image {} ({n} annotations, {m} detections); only an image \
                     with at most one of each may be left out",
                    self.gt.images[img].id
                );
                let e = FieldError::new("images", problem);
                return Err(invalid(rel_file.to_string(), name, e));
            }
        };
        let annotation = |a: usize| &self.gt.annotations[a];
        let xyxy = |bbox: &[f64; 4]| to_xyxy(bbox).unwrap_or_default();
        let record = ImageRecord {
            image_id: name.clone(),
            subset,
            gt: GroundTruth {
                boxes: order.iter().map(|&a| xyxy(&annotation(a).bbox)).collect(),
                labels: order.iter().map(|&a| annotation(a).category_id).collect(),
                graph: gt_graph,
            },
            pred: Prediction {
                boxes: detections.iter().map(|&d| xyxy(&results[d].bbox)).collect(),
                labels: detections.iter().map(|&d| results[d].category_id).collect(),
                scores: detections.iter().map(|&d| results[d].score).collect(),
                graph: pred_graph,
            },
        };
        // Every field was checked above; this only guards the invariant.
        record
            .validate()
            .map_err(|err| invalid(rel_file.to_string(), name, err))?;
        Ok(record)
    }

    /// The image's `annotations` in the order of `e.gt_annotation_ids`, which must list
    /// each of them once.
    fn annotation_order(
        &self,
        e: &CocoImageRelations,
        annotations: &[usize],
    ) -> Result<Vec<usize>, FieldError> {
        let gt_file = self.files.gt.display();
        let mut listed = HashMap::new();
        let mut order = Vec::with_capacity(e.gt_annotation_ids.len());
        for (i, &id) in e.gt_annotation_ids.iter().enumerate() {
            let field = format!("gt_annotation_ids[{i}]");
            let Some(&a) = self.annotations.get(&id) else {
                let problem = format!("no annotation with id {id} in {gt_file}");
                return Err(FieldError::new(field, problem));
            };
            let owner = self.gt.annotations[a].image_id;
            let problem = if owner != e.image_id {
                format!(
                    "annotation {id} belongs to image {owner}, not {}",
                    e.image_id
                )
            } else if let Some(first) = listed.insert(id, i) {
                format!("annotation {id} is listed twice (also gt_annotation_ids[{first}])")
            } else {
                order.push(a);
                continue;
            };
            return Err(FieldError::new(field, problem));
        }
        let missing = annotations
            .iter()
            .find(|&&a| !listed.contains_key(&self.gt.annotations[a].id));
        if let Some(&a) = missing {
            let id = self.gt.annotations[a].id;
            let problem =
                format!("misses annotation {id} of the image ({gt_file} annotations[{a}])");
            return Err(FieldError::new("gt_annotation_ids", problem));
        }
        Ok(order)
    }
}

/// Checks that `graph` is `n`×`n` (`what` says where `n` comes from: "… has n …") with no
/// bad entry.
pub(super) fn check_graph<T>(
    field: &str,
    graph: &[Vec<T>],
    n: usize,
    what: &str,
    entry_problem: impl Fn(&T) -> Option<String>,
) -> Result<(), FieldError> {
    if graph.len() != n {
        let problem = format!("has {} rows but {what}", graph.len());
        return Err(FieldError::new(field, problem));
    }
    for (i, row) in graph.iter().enumerate() {
        if row.len() != n {
            let problem = format!("has {} entries, expected {n} (ragged graph)", row.len());
            return Err(FieldError::new(format!("{field}[{i}]"), problem));
        }
        for (j, v) in row.iter().enumerate() {
            if let Some(problem) = entry_problem(v) {
                return Err(FieldError::new(format!("{field}[{i}][{j}]"), problem));
            }
        }
    }
    Ok(())
}

/// `[x, y, w, h]` → `[x, y, x + w, y + h]`, or what is wrong with the box.
pub(super) fn to_xyxy(b: &[f64; 4]) -> Result<[f64; 4], String> {
    let xyxy = [b[0], b[1], b[0] + b[2], b[1] + b[3]];
    if b.iter().chain(&xyxy).any(|v| !v.is_finite()) {
        Err(format!("{b:?} is not finite"))
    } else if b[2] < 0.0 {
        Err(format!("{b:?} has a negative width"))
    } else if b[3] < 0.0 {
        Err(format!("{b:?} has a negative height"))
    } else {
        Ok(xyxy)
    }
}

/// `[x1, y1, x2, y2]` → `[x1, y1, w, h]`, each extent as [`extent`] gives it.
pub(super) fn to_xywh(b: &[f64; 4]) -> [f64; 4] {
    [b[0], b[1], extent(b[0], b[2]), extent(b[1], b[3])]
}

/// The `w ≥ 0` within 4 units in the last place of `hi − lo` for which `lo + w` (f64) is
/// nearest to `hi`: `hi` itself wherever such a `w` exists. It does not always: for
/// `lo = 56.24, hi = 124.36` every `lo + w` falls halfway between two floats and rounds
/// away from `hi`, to the float next to it.
pub(super) fn extent(lo: f64, hi: f64) -> f64 {
    let w = hi - lo;
    let miss = |w: f64| ((lo + w) - hi).abs();
    let (mut best, mut up, mut down) = (w, w, w);
    for _ in 0..=4 {
        for candidate in [up, down] {
            if candidate >= 0.0 && miss(candidate) < miss(best) {
                best = candidate;
            }
        }
        if miss(best) == 0.0 {
            break;
        }
        up = up.next_up();
        down = down.next_down();
    }
    best
}
