//! The instance masks of a view in the model frame, for detectors with a mask head (the
//! R-CNN baselines): the view's `instances_objects` array (pixel value = object id, 0 =
//! none), cut to the record's crop, resized to `S × S` by nearest neighbour as the depth
//! plane is ([`crate::depth::resize_nearest`]), flipped with the image, and relabelled so
//! that pixel value `k + 1` is the sample's object `k`. Objects that left the sample (cropped
//! away) and unannotated ids become 0. MetaGraspNetV2's instances do not overlap, so one
//! label map holds every mask.

use std::collections::HashMap;
use std::path::Path;

use crate::error::{DataError, Result};
use crate::npz::Npz;

/// The masks of one sample: `size × size` labels, row-major; `k + 1` marks object `k`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct MaskPlane {
    /// Side of the square plane (the model input's).
    pub size: u32,
    /// One label per pixel.
    pub labels: Vec<u16>,
}

impl MaskPlane {
    /// The pixel count of object `k` (0-based).
    pub fn area(&self, k: usize) -> usize {
        self.labels
            .iter()
            .filter(|&&l| usize::from(l) == k + 1)
            .count()
    }
}

/// The mask plane of a view whose `.npz` is `path` (its `instances_objects` must be
/// `height × width`), for the sample whose objects are `object_ids` in order (their ids in
/// `instances_objects`).
///
/// # Errors
/// The file cannot be read, has no `instances_objects`, has another shape, or the crop
/// lies outside it; more than 65,535 objects.
pub fn load_plane(
    path: &Path,
    (width, height): (u32, u32),
    crop: Option<[u32; 4]>,
    size: u32,
    object_ids: &[u32],
) -> Result<MaskPlane> {
    let bad = |problem: String| DataError::SizeMismatch {
        path: path.to_path_buf(),
        problem,
    };
    if object_ids.len() >= usize::from(u16::MAX) {
        return Err(bad(format!(
            "{} objects; a mask plane holds at most {}",
            object_ids.len(),
            u16::MAX - 1
        )));
    }
    let mut npz = Npz::open(path)?;
    let shape = npz.shape("instances_objects")?;
    if shape != [height as usize, width as usize] {
        return Err(bad(format!(
            "instances_objects is {shape:?} but the view is {width}×{height}"
        )));
    }
    let ids = npz.array_i64("instances_objects")?;
    let frame = crop.unwrap_or([0, 0, width, height]);
    let [x0, y0, w, h] = frame;
    if w == 0 || h == 0 || x0 + w > width || y0 + h > height {
        return Err(bad(format!(
            "crop {frame:?} lies outside the {width}×{height} instances_objects"
        )));
    }
    let label_of: HashMap<i64, u16> = object_ids
        .iter()
        .enumerate()
        .map(|(k, &id)| (i64::from(id), k as u16 + 1))
        .collect();
    let (s, w, h) = (size as usize, w as usize, h as usize);
    let src = |o: usize, n: usize| (((o as f64 + 0.5) * n as f64 / s as f64) as usize).min(n - 1);
    let cols: Vec<usize> = (0..s).map(|x| x0 as usize + src(x, w)).collect();
    let mut labels = Vec::with_capacity(s * s);
    for y in 0..s {
        let row = y0 as usize + src(y, h);
        labels.extend(
            cols.iter()
                .map(|&c| label_of.get(&ids[[row, c]]).copied().unwrap_or(0)),
        );
    }
    Ok(MaskPlane { size, labels })
}
