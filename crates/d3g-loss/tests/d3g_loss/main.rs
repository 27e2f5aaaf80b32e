//! The integration tests of d3g-loss, in one test binary (the dependencies are linked once
//! instead of once per file). The modules share the `common` helpers and references.

mod common;
mod criterion;
mod egtr;
mod focal;
mod gradients;
mod matcher;
