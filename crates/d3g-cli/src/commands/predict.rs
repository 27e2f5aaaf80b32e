//! `d3g predict`: run a checkpoint on images; writes per image a JSON, a PNG overlay and a
//! Graphviz DOT file.

use std::path::PathBuf;

use crate::predict::{self, PredictConfig};

/// Arguments of `d3g predict`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Model file (.safetensors with its .json card), checkpoint folder or run folder.
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// PNG or JPEG images of any size.
    #[arg(required = true)]
    pub images: Vec<PathBuf>,
    /// Output folder (default: the current folder).
    #[arg(long, default_value = ".")]
    pub out_dir: PathBuf,
    /// Minimum detection score of a kept object.
    #[arg(long, default_value_t = 0.5)]
    pub score_thresh: f64,
    /// Minimum probability of a drawn and listed dependency edge.
    #[arg(long, default_value_t = 0.5)]
    pub edge_thresh: f64,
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
