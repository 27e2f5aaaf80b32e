//! `d3g eval`: score predictions with the D3G metrics (COCO mAP, VOC mAP, AP_rel, phrase
//! AP, R@50, OR, OP, IA), per subset and overall, under the `d3g` or `clean` protocol.
//!
//! Mode `--input PREDS.jsonl` scores a file in the interchange format (docs/metrics.md).
//! Each mode is one function returning a `Report`; `run` prints and saves it.

use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use d3g_metrics::{evaluate_jsonl, EvalConfig, Protocol, Report};

/// Arguments of `d3g eval`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Predictions in the interchange JSON Lines format (one image per line, optional
    /// "subset"); see docs/metrics.md.
    #[arg(long, value_name = "PREDS.jsonl")]
    pub input: Option<PathBuf>,
    /// Metric protocol: "d3g" (the released D3G evaluation, quirks included; numbers
    /// compare with the paper) or "clean" (its defects fixed).
    #[arg(long, default_value = "d3g", value_parser = parse_protocol)]
    pub protocol: Protocol,
    /// OR/OP/IA keep the predictions whose score is strictly above this.
    #[arg(long, default_value_t = 0.5, value_name = "S")]
    pub score_thresh: f64,
    /// Replace every label by 0 before scoring (class-agnostic, as the paper's real test set).
    #[arg(long)]
    pub classless: bool,
    /// Clean protocol only: rank relation triplets by s_i·s_j·p_ij instead of s_i·s_j.
    #[arg(long)]
    pub rank_by_edge_prob: bool,
    /// Also write the full report (per class AP, AP_rel PR curve, notes) as JSON.
    #[arg(long, value_name = "REPORT.json")]
    pub json: Option<PathBuf>,
}

fn parse_protocol(s: &str) -> Result<Protocol, String> {
    s.parse::<Protocol>().map_err(|e| e.to_string())
}

/// Runs `d3g eval`.
pub fn run(args: Args) -> Result<()> {
    let cfg = eval_config(&args);
    let report = match &args.input {
        Some(input) => score_file(input, &cfg)?,
        None => bail!(
            "nothing to evaluate: pass --input PREDS.jsonl (interchange JSON Lines, see docs/metrics.md)"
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

/// Writes `report` as pretty JSON to `path.tmp`, syncs it and renames it onto `path`.
fn write_json_atomic(path: &Path, report: &Report) -> Result<()> {
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(".tmp");
    let tmp = PathBuf::from(tmp);
    let write = || -> std::io::Result<()> {
        let mut f = File::create(&tmp)?;
        serde_json::to_writer_pretty(&mut f, report)?;
        f.write_all(b"\n")?;
        f.sync_all()
    };
    write().with_context(|| format!("cannot write {}", tmp.display()))?;
    std::fs::rename(&tmp, path)
        .with_context(|| format!("cannot rename {} to {}", tmp.display(), path.display()))
}
