//! `d3g`: the command-line entry point. Parses arguments and calls library functions.

use std::process::ExitCode;

use clap::{Parser, Subcommand};
use d3g_cli::commands;

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// mimalloc's `mi_option_purge_delay` (the same index in its v2 and v3 headers).
const MI_OPTION_PURGE_DELAY: libmimalloc_sys::mi_option_t = 15;

/// Keeps freed memory mapped (`MIMALLOC_PURGE_DELAY=-1`) unless the environment says
/// otherwise: training frees and reallocates tensors of tens of MB every step, and
/// returning them to the OS made zeroing fresh huge pages a tenth of the step time.
fn keep_freed_memory() {
    if std::env::var_os("MIMALLOC_PURGE_DELAY").is_none() {
        // SAFETY: sets one integer option of the allocator this binary links; called once
        // at start-up, before any other thread exists.
        unsafe { libmimalloc_sys::mi_option_set(MI_OPTION_PURGE_DELAY, -1) };
    }
}

/// D3G: detect the objects in a bin and predict which lies on which, then plan the picks.
#[derive(Debug, Parser)]
#[command(name = "d3g", version, about, long_about = None, propagate_version = true)]
struct Cli {
    /// More log output (-v info, -vv debug, -vvv trace); RUST_LOG overrides it.
    #[arg(short, long, action = clap::ArgAction::Count, global = true)]
    verbose: u8,
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Score predictions (interchange JSONL) or a checkpoint with the D3G metrics.
    Eval(commands::eval::Args),
    /// Build, inspect and synthesise D3GD / MetaGraspNetV2 data.
    Data(commands::data::Args),
    /// Train D3G (with no arguments: the default CPU run on synthetic data).
    Train(commands::train::Args),
    /// Run a checkpoint on images: boxes, labels, dependency graph, overlay, DOT.
    Predict(commands::predict::Args),
    /// Turn a predicted graph into pick decisions.
    Plan(commands::plan::Args),
    /// Compare trained models (run folders or reports) as the paper's Table III.
    Compare(commands::compare::Args),
}

fn main() -> ExitCode {
    keep_freed_memory();
    let cli = Cli::parse();
    d3g_cli::logging::init(cli.verbose);
    // A bad `D3G_ISA` is refused before any work starts.
    match d3g_model::isa::from_env() {
        Ok(_) => tracing::info!("CPU kernels: {}", d3g_model::isa::active()),
        Err(err) => {
            eprintln!("d3g: error: {:#}", anyhow::Error::from(err));
            return ExitCode::FAILURE;
        }
    }
    let result = match cli.command {
        Command::Eval(args) => commands::eval::run(args),
        Command::Data(args) => commands::data::run(args),
        Command::Train(args) => commands::train::run(args),
        Command::Predict(args) => commands::predict::run(args),
        Command::Plan(args) => commands::plan::run(args),
        Command::Compare(args) => commands::compare::run(args),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(err) => {
            if is_broken_pipe(&err) {
                return ExitCode::SUCCESS;
            }
            eprintln!("d3g: error: {err:#}");
            ExitCode::FAILURE
        }
    }
}

fn is_broken_pipe(err: &anyhow::Error) -> bool {
    err.chain().any(|cause| {
        cause
            .downcast_ref::<std::io::Error>()
            .is_some_and(|io| io.kind() == std::io::ErrorKind::BrokenPipe)
    })
}
