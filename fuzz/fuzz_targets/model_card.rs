//! The JSON model card beside a `.safetensors` file (`d3g_model::model_files::resolve_model`:
//! parse, then the configuration's bounds). Only the card is fuzzed; the weights file it
//! names need not exist for `resolve_model`.
#![no_main]

use libfuzzer_sys::fuzz_target;

#[path = "common.rs"]
mod common;

fuzz_target!(|data: &[u8]| {
    let card = common::write("model.json", data);
    let _ = d3g_model::model_files::resolve_model(&card);
});
