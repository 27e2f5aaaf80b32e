//! The training / evaluation loader: CHW `f32` ImageNet-normalised images resized to a square,
//! boxes in the resized frame, labels and graph; seeded augmentation (horizontal flip with
//! mirrored boxes, brightness, contrast and saturation jitter) that is a pure function of
//! `(index, aug_seed)`. With `depth` on, each sample also carries the view's depth plane
//! ([`crate::depth`]: nearest-neighbour resize, normalised to the view's median, masked
//! where missing), flipped with the image and untouched by the colour jitter. Decoded,
//! resized images (and depth planes) are cached in memory.

use std::sync::{Arc, OnceLock};

use image::RgbImage;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::depth::{self, DepthPlane};
use crate::error::{DataError, Result};
use crate::graph::{self, Graph};
use crate::level::Level;
use crate::manifest::{Manifest, ManifestRecord};
use crate::masks::{self, MaskPlane};
use crate::preprocess::{self, IMAGENET_MEAN, IMAGENET_STD};
use crate::split::Split;

/// Maximum relative change of brightness, contrast and saturation (factors in 1 ± this).
pub const JITTER: f32 = 0.2;

/// Loader settings.
#[derive(Clone, Debug)]
pub struct LoaderConfig {
    /// Side of the square model input.
    pub image_size: u32,
    /// Apply the random flip and colour jitter.
    pub augment: bool,
    /// Keep decoded, resized images in memory (3·S² bytes each; with depth, 5·S² more).
    pub cache: bool,
    /// Also load each view's depth plane from its `.npz` ([`Sample::depth`]).
    pub depth: bool,
    /// Also load each view's instance masks from its `.npz` ([`Sample::masks`]; the R-CNN
    /// baselines' mask head).
    pub masks: bool,
}

/// One model-ready sample.
#[derive(Clone, Debug, PartialEq)]
pub struct Sample {
    /// Record id.
    pub id: String,
    /// Table I level.
    pub level: Level,
    /// `3 × S × S` CHW, ImageNet-normalised.
    pub image: Vec<f32>,
    /// `(S, S)`.
    pub size: (u32, u32),
    /// Pixel `[x1, y1, x2, y2]` in the resized `S × S` frame.
    pub boxes: Vec<[f32; 4]>,
    /// Category ids.
    pub labels: Vec<u32>,
    /// `graph[i][j] = 1`: object i is blocked by object j.
    pub graph: Graph,
    /// The depth plane in the same `S × S` frame (and flip) as `image`, when the loader
    /// reads depth.
    pub depth: Option<DepthPlane>,
    /// The instance masks in the same `S × S` frame (and flip) as `image`, pixel value
    /// `k + 1` for object `k` of `boxes`, when the loader reads masks.
    pub masks: Option<MaskPlane>,
}

impl Sample {
    /// The model input in CHW order: the three image planes, then the normalised depth
    /// plane when the sample has one (`3·S²` or `4·S²` values).
    pub fn input(&self) -> Vec<f32> {
        let mut input = Vec::with_capacity(self.input_channels() * self.image.len() / 3);
        self.extend_input(&mut input);
        input
    }

    /// Appends [`Sample::input`] to `out` (a batch being stacked) without an extra copy.
    pub fn extend_input(&self, out: &mut Vec<f32>) {
        out.extend_from_slice(&self.image);
        if let Some(d) = &self.depth {
            out.extend_from_slice(&d.values);
        }
    }

    /// Planes in [`Sample::input`]: 3 (RGB) or 4 (RGB-D).
    pub fn input_channels(&self) -> usize {
        3 + usize::from(self.depth.is_some())
    }
}

/// Boxes, labels and graph of one record mapped into the model frame.
#[derive(Clone, Debug)]
struct Target {
    boxes: Vec<[f32; 4]>,
    labels: Vec<u32>,
    object_ids: Vec<u32>,
    graph: Graph,
}

/// The samples of one split of a manifest.
pub struct Dataset {
    root: std::path::PathBuf,
    records: Vec<ManifestRecord>,
    targets: Vec<Target>,
    cache: Vec<OnceLock<Arc<RgbImage>>>,
    depth_cache: Vec<OnceLock<Arc<DepthPlane>>>,
    mask_cache: Vec<OnceLock<Arc<MaskPlane>>>,
    config: LoaderConfig,
}

