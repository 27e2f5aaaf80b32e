//! Image decoding (`d3g_data::preprocess`): the header read of `dimensions` and the full
//! decode of `load_rgb`, format chosen by content; a decoded image goes through the model
//! input path too. The same bytes as a `--depth` image (`d3g_data::depth::load_file`).
#![no_main]

use d3g_data::depth::DepthUnit;
use libfuzzer_sys::fuzz_target;

#[path = "common.rs"]
mod common;

fuzz_target!(|data: &[u8]| {
    let path = common::write("0_rgb.png", data);
    let dims = d3g_data::preprocess::dimensions(&path);
    if let Ok(image) = d3g_data::preprocess::load_rgb(&path) {
        assert_eq!(
            dims.ok(),
            Some((image.width(), image.height())),
            "header and decode disagree on the size"
        );
        if u64::from(image.width()) * u64::from(image.height()) <= 1 << 20 {
            let (chw, _, _) = d3g_data::preprocess::to_model_input(&image, 16);
            assert_eq!(chw.len(), 3 * 16 * 16);
        }
    }
    if let Ok(depth) = d3g_data::depth::load_file(&path, DepthUnit::Millimetres) {
        if depth.len() <= 1 << 20 {
            let _ = d3g_data::depth::plane_of(&depth, 16);
        }
    }
});
