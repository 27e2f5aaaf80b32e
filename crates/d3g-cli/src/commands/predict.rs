//! `d3g predict`: run a checkpoint on images; writes per image a JSON, a PNG overlay and a
//! Graphviz DOT file, and prints where each went.

use std::path::PathBuf;

use d3g_data::depth::DepthUnit;

use d3g_infer::predict::{self, PredictConfig};

/// Arguments of `d3g predict`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Model file (.safetensors with its .json card), checkpoint folder or run folder.
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// PNG or JPEG images of any size.
    #[arg(required = true)]
    pub images: Vec<PathBuf>,
    /// Output folder (default: the current folder). Outputs are named after each image's
    /// file name without its extension; a run where two images would share outputs, or an
    /// output would replace an input (image, depth map, checkpoint or card), is refused.
    #[arg(long, default_value = ".")]
    pub out_dir: PathBuf,
    /// Minimum detection score of a kept object, in [0, 1].
    #[arg(long, default_value_t = 0.5, value_parser = super::score_threshold)]
    pub score_thresh: f64,
    /// Minimum probability of a drawn and listed dependency edge, in (0, 1].
    #[arg(long, default_value_t = 0.5, value_parser = super::edge_threshold)]
    pub edge_thresh: f64,
    /// Depth map of each image, in the same order (RGB-D models only; required by them): a
    /// single-channel PNG in millimetres, or a 2-d `.npy` / the `depth` array of an `.npz`
    /// in metres, of the image's size; 0 or NaN marks a missing value.
    #[arg(long = "depth", value_name = "FILE")]
    pub depths: Vec<PathBuf>,
    /// Unit of the depth files instead of the format's default (mm, cm or m; MetaGraspNetV2's
    /// own `.npz` views are in cm).
    #[arg(long, value_parser = clap::value_parser!(DepthUnit))]
    pub depth_unit: Option<DepthUnit>,
    /// Where the model runs: cpu, or cuda:N on a CUDA build.
    #[arg(long, default_value = "cpu", value_parser = super::device)]
    pub device: super::DeviceArg,
    /// Print the predictions as JSON (one array) instead of a summary.
    #[arg(long)]
    pub json: bool,
}

/// Runs `d3g predict`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let cfg = PredictConfig {
        checkpoint: args.checkpoint,
        images: args.images,
        out_dir: args.out_dir,
        score_thresh: args.score_thresh,
        edge_thresh: args.edge_thresh,
        depths: args.depths,
        depth_unit: args.depth_unit,
        device: args.device.open()?,
    };
    let results = predict::run(&cfg)?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&results)?);
        return Ok(());
    }
    for r in &results {
        let p = &r.prediction;
        println!(
            "{}: {} objects, {} edges, free now: {:?} → {}, {}, {}",
            p.image,
            p.objects.len(),
            p.edges.len(),
            p.free,
            r.json.display(),
            r.overlay.display(),
            r.dot.display()
        );
    }
    Ok(())
}
