//! The integration tests of d3g-cli, in one test binary: each module is one area of the
//! command line, run through the built `d3g` binary. One binary links the dependencies once
//! instead of once per file. The modules share the `common` helpers.

mod cli_args;
mod cli_coco;
mod cli_compare;
mod cli_data;
mod cli_data_input;
mod cli_data_vmrd;
mod cli_eval;
mod cli_guard;
mod cli_isa;
mod cli_limits;
mod cli_outputs;
mod cli_plan;
mod cli_plots;
mod cli_predict;
mod cli_rcnn;
mod cli_run_folder;
mod common;
mod e2e;
mod init_weights;
mod kill_resume;
mod proptest_parsers;
mod resume;
mod rgbd;
