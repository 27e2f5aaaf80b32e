//! `d3g data`: build, inspect and synthesise D3GD / MetaGraspNetV2 data, and build VMRD
//! manifests. Parsing and printing only; the work is in `d3g_data`.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};

use anyhow::Context;
use d3g_data::{
    build, error, format, graph, order, synth, GraphStats, Level, Manifest, Progress, Summary,
    SynthConfig,
};

use crate::progress::Terminal;

/// Arguments of `d3g data`.
#[derive(Debug, clap::Args)]
pub struct Args {
    #[command(subcommand)]
    command: Command,
}

/// The layout `d3g data build` reads.
#[derive(Debug, Clone, Copy, clap::ValueEnum)]
enum Format {
    /// MetaGraspNetV2: dataset_sim/ and dataset_real/.
    Metagraspnet,
    /// VMRD: JPEGImages/, Annotations/ and ImageSets/Main/{trainval,test}.txt.
    Vmrd,
}

impl From<Format> for format::Format {
    fn from(f: Format) -> Self {
        match f {
            Format::Metagraspnet => format::Format::MetaGraspNet,
            Format::Vmrd => format::Format::Vmrd,
        }
    }
}

#[derive(Debug, clap::Subcommand)]
enum Command {
    /// Scan a dataset root (MetaGraspNetV2's dataset_sim/ and dataset_real/, or a VMRD tree
    /// with --format vmrd) and write the manifest.
    Build {
        /// Dataset root (holds dataset_sim/ and/or dataset_real/; for VMRD, JPEGImages/,
        /// Annotations/ and ImageSets/).
        #[arg(long)]
        root: PathBuf,
        /// Layout of the root.
        #[arg(long, value_enum, default_value_t = Format::Metagraspnet)]
        format: Format,
        /// Manifest to write; the skipped-sample report goes to <out>.skipped.json.
        #[arg(long)]
        out: PathBuf,
        /// Seed of the 80:10:10 scene split (VMRD: of the validation tenth of trainval).
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Rebuild every record instead of reusing unchanged ones from an existing <out>.
        #[arg(long)]
        fresh: bool,
        /// Read only image headers instead of decoding every image.
        #[arg(long)]
        no_verify: bool,
    },
    /// Print Table I (samples per level) and Table II columns of a manifest.
    Stats {
        /// Manifest written by `d3g data build`.
        manifest: PathBuf,
        /// Print JSON instead of tables.
        #[arg(long)]
        json: bool,
    },
    /// Print the statistics and level of one order file (`_order.csv` or `_order.json`).
    Graph {
        /// Order file.
        order: PathBuf,
        /// Print a JSON object instead of text.
        #[arg(long)]
        json: bool,
    },
    /// Generate synthetic bin scenes in the MetaGraspNetV2 layout.
    Synth {
        /// Output root (dataset_sim/ is created inside).
        #[arg(long)]
        out: PathBuf,
        /// Number of scenes.
        #[arg(long, default_value_t = 400)]
        scenes: u32,
        /// Views per scene.
        #[arg(long, default_value_t = 10)]
        views: u32,
        /// Image side in pixels.
        #[arg(long, default_value_t = 128)]
        size: u32,
        /// Seed.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Replace the scenes of an earlier `d3g data synth` in <out>/dataset_sim/ (without
        /// it, a dataset_sim/ that holds anything is refused). The new tree is generated
        /// beside the old one and swapped in whole, never mixed with it; a tree that
        /// `data synth` did not write (a real MetaGraspNetV2 one) is refused even so.
        #[arg(long)]
        force: bool,
    },
}

/// Runs `d3g data`.
pub fn run(args: Args) -> anyhow::Result<()> {
    match args.command {
        Command::Build {
            root,
            format,
            out,
            seed,
            fresh,
            no_verify,
        } => run_build(root, format.into(), out, seed, fresh, no_verify),
        Command::Stats { manifest, json } => {
            let manifest = Manifest::load(&manifest)?;
            let summary = Summary::of(&manifest);
            if json {
                println!("{}", serde_json::to_string_pretty(&summary)?);
            } else {
                print!("{}", summary.to_table());
            }
            Ok(())
        }
        Command::Graph { order: path, json } => run_graph(path, json),
        Command::Synth {
            out,
            scenes,
            views,
            size,
            seed,
            force,
        } => {
            let cfg = SynthConfig {
                scenes,
                views,
                size,
                seed,
            };
            let existing = if force {
                synth::Existing::Replace
            } else {
                synth::Existing::Refuse
            };
            let summary = synth::generate_into(&out, &cfg, existing)
                .with_context(|| format!("generating into {}", out.display()))?;
            let pct = |k: usize| 100.0 * summary.levels[k] as f64 / summary.views.max(1) as f64;
            eprintln!(
                "wrote {} views of {} scenes to {} ({:.1} objects/view; trivial {:.0}%, easy {:.0}%, medium {:.0}%, hard {:.0}%)",
                summary.views,
                summary.scenes,
                out.join("dataset_sim").display(),
                summary.objects as f64 / summary.views.max(1) as f64,
                pct(0),
                pct(1),
                pct(2),
                pct(3)
            );
            Ok(())
        }
    }
}

