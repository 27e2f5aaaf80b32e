//! `d3g predict` (under construction).

/// Arguments of `d3g predict`.
#[derive(Debug, clap::Args)]
pub struct Args {}

/// Runs `d3g predict`.
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("`d3g predict` is not implemented yet")
}