fn frame_of(record: &ManifestRecord) -> [u32; 4] {
    record.crop.unwrap_or([0, 0, record.width, record.height])
}

fn target_of(record: &ManifestRecord, size: u32) -> Target {
    let [x0, y0, w, h] = frame_of(record);
    let (sx, sy) = (size as f32 / w.max(1) as f32, size as f32 / h.max(1) as f32);
    let mapped: Vec<[f32; 4]> = record
        .boxes
        .iter()
        .map(|b| {
            let fx = |x: f32| ((x - x0 as f32) * sx).clamp(0.0, size as f32);
            let fy = |y: f32| ((y - y0 as f32) * sy).clamp(0.0, size as f32);
            [fx(b[0]), fy(b[1]), fx(b[2]), fy(b[3])]
        })
        .collect();
    // Objects cropped away entirely leave the sample and the graph together.
    let keep: Vec<bool> = mapped.iter().map(|b| b[2] > b[0] && b[3] > b[1]).collect();
    Target {
        boxes: mapped
            .iter()
            .zip(&keep)
            .filter(|(_, &k)| k)
            .map(|(b, _)| *b)
            .collect(),
        labels: record
            .labels
            .iter()
            .zip(&keep)
            .filter(|(_, &k)| k)
            .map(|(l, _)| *l)
            .collect(),
        object_ids: record
            .object_ids
            .iter()
            .zip(&keep)
            .filter(|(_, &k)| k)
            .map(|(id, _)| *id)
            .collect(),
        graph: graph::retain(&record.graph, &keep),
    }
}

impl Dataset {
    /// The records of `split`, ready to load at `config.image_size`.
    pub fn new(manifest: &Manifest, split: Split, config: LoaderConfig) -> Result<Dataset> {
        if config.image_size == 0 {
            return Err(DataError::Config {
                problem: "image_size must be at least 1".into(),
            });
        }
        let records: Vec<ManifestRecord> = manifest.split(split).cloned().collect();
        if config.masks {
            if let Some(r) = records.iter().find(|r| !r.domain.has_depth()) {
                return Err(DataError::Config {
                    problem: format!(
                        "instance masks asked for, but record {} is a {} image (boxes only, \
                         no masks); use a preset without a mask head",
                        r.id,
                        r.domain.as_str().to_uppercase()
                    ),
                });
            }
        }
        if config.depth {
            if let Some(r) = records.iter().find(|r| !r.domain.has_depth()) {
                return Err(DataError::Config {
                    problem: format!(
                        "depth input asked for, but record {} is a {} image (RGB only, no \
                         depth map); use an RGB preset",
                        r.id,
                        r.domain.as_str().to_uppercase()
                    ),
                });
            }
        }
        let targets = records
            .iter()
            .map(|r| target_of(r, config.image_size))
            .collect();
        let cache = records.iter().map(|_| OnceLock::new()).collect();
        let depth_cache = records.iter().map(|_| OnceLock::new()).collect();
        let mask_cache = records.iter().map(|_| OnceLock::new()).collect();
        Ok(Dataset {
            root: manifest.root.clone(),
            records,
            targets,
            cache,
            depth_cache,
            mask_cache,
            config,
        })
    }

    /// Number of samples.
    pub fn len(&self) -> usize {
        self.records.len()
    }

    /// Whether there are no samples.
    pub fn is_empty(&self) -> bool {
        self.records.is_empty()
    }

    /// The manifest record behind sample `index`.
    pub fn record(&self, index: usize) -> Option<&ManifestRecord> {
        self.records.get(index)
    }

    fn image(&self, index: usize) -> Result<Arc<RgbImage>> {
        if let Some(img) = self.cache[index].get() {
            return Ok(img.clone());
        }
        let record = &self.records[index];
        let full = preprocess::load_rgb(&self.root.join(&record.rgb_path))?;
        let cropped = match record.crop {
            Some(c) => preprocess::crop(&full, c),
            None => full,
        };
        if cropped.width() == 0 || cropped.height() == 0 {
            return Err(DataError::SizeMismatch {
                path: self.root.join(&record.rgb_path),
                problem: format!(
                    "crop {:?} of record {} lies outside the image",
                    record.crop, record.id
                ),
            });
        }
        let img = Arc::new(preprocess::resize_square(&cropped, self.config.image_size));
        if self.config.cache {
            let _ = self.cache[index].set(img.clone());
        }
        Ok(img)
    }

