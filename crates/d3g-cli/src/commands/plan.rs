//! `d3g plan` (under construction).

/// Arguments of `d3g plan`.
#[derive(Debug, clap::Args)]
pub struct Args {}

/// Runs `d3g plan`.
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("`d3g plan` is not implemented yet")
}
