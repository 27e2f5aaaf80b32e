//! `d3g predict`: a checkpoint on arbitrary images → per image a JSON (boxes, labels with
//! category names, scores, edge probabilities), a PNG overlay and a Graphviz DOT file.
//!
//! Images of any size are resized (stretched) to the model input and boxes are mapped back
//! to the image's pixels. Edge probabilities follow the project convention:
//! `edge_probs[i][j]` = P(object i is blocked by object j), objects indexed as in `objects`.

use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use d3g_data::depth::{self, DepthPlane, DepthUnit};
use d3g_data::preprocess;
use d3g_model::d3g::{postprocess, D3g, ForwardOptions};
use d3g_model::model_files::{card_path, load_model_on, resolve_model, ModelFiles};
use image::RgbImage;
use serde::Serialize;

use crate::error::{InferError, Result};
use crate::fsio::{write_bytes_atomic, write_json_atomic};
use crate::outputs::{check_outputs as refuse_clashes, resolved_path, NamedPath};
use crate::render;

pub use d3g_plan::{PredictedObject, PredictionFile};

/// Runs `model` on one image (with its depth plane for an RGB-D model, in the model frame:
/// [`d3g_data::depth::plane_of`]) and keeps objects scoring at least `score_thresh`.
pub fn predict_image(
    model: &D3g,
    img: &RgbImage,
    depth: Option<&DepthPlane>,
    image_name: &str,
    score_thresh: f64,
    edge_thresh: f64,
) -> Result<PredictionFile> {
    let size = model.config().detr.image_size;
    let channels = model.config().input_channels();
    let (mut pixels, _, _) = preprocess::to_model_input(img, size as u32);
    match (channels, depth) {
        (3, None) => {}
        (4, Some(d)) if d.values.len() == size * size => pixels.extend_from_slice(&d.values),
        (4, Some(d)) => {
            return Err(InferError::input(
                image_name,
                format!(
                    "the depth plane has {} values, the model takes {size}×{size}",
                    d.values.len()
                ),
            ))
        }
        (4, None) => {
            return Err(InferError::input(
                image_name,
                "the model takes RGB-D input; give its depth map with --depth",
            ))
        }
        (_, Some(_)) => {
            return Err(InferError::input(
                image_name,
                "the model takes RGB input only; leave out --depth",
            ))
        }
        (c, None) => {
            return Err(InferError::input(
                image_name,
                format!("the model takes {c} input planes"),
            ))
        }
    }
    let input = Tensor::from_vec(pixels, (1, channels, size, size), model.device())?;
    let out = model.forward(&input, ForwardOptions::inference())?;
    let (w, h) = img.dimensions();
    let det = postprocess(&out, 0, w as f64, h as f64)?;
    let mut keep: Vec<usize> = (0..det.scores.len())
        .filter(|&q| det.scores[q] >= score_thresh)
        .collect();
    keep.sort_by(|&a, &b| det.scores[b].total_cmp(&det.scores[a]).then(a.cmp(&b)));
    let clamp = |b: [f64; 4]| {
        [
            b[0].clamp(0.0, w as f64),
            b[1].clamp(0.0, h as f64),
            b[2].clamp(0.0, w as f64),
            b[3].clamp(0.0, h as f64),
        ]
    };
    let objects = keep
        .iter()
        .map(|&q| PredictedObject {
            bbox: clamp(det.boxes[q]),
            label: det.labels[q],
            category: d3g_data::categories::name(det.labels[q])
                .unwrap_or("unknown")
                .to_string(),
            score: det.scores[q],
        })
        .collect();
    let edge_probs: Vec<Vec<f64>> = keep
        .iter()
        .map(|&qi| {
            keep.iter()
                .map(|&qj| {
                    if qi == qj || det.blocked_by.is_empty() {
                        0.0
                    } else {
                        det.blocked_by[qi][qj]
                    }
                })
                .collect()
        })
        .collect();
    Ok(assemble(
        image_name,
        (w, h),
        score_thresh,
        edge_thresh,
        objects,
        edge_probs,
    ))
}

pub use d3g_plan::assemble;

/// Settings of `d3g predict`.
#[derive(Debug, Clone)]
pub struct PredictConfig {
    /// Model file, checkpoint folder or run folder.
    pub checkpoint: PathBuf,
    /// Input images (PNG / JPEG).
    pub images: Vec<PathBuf>,
    /// Where the outputs go.
    pub out_dir: PathBuf,
    /// Minimum object score.
    pub score_thresh: f64,
    /// Minimum edge probability drawn and listed.
    pub edge_thresh: f64,
    /// One depth map per image, in order, for an RGB-D model (empty for an RGB one).
    pub depths: Vec<PathBuf>,
    /// The unit of the depth files (`None`: by extension, [`DepthUnit::default_for`]).
    pub depth_unit: Option<DepthUnit>,
    /// Where the model runs.
    pub device: Device,
}

/// The files written for one image.
#[derive(Debug, Clone, Serialize)]
pub struct PredictedImage {
    /// The prediction JSON.
    pub json: PathBuf,
    /// The PNG overlay.
    pub overlay: PathBuf,
    /// The Graphviz DOT.
    pub dot: PathBuf,
    /// The prediction itself.
    pub prediction: PredictionFile,
}