    fn depth(&self, index: usize) -> Result<Arc<DepthPlane>> {
        if let Some(plane) = self.depth_cache[index].get() {
            return Ok(plane.clone());
        }
        let record = &self.records[index];
        let plane = Arc::new(depth::load_plane(
            &self.root.join(&record.npz_path),
            (record.width, record.height),
            record.crop,
            self.config.image_size,
        )?);
        if self.config.cache {
            let _ = self.depth_cache[index].set(plane.clone());
        }
        Ok(plane)
    }

    fn masks(&self, index: usize) -> Result<Arc<MaskPlane>> {
        if let Some(plane) = self.mask_cache[index].get() {
            return Ok(plane.clone());
        }
        let record = &self.records[index];
        let plane = Arc::new(masks::load_plane(
            &self.root.join(&record.npz_path),
            (record.width, record.height),
            record.crop,
            self.config.image_size,
            &self.targets[index].object_ids,
        )?);
        if self.config.cache {
            let _ = self.mask_cache[index].set(plane.clone());
        }
        Ok(plane)
    }

    /// Sample `index`; with augmentation on, the flip and jitter depend only on
    /// `(index, aug_seed)`, so a resumed run sees the same images.
    pub fn get(&self, index: usize, aug_seed: u64) -> Result<Sample> {
        if index >= self.len() {
            return Err(DataError::Index {
                index,
                len: self.len(),
            });
        }
        let img = self.image(index)?;
        let record = &self.records[index];
        let target = &self.targets[index];
        let s = self.config.image_size;
        let mut boxes = target.boxes.clone();
        let mut depth = match self.config.depth {
            true => Some(DepthPlane::clone(&*self.depth(index)?)),
            false => None,
        };
        let mut masks = match self.config.masks {
            true => Some(MaskPlane::clone(&*self.masks(index)?)),
            false => None,
        };
        let image = if self.config.augment {
            let mut rng = ChaCha8Rng::seed_from_u64(
                aug_seed ^ (index as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15),
            );
            let flip = rng.random_bool(0.5);
            let factors = [0; 3].map(|_| rng.random_range(1.0 - JITTER..=1.0 + JITTER));
            if flip {
                for b in &mut boxes {
                    *b = [s as f32 - b[2], b[1], s as f32 - b[0], b[3]];
                }
                if let Some(d) = &mut depth {
                    depth::flip_horizontal(&mut d.values, s as usize);
                    depth::flip_horizontal(&mut d.valid, s as usize);
                }
                if let Some(m) = &mut masks {
                    depth::flip_horizontal(&mut m.labels, s as usize);
                }
            }
            augment(&img, flip, factors)
        } else {
            preprocess::normalize(&img)
        };
        Ok(Sample {
            id: record.id.clone(),
            level: record.level,
            image,
            size: (s, s),
            boxes,
            labels: target.labels.clone(),
            graph: target.graph.clone(),
            depth,
            masks,
        })
    }
}

/// Flip (optional), then brightness, contrast, saturation factors; output CHW normalised.
fn augment(img: &RgbImage, flip: bool, [brightness, contrast, saturation]: [f32; 3]) -> Vec<f32> {
    let (w, h) = img.dimensions();
    let plane = (w * h) as usize;
    let gray = |p: [f32; 3]| 0.299 * p[0] + 0.587 * p[1] + 0.114 * p[2];
    let mut px: Vec<[f32; 3]> = img
        .pixels()
        .map(|p| p.0.map(|v| f32::from(v) / 255.0 * brightness))
        .collect();
    let mean = px.iter().map(|&p| gray(p)).sum::<f32>() / plane.max(1) as f32;
    let mut out = vec![0.0f32; 3 * plane];
    for (i, p) in px.iter_mut().enumerate() {
        let c = p.map(|v| ((v - mean) * contrast + mean).clamp(0.0, 1.0));
        let g = gray(c);
        let sat = c.map(|v| ((v - g) * saturation + g).clamp(0.0, 1.0));
        let (x, y) = (i as u32 % w, i as u32 / w);
        let dst = if flip {
            (y * w + (w - 1 - x)) as usize
        } else {
            i
        };
        for ch in 0..3 {
            out[ch * plane + dst] = (sat[ch] - IMAGENET_MEAN[ch]) / IMAGENET_STD[ch];
        }
    }
    out
}
