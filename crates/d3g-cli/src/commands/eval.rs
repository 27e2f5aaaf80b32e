//! `d3g eval`: score predictions with the D3G metrics (COCO mAP, VOC mAP, AP_rel, phrase
//! AP, R@50, OR, OP, IA), per subset and overall, under the `d3g` or `clean` protocol.
//!
//! Mode `--input PREDS.jsonl` scores a file in the interchange format (docs/metrics.md).
//! Mode `--coco-gt --coco-dt --relations` scores COCO ground truth and results with a
//! relation file beside them ("COCO formats" in docs/metrics.md); with either of these
//! two modes, `--export-coco DIR` also writes the scored records as those three files.
//! Mode `--checkpoint CKPT --data MANIFEST [--split test]` runs a model over a manifest
//! split first (batched), writes its predictions as interchange JSONL with each sample's
//! level as `subset`, and scores them (the paper's Table III layout), plus ms per image.
//! Each mode is one function returning a `Report`; `run` prints and saves it.

use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use d3g_data::split::Split;
use d3g_metrics::coco_format::{self, CocoExport, ANNOTATIONS_FILE, RELATIONS_FILE, RESULTS_FILE};
use d3g_metrics::{
    evaluate_jsonl, evaluate_jsonl_with, EvalConfig, Evaluator, ImageRecord, Protocol, Report,
};

use d3g_infer::evaluate::{self, EvalOptions, EvalRunConfig};
use d3g_infer::fsio::{write_bytes_atomic, write_json_atomic};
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
        conflicts_with_all = [
            "checkpoint", "data", "split", "predictions", "batch_size", "limit", "coco_gt",
            "device"
        ]
    )]
    pub input: Option<PathBuf>,
    /// COCO ground truth to score instead (`images`, `annotations`, `categories`), with
    /// --coco-dt and --relations; see "COCO formats" in docs/metrics.md.
    #[arg(
        long,
        value_name = "ANNOTATIONS.json",
        requires_all = ["coco_dt", "relations"],
        conflicts_with_all = [
            "checkpoint", "data", "split", "predictions", "batch_size", "limit", "device"
        ]
    )]
    pub coco_gt: Option<PathBuf>,
    /// COCO results file of the detections to score (a JSON array of {image_id,
    /// category_id, bbox, score}); an image's detections are taken in file order.
    #[arg(long, value_name = "RESULTS.json", requires_all = ["coco_gt", "relations"])]
    pub coco_dt: Option<PathBuf>,
    /// Relation file beside --coco-gt and --coco-dt: per image, the GT graph over its
    /// annotation ids and the predicted edge probabilities over its detections.
    #[arg(long, value_name = "RELATIONS.json", requires_all = ["coco_gt", "coco_dt"])]
    pub relations: Option<PathBuf>,
    /// Also write the scored records as DIR/annotations.json (COCO ground truth),
    /// DIR/results.json (COCO results) and DIR/relations.json (with --input or the COCO
    /// inputs; refused where a file would replace an input).
    #[arg(long, value_name = "DIR", conflicts_with = "checkpoint")]
    pub export_coco: Option<PathBuf>,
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
    /// Also draw the report into DIR (created if missing), as PNG and SVG: the AP_rel and
    /// mAP@50 precision–recall curves of each group and the per-class AP (docs/metrics.md,
    /// "Plots"); refused where a picture would replace an input or another output.
    #[arg(long, value_name = "DIR")]
    pub plots: Option<PathBuf>,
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
    let coco_inputs = match (&args.coco_gt, &args.coco_dt, &args.relations) {
        (Some(gt), Some(dt), Some(rel)) => Some([gt, dt, rel]),
        _ => None,
    };
    let (report, export) = match (&args.input, coco_inputs, &args.checkpoint, &args.data) {
        (Some(input), _, _, _) => {
            check_file_outputs(&args, &[NamedPath::new("--input predictions", input)])?;
            // One pass over the input, which may be a pipe: the export is built from the
            // very records that are scored.
            let mut export = args.export_coco.as_ref().map(|_| CocoExport::default());
            let report = evaluate_jsonl_with(input, &cfg, |record| {
                if let Some(export) = &mut export {
                    export.push(record);
                }
            })?;
            (report, export)
        }
        (None, Some([gt, dt, rel]), _, _) => {
            let inputs = [
                NamedPath::new("--coco-gt ground truth", gt),
                NamedPath::new("--coco-dt results", dt),
                NamedPath::new("--relations relations", rel),
            ];
            check_file_outputs(&args, &inputs)?;
            let (report, records) = score_coco(gt, dt, rel, &cfg)?;
            let export = args
                .export_coco
                .as_ref()
                .map(|_| coco_format::to_coco(&records));
            (report, export)
        }
        (None, None, Some(checkpoint), Some(data)) => {
            (score_checkpoint(&args, checkpoint, data, cfg)?, None)
        }
        _ => bail!(
            "nothing to evaluate: pass --input PREDS.jsonl (interchange JSON Lines, see \
             docs/metrics.md), --coco-gt ANNOTATIONS.json --coco-dt RESULTS.json --relations \
             RELATIONS.json, or --checkpoint CKPT --data MANIFEST"
        ),
    };
    let mut out = std::io::stdout().lock();
    out.write_all(report.to_table().as_bytes())?;
    out.flush()?;
    if let Some(path) = &args.json {
        write_json_atomic(path, &report)?;
        eprintln!("wrote {}", path.display());
    }
    if let (Some(dir), Some(export)) = (&args.export_coco, &export) {
        write_coco(dir, export)?;
        eprintln!(
            "wrote {ANNOTATIONS_FILE}, {RESULTS_FILE} and {RELATIONS_FILE} in {}",
            dir.display()
        );
    }
    if let Some(dir) = &args.plots {
        let written = d3g_plots::write_eval_plots(&report, dir)?;
        eprintln!("wrote {} plots in {}", written.len(), dir.display());
    }
    Ok(())
}

