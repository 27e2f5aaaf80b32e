//! The integration tests of d3g-metrics, in one test binary (the dependencies are linked
//! once instead of once per file). The modules share the `common` generators and the
//! `reference_python` interpreter of the pycocotools cross-checks.

mod bad_input;
mod coco_format;
mod coco_format_errors;
mod common;
mod confusion;
mod duplicate_ids;
mod evaluator_parity;
mod examples;
mod fixture;
mod map50_curve;
mod properties;
mod proptest_parsers;
mod pycocotools;
mod reference_python;
mod relation_matching;
mod relation_quality;
