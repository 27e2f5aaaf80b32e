//! `d3g eval`: score predictions with the D3G metrics (COCO mAP, VOC mAP, AP_rel, phrase
//! AP, R@50, OR, OP, IA), per subset and overall, under the `d3g` or `clean` protocol.
//!
//! Mode `--input PREDS.jsonl` scores a file in the interchange format (docs/metrics.md).
//! Mode `--checkpoint CKPT --data MANIFEST [--split test]` runs a model over a manifest
//! split first (batched), writes its predictions as interchange JSONL with each sample's
//! level as `subset`, and scores them (the paper's Table III layout), plus ms per image.
//! Each mode is one function returning a `Report`; `run` prints and saves it.

use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{bail, Result};
use d3g_data::split::Split;
use d3g_metrics::{evaluate_jsonl, EvalConfig, Protocol, Report};

use d3g_infer::evaluate::{self, EvalOptions, EvalRunConfig};
use d3g_infer::fsio::write_json_atomic;
use d3g_infer::outputs::{check_outputs, NamedPath};

use crate::progress::Terminal;

/// Arguments of `d3g eval`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Predictions in the interchange JSON Lines format (one image per line, optional
    /// "subset"); see docs/metrics.md.
    #[arg(
        long,
        value_name = "PREDS.jsonl",
        conflicts_with_all = ["checkpoint", "data", "split", "predictions", "batch_size", "limit", "device"]
    )]
    pub input: Option<PathBuf>,
    /// Model to run instead: a weights file (.safetensors with its .json card), a
    /// checkpoint folder or a run folder (its best, else latest, checkpoint).
    #[arg(long, value_name = "CKPT", requires = "data")]
    pub checkpoint: Option<PathBuf>,
    /// Manifest (from `d3g data build`) whose split the model is run on.
    #[arg(long, value_name = "MANIFEST", requires = "checkpoint")]
    pub data: Option<PathBuf>,
    /// Split of the manifest: train, val, test or real.
    #[arg(long, default_value = "test", value_parser = parse_split)]
    pub split: Split,
    /// Where to write the model's predictions (interchange JSONL); default:
    /// predictions-<split>.jsonl next to the manifest. Refused where it would replace an
    /// input (the checkpoint, its card, the manifest or a sample file).
    #[arg(long, value_name = "PREDS.jsonl")]
    pub predictions: Option<PathBuf>,
    /// Images per forward pass (checkpoint mode).
    #[arg(long, default_value_t = 16, value_parser = super::batch_size)]
    pub batch_size: usize,
    /// Evaluate only the first N samples of the split (checkpoint mode; N ≥ 1).
    #[arg(long, value_name = "N", value_parser = super::sample_limit)]
    pub limit: Option<usize>,
    /// Where the model runs (checkpoint mode): cpu, or cuda:N on a CUDA build.
    #[arg(long, default_value = "cpu", value_parser = super::device)]
    pub device: super::DeviceArg,
    /// Metric protocol: "d3g" (the released D3G evaluation, quirks included; numbers
    /// compare with the paper) or "clean" (its defects fixed).
    #[arg(long, default_value = "d3g", value_parser = parse_protocol)]
    pub protocol: Protocol,
    /// OR/OP/IA keep the predictions whose score is strictly above this.
    #[arg(long, default_value_t = 0.5, value_name = "S", value_parser = super::score_threshold)]
    pub score_thresh: f64,
    /// Replace every label by 0 before scoring (class-agnostic, as the paper's real test set).
    #[arg(long)]
    pub classless: bool,
    /// Clean protocol only: rank relation triplets by s_i·s_j·p_ij instead of s_i·s_j.
    #[arg(long)]
    pub rank_by_edge_prob: bool,
    /// Also write the full report (per class AP, AP_rel PR curve, notes) as JSON (refused
    /// where it would replace an input or the predictions).
    #[arg(long, value_name = "REPORT.json")]
    pub json: Option<PathBuf>,
}

fn parse_protocol(s: &str) -> Result<Protocol, String> {
    s.parse::<Protocol>().map_err(|e| e.to_string())
}

fn parse_split(s: &str) -> Result<Split, String> {
    s.parse::<Split>()
}

/// Runs `d3g eval`.
pub fn run(args: Args) -> Result<()> {
    let cfg = eval_config(&args);
    let report = match (&args.input, &args.checkpoint, &args.data) {
        (Some(input), _, _) => {
            if let Some(json) = &args.json {
                check_outputs(
                    &[NamedPath::new("--json report", json)],
                    &[NamedPath::new("--input predictions", input)],
                )?;
            }
            score_file(input, &cfg)?
        }
        (None, Some(checkpoint), Some(data)) => score_checkpoint(&args, checkpoint, data, cfg)?,
        _ => bail!(
            "nothing to evaluate: pass --input PREDS.jsonl (interchange JSON Lines, see \
             docs/metrics.md) or --checkpoint CKPT --data MANIFEST"
        ),
    };
    let mut out = std::io::stdout().lock();
    out.write_all(report.to_table().as_bytes())?;
    out.flush()?;
    if let Some(path) = &args.json {
        write_json_atomic(path, &report)?;
        eprintln!("wrote {}", path.display());
    }
    Ok(())
}

/// The metric settings the arguments ask for (validated when scoring starts).
pub fn eval_config(args: &Args) -> EvalConfig {
    let mut cfg = EvalConfig::new(args.protocol);
    cfg.score_thresh = args.score_thresh;
    cfg.classless = args.classless;
    cfg.rank_by_edge_prob = args.rank_by_edge_prob;
    cfg
}

/// Mode `--input`: scores an interchange JSONL file (errors name the file, line and field).
pub fn score_file(input: &Path, cfg: &EvalConfig) -> Result<Report> {
    Ok(evaluate_jsonl(input, cfg)?)
}

/// Mode `--checkpoint/--data`: runs the model over the split, writes the predictions JSONL
/// and scores it; prints where the predictions went and the inference time per image.
pub fn score_checkpoint(
    args: &Args,
    checkpoint: &Path,
    data: &Path,
    metrics: EvalConfig,
) -> Result<Report> {
    let predictions = args.predictions.clone().unwrap_or_else(|| {
        data.with_file_name(format!("predictions-{}.jsonl", args.split.as_str()))
    });
    let run = evaluate::run(
        &EvalRunConfig {
            checkpoint: checkpoint.to_path_buf(),
            data: data.to_path_buf(),
            split: args.split,
            predictions: Some(predictions.clone()),
            report: args.json.clone(),
            options: EvalOptions {
                batch_size: args.batch_size.max(1),
                limit: args.limit,
                metrics,
            },
            device: args.device.open()?,
        },
        &Terminal::stderr(),
    )?;
    eprintln!(
        "{} images of split {}: {:.1} ms per image; predictions in {}",
        run.images,
        args.split.as_str(),
        run.ms_per_image,
        predictions.display()
    );
    Ok(run.report)
}