/// The files `--export-coco DIR` writes: DIR/annotations.json, DIR/results.json and
/// DIR/relations.json.
pub fn coco_export_paths(dir: &Path) -> [PathBuf; 3] {
    [ANNOTATIONS_FILE, RESULTS_FILE, RELATIONS_FILE].map(|name| dir.join(name))
}

/// The pictures `--plots DIR` writes, as outputs to check.
fn plot_outputs(args: &Args) -> Vec<NamedPath> {
    args.plots
        .iter()
        .flat_map(|dir| d3g_plots::eval_plot_paths(dir))
        .map(|path| NamedPath::new("--plots picture", path))
        .collect()
}

/// Refuses a `--json` report, an `--export-coco` file or a `--plots` picture that would
/// replace one of `inputs` or another output, before anything is read.
fn check_file_outputs(args: &Args, inputs: &[NamedPath]) -> Result<()> {
    let mut outputs = Vec::new();
    if let Some(json) = &args.json {
        outputs.push(NamedPath::new("--json report", json));
    }
    if let Some(dir) = &args.export_coco {
        for path in coco_export_paths(dir) {
            outputs.push(NamedPath::new("--export-coco file", path));
        }
    }
    outputs.extend(plot_outputs(args));
    Ok(check_outputs(&outputs, inputs)?)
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

/// Mode `--coco-gt/--coco-dt/--relations`: reads the three files into records (errors name
/// the file and the entry) and scores them; the records are kept for `--export-coco`.
pub fn score_coco(
    gt: &Path,
    dt: &Path,
    relations: &Path,
    cfg: &EvalConfig,
) -> Result<(Report, Vec<ImageRecord>)> {
    let records = coco_format::read_coco(gt, dt, relations)?;
    let mut evaluator = Evaluator::new(cfg.clone());
    for record in &records {
        evaluator.add(record)?;
    }
    Ok((evaluator.finish()?, records))
}

/// Writes the three files of `export` into `dir` (created if missing), each as one line of
/// compact JSON through a temporary file renamed into place.
fn write_coco(dir: &Path, export: &CocoExport) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let [annotations, results, relations] = coco_export_paths(dir);
    for (path, json) in [
        (annotations, serde_json::to_vec(&export.annotations)?),
        (results, serde_json::to_vec(&export.results)?),
        (relations, serde_json::to_vec(&export.relations)?),
    ] {
        let mut bytes = json;
        bytes.push(b'\n');
        write_bytes_atomic(&path, &bytes)?;
    }
    Ok(())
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
            other_outputs: plot_outputs(args),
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
