//! The `d3g` command's own code: argument parsing (one module per subcommand in
//! [`commands`]), logging set-up and terminal progress. Everything else is in the library
//! crates: `d3g-data`, `d3g-model`, `d3g-loss`, `d3g-metrics`, `d3g-plan`, `d3g-infer` and
//! `d3g-train`.

#![deny(missing_docs)]
// The arguments' doc comments are clap's `--help` text: plain text whose `<split>`-style
// placeholders rustdoc would read as HTML tags.
#![allow(rustdoc::invalid_html_tags)]

pub mod commands;
pub mod logging;
pub mod progress;
