//! The integration tests of d3g-plots, in one test binary.

mod plots;
