//! `d3g train` (under construction).

/// Arguments of `d3g train`.
#[derive(Debug, clap::Args)]
pub struct Args {}

/// Runs `d3g train`.
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("`d3g train` is not implemented yet")
}
