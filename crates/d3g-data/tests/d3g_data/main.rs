//! The integration tests of d3g-data, in one test binary (the dependencies are linked once
//! instead of once per file), except `tests/limits.rs`, whose log capture needs a process
//! of its own. The modules share the `common` helpers.

mod build_input;
mod builder;
mod common;
mod depth;
mod forged_npz;
mod loader;
mod masks;
mod proptest_parsers;
mod synth;
mod vmrd;
mod worked_table;