fn run_build(
    root: PathBuf,
    format: format::Format,
    out: PathBuf,
    seed: u64,
    fresh: bool,
    no_verify: bool,
) -> anyhow::Result<()> {
    build::check_output(&root, &out)?;
    let previous = if !fresh && out.is_file() {
        match Manifest::load(&out) {
            Ok(m) => Some(m),
            Err(e) => {
                eprintln!("d3g: not reusing {}: {}", out.display(), error::chain(&e));
                None
            }
        }
    } else {
        None
    };
    let progress = Terminal::stderr();
    let started = AtomicBool::new(false);
    let cfg = build::BuildConfig {
        seed,
        verify_images: !no_verify,
        previous,
    };
    let unit = match format {
        format::Format::MetaGraspNet => "views",
        format::Format::Vmrd => "images",
    };
    let output = format::build_format(format, &root, &cfg, &|done, total| {
        if !started.swap(true, Ordering::SeqCst) {
            progress.start(unit, total, 0);
        }
        progress.update(done);
    })?;
    progress.finish();
    let report = build::report_path(&out);
    if output.manifest.records.is_empty() {
        // Nothing usable: keep any earlier manifest, leave the report, say why.
        build::write_report(&report, &output.skipped)?;
        print_skipped(&output.skipped, &report);
        output.check_usable()?;
    }
    output.manifest.save(&out)?;
    build::write_report(&report, &output.skipped)?;
    eprintln!(
        "wrote {} records to {} ({} reused, {} trivial left out of test sets)",
        output.manifest.records.len(),
        out.display(),
        output.reused,
        output.excluded_trivial.len()
    );
    print_skipped(&output.skipped, &report);
    print_one_sided(&output.one_sided);
    Ok(())
}

/// VMRD relations listed under `father` or `children` only (kept: the union is used).
fn print_one_sided(one_sided: &[d3g_data::vmrd::OneSided]) {
    if one_sided.is_empty() {
        return;
    }
    let mut images: Vec<&str> = one_sided.iter().map(|e| e.id.as_str()).collect();
    images.dedup();
    eprintln!(
        "{} relations listed on one side only, in {} images (kept: father and children lists \
         are joined)",
        one_sided.len(),
        images.len()
    );
    for e in one_sided.iter().take(5) {
        eprintln!(
            "  {}: index {} on index {} is only under <{}>",
            e.id, e.upper, e.lower, e.listed_in
        );
    }
}

/// The skip summary on stderr: counts by kind, the scene folders that were not read (the
/// first 20), and the first few skipped views.
fn print_skipped(skipped: &[build::Skipped], report: &std::path::Path) {
    if skipped.is_empty() {
        eprintln!("no samples skipped");
        return;
    }
    let kinds: Vec<String> = build::skipped_by_kind(skipped)
        .into_iter()
        .map(|(k, n)| format!("{n} {k}"))
        .collect();
    let folders = skipped.iter().filter(|s| s.is_scene_folder()).count();
    let what = match folders {
        0 => format!("{} samples", skipped.len()),
        n => format!("{} samples and {n} scene folders", skipped.len() - n),
    };
    eprintln!(
        "skipped {what} ({}); see {}",
        kinds.join(", "),
        report.display()
    );
    for s in skipped.iter().filter(|s| s.is_scene_folder()).take(20) {
        eprintln!("  scene folder {}: {}", s.id, s.reason);
    }
    if folders > 20 {
        eprintln!("  and {} more scene folders (see the report)", folders - 20);
    }
    for s in skipped.iter().filter(|s| !s.is_scene_folder()).take(5) {
        eprintln!("  {}: {}", s.id, s.reason);
    }
}

fn run_graph(path: PathBuf, json: bool) -> anyhow::Result<()> {
    let g = order::read(&path)?;
    let stats = GraphStats::compute(&g);
    let level = Level::classify(&stats);
    let cycle = graph::find_cycle(&g);
    if json {
        let mut value = serde_json::to_value(&stats)?;
        value["level"] = serde_json::Value::from(level.as_str());
        value["leaves"] = serde_json::to_value(graph::leaves(&g))?;
        value["roots"] = serde_json::to_value(graph::roots(&g))?;
        value["cycle"] = serde_json::to_value(&cycle)?;
        println!("{}", serde_json::to_string_pretty(&value)?);
    } else {
        println!("{}", path.display());
        println!("objects        {}", stats.objects);
        println!("edges          {}", stats.edges);
        match &cycle {
            None => println!("is_dag         yes"),
            Some(c) => println!("is_dag         no (cycle {})", graph::format_cycle(c)),
        }
        println!("depth          {} nodes", stats.depth);
        println!(
            "width          {} ({} components)",
            stats.width, stats.components
        );
        println!("relative width {:.3}", stats.relative_width);
        println!("longest chain  {} edges", stats.longest_chain);
        println!("level          {level}");
    }
    Ok(())
}
