//! `d3g data` (under construction).

/// Arguments of `d3g data`.
#[derive(Debug, clap::Args)]
pub struct Args {}

/// Runs `d3g data`.
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("`d3g data` is not implemented yet")
}
