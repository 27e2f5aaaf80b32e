//! The integration tests of d3g-train, in one test binary (the dependencies are linked once
//! instead of once per file).

mod overfit;
mod proptest_config;
mod rcnn;
mod short_runs;
mod synthetic;
