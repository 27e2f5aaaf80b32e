//! `d3g eval` (under construction).

/// Arguments of `d3g eval`.
#[derive(Debug, clap::Args)]
pub struct Args {}

/// Runs `d3g eval`.
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("`d3g eval` is not implemented yet")
}
