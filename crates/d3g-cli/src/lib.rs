//! Library side of the `d3g` command: argument structs and the orchestration that the
//! binary calls. The binary (`main.rs`) only parses and dispatches.

pub mod checkpoint;
pub mod commands;
pub mod evaluate;
pub mod logging;
pub mod optim;
pub use d3g_plan as plan;
pub mod predict;
pub mod render;
pub mod schedule;
pub mod train;
