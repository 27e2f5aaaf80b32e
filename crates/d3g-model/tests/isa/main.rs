//! The d3g-model tests that switch the CPU kernels' instruction-set path
//! (`isa::for_each_available`, `isa::set_override`), in one test binary. A switch holds for
//! the whole process, so these run apart from the tests that compare outputs exactly, which
//! would otherwise see it between two runs they compare; among themselves the switches are
//! serialised by `for_each_available`'s lock.

mod backbone_batch_norm;
mod backbone_pool;
mod backbone_resnet;
mod conv_im2col;
mod graph_head_fused;
mod graph_head_grad;
mod isa_paths;
mod msda_paths;
