//! The integration tests of d3g-plan, in one test binary (the dependencies are linked once
//! instead of once per file). The modules share the `common` generators and checks.

mod common;
mod cycle_breaking;
mod proptest_parsers;
mod proptest_plan;
