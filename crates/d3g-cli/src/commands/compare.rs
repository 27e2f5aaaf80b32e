//! `d3g compare`: several trained models side by side, as the paper's Table III.
//!
//! Each argument is a run folder of `d3g train` (its `report.json`, with the preset,
//! detector and input from `config.json` and the steps and training time from
//! `metrics.jsonl`) or a report written by `d3g eval --json`. The models must have been
//! scored the same way on the same data (`d3g_report::Comparison::new` says what differs).
//! The tables go to stdout as Markdown; `--markdown`, `--csv` and `--plots` write them to
//! files, each checked against every input first.

use std::path::PathBuf;

use anyhow::Result;
use d3g_fsio::{check_outputs, NamedPath};
use d3g_report::{Comparison, ScoredModel, CHART_FILE};

/// Arguments of `d3g compare`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Run folders or report files (`d3g eval --json`), one per model, in row order.
    #[arg(required = true, value_name = "RUN_OR_REPORT")]
    pub models: Vec<PathBuf>,
    /// Row names, one per model in order (default: each run's preset, else its folder or
    /// file name).
    #[arg(long = "name", value_name = "NAME")]
    pub names: Vec<String>,
    /// Also write the tables as Markdown to this file.
    #[arg(long, value_name = "FILE.md")]
    pub markdown: Option<PathBuf>,
    /// Also write every metric of every model as CSV (one row per model, raw fractions).
    #[arg(long, value_name = "FILE.csv")]
    pub csv: Option<PathBuf>,
    /// Also draw mAP@50 and AP_rel per level as DIR/comparison.png.
    #[arg(long, value_name = "DIR")]
    pub plots: Option<PathBuf>,
}

/// Runs `d3g compare`.
pub fn run(args: Args) -> Result<()> {
    let models = args
        .models
        .iter()
        .map(|p| ScoredModel::load(p))
        .collect::<Result<Vec<_>, _>>()?;
    let mut comparison = Comparison::new(models)?;
    if !args.names.is_empty() {
        comparison = comparison.with_names(&args.names)?;
    }
    let mut outputs = Vec::new();
    if let Some(p) = &args.markdown {
        outputs.push(NamedPath::new("--markdown table", p));
    }
    if let Some(p) = &args.csv {
        outputs.push(NamedPath::new("--csv table", p));
    }
    if let Some(dir) = &args.plots {
        outputs.push(NamedPath::new("--plots chart", dir.join(CHART_FILE)));
    }
    let inputs: Vec<NamedPath> = comparison
        .input_files()
        .into_iter()
        .map(|p| NamedPath::new("compared results", p))
        .collect();
    check_outputs(&outputs, &inputs)?;

    print!("{}", comparison.to_markdown());
    if let Some(p) = &args.markdown {
        comparison.write_markdown(p)?;
    }
    if let Some(p) = &args.csv {
        comparison.write_csv(p)?;
    }
    if let Some(dir) = &args.plots {
        let path = comparison.write_plots(dir)?;
        eprintln!("wrote {}", path.display());
    }
    Ok(())
}
