//! `d3g plan`: grasp decisions from a prediction JSON of `d3g predict`.
//!
//! The plan comes from the file's `edge_probs`; when its stored `edges` / `free` lists
//! contradict them, a warning naming the file goes to stderr.

use std::path::PathBuf;

use anyhow::Context;

use d3g_plan::{
    plan_prediction, render_text, stored_list_disagreements, PlanConfig, PredictionFile,
};

/// Arguments of `d3g plan`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// A prediction JSON written by `d3g predict`.
    #[arg(long)]
    pub prediction: PathBuf,
    /// Object id (as numbered in the prediction and overlay) to free.
    #[arg(long)]
    pub target: Option<usize>,
    /// Ignore objects scoring below this (default: the prediction's own threshold).
    #[arg(long, value_parser = super::score_threshold)]
    pub score_thresh: Option<f64>,
    /// Ignore edges below this probability, in (0, 1] (default: the prediction's own
    /// threshold).
    #[arg(long, value_parser = super::edge_threshold)]
    pub edge_thresh: Option<f64>,
    /// Print the plan as JSON.
    #[arg(long)]
    pub json: bool,
}

/// Runs `d3g plan`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let pred = PredictionFile::load(&args.prediction)?;
    let cfg = PlanConfig {
        score_thresh: args.score_thresh.unwrap_or(pred.score_thresh),
        edge_thresh: args.edge_thresh.unwrap_or(pred.edge_thresh),
    };
    let plan = plan_prediction(&pred, &cfg, args.target)
        .with_context(|| format!("planning on {}", args.prediction.display()))?;
    let disagreements = stored_list_disagreements(&pred);
    if !disagreements.is_empty() {
        const SHOWN: usize = 5;
        let more = match disagreements.len().saturating_sub(SHOWN) {
            0 => String::new(),
            k => format!("; and {k} more"),
        };
        eprintln!(
            "d3g: warning: {}: the stored edges / free lists contradict edge_probs at the file's edge_thresh {}; planning on edge_probs: {}{more}",
            args.prediction.display(),
            pred.edge_thresh,
            disagreements[..disagreements.len().min(SHOWN)].join("; ")
        );
    }
    if args.json {
        println!("{}", serde_json::to_string_pretty(&plan)?);
    } else {
        let name = |i: usize| format!("#{i} {}", pred.objects[i].category);
        print!("{}", render_text(&plan, &name));
    }
    Ok(())
}
