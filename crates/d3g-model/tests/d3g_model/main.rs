//! The integration tests of d3g-model, in one test binary (the dependencies are linked once
//! instead of once per file), except the tests that switch the kernels' instruction-set path
//! (`tests/isa`) and the CUDA tests (`tests/gpu.rs`).

mod config_bounds;
mod d3g_model;
mod deformable_model;
mod deformable_parity;
mod detr_gradients;
mod detr_keys;
mod egtr_model;
mod graph_head_parity;
mod msda_parity;
mod non_finite;
mod pair_features;
mod proptest_parsers;
mod rgbd_stem;
mod weights_io;
