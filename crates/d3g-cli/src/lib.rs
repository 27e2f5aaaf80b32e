//! Library side of the `d3g` command: argument structs and the orchestration that the
//! binary calls. The binary (`main.rs`) only parses and dispatches.

pub mod commands;
pub mod logging;