/// The files written for one image in `out_dir`, named after its file stem:
/// `(<stem>.json, <stem>.overlay.png, <stem>.dot)`.
pub fn output_paths(out_dir: &Path, image: &Path) -> (PathBuf, PathBuf, PathBuf) {
    let stem = image
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| "image".into());
    (
        out_dir.join(format!("{stem}.json")),
        out_dir.join(format!("{stem}.overlay.png")),
        out_dir.join(format!("{stem}.dot")),
    )
}

/// Refuses a run whose outputs would collide: two images whose outputs are the same files
/// (outputs are named after the file stem, so `a/x.png` and `b/x.jpg` clash), or an output
/// that would replace an input (an image, a depth map, the model file or its card).
pub fn check_outputs(cfg: &PredictConfig, files: &ModelFiles) -> Result<()> {
    let planned: Vec<(PathBuf, PathBuf, PathBuf)> = cfg
        .images
        .iter()
        .map(|image| output_paths(&cfg.out_dir, image))
        .collect();
    let keys: Vec<PathBuf> = planned
        .iter()
        .map(|(json, _, _)| resolved_path(json))
        .collect();
    for (k, key) in keys.iter().enumerate() {
        if let Some(j) = (0..k).find(|&j| keys[j] == *key) {
            let (json, overlay, dot) = &planned[k];
            return Err(InferError::OutputClash(format!(
                "images {} and {} would write the same outputs {}, {} and {} (outputs are \
                 named after the image's file name without its extension); rename one, or \
                 predict them into different --out-dir folders",
                cfg.images[j].display(),
                cfg.images[k].display(),
                json.display(),
                overlay.display(),
                dot.display()
            )));
        }
    }
    let mut outputs = Vec::with_capacity(3 * planned.len());
    for (image, (json, overlay, dot)) in cfg.images.iter().zip(planned) {
        let of = |what: &str| format!("{what} of {}", image.display());
        outputs.push(NamedPath::new(of("prediction JSON"), json));
        outputs.push(NamedPath::new(of("overlay"), overlay));
        outputs.push(NamedPath::new(of("DOT graph"), dot));
    }
    let mut inputs: Vec<NamedPath> = cfg
        .images
        .iter()
        .map(|p| NamedPath::new("input image", p))
        .chain(cfg.depths.iter().map(|p| NamedPath::new("depth map", p)))
        .collect();
    inputs.push(NamedPath::new("checkpoint weights", &files.weights));
    inputs.push(NamedPath::new("model card", card_path(&files.weights)));
    Ok(refuse_clashes(&outputs, &inputs)?)
}

/// Loads the checkpoint once and predicts every image. A run whose outputs would collide
/// with each other or with an input is refused before anything is written
/// ([`check_outputs`]).
pub fn run(cfg: &PredictConfig) -> Result<Vec<PredictedImage>> {
    let files = resolve_model(&cfg.checkpoint)?;
    check_outputs(cfg, &files)?;
    let (model, _) = load_model_on(&files, &cfg.device)?;
    std::fs::create_dir_all(&cfg.out_dir)
        .map_err(|e| InferError::io("creating", &cfg.out_dir, e))?;
    let rgbd = model.config().input_channels() == 4;
    match (rgbd, cfg.depths.len()) {
        (false, 0) => {}
        (false, _) => {
            return Err(InferError::input(
                files.weights.display().to_string(),
                "the model takes RGB input only; leave out --depth",
            ))
        }
        (true, n) if n != cfg.images.len() => {
            return Err(InferError::input(
                files.weights.display().to_string(),
                format!(
                    "the model takes RGB-D input: give one --depth per image ({} images, {n} \
                     depth maps)",
                    cfg.images.len()
                ),
            ))
        }
        (true, _) => {}
    }
    let size = model.config().detr.image_size as u32;
    let mut out = Vec::with_capacity(cfg.images.len());
    for (i, path) in cfg.images.iter().enumerate() {
        let img = preprocess::load_rgb(path)?;
        let depth = match cfg.depths.get(i) {
            Some(dpath) => {
                let unit = cfg
                    .depth_unit
                    .unwrap_or_else(|| DepthUnit::default_for(dpath));
                // Its size is compared with the image's from its header, before its values
                // are read.
                let cm = depth::load_file_for(dpath, unit, path, img.dimensions())?;
                Some(depth::plane_of(&cm, size))
            }
            None => None,
        };
        let prediction = predict_image(
            &model,
            &img,
            depth.as_ref(),
            &path.display().to_string(),
            cfg.score_thresh,
            cfg.edge_thresh,
        )?;
        let (json, overlay, dot) = output_paths(&cfg.out_dir, path);
        write_json_atomic(&json, &prediction)?;
        let picture = render::overlay(&img, &prediction);
        let mut png = std::io::Cursor::new(Vec::new());
        picture
            .write_to(&mut png, image::ImageFormat::Png)
            .map_err(|source| InferError::Image {
                path: overlay.clone(),
                source,
            })?;
        write_bytes_atomic(&overlay, png.get_ref())?;
        write_bytes_atomic(&dot, render::dot(&prediction).as_bytes())?;
        out.push(PredictedImage {
            json,
            overlay,
            dot,
            prediction,
        });
    }
    Ok(out)
}
