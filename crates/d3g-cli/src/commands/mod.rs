//! One module per subcommand: each has `Args` (clap) and `run(Args) -> anyhow::Result<()>`.

pub mod data;
pub mod eval;
pub mod plan;
pub mod predict;
pub mod train;
