//! `.npz` archives and standalone `.npy` files (`d3g_data::npz`): every array of the
//! archive's header shape and its values as `i64` and as `f32`, the keys the reader asks
//! for by name, and the same bytes as a `.npy` file, and both as a `--depth` file
//! (`d3g_data::depth::load_file`, and `load_file_for` against an image's size). An array
//! that reads has the shape its header stated.
#![no_main]

use std::path::Path;

use d3g_data::depth::DepthUnit;
use libfuzzer_sys::fuzz_target;

#[path = "common.rs"]
mod common;

fuzz_target!(|data: &[u8]| {
    let path = common::write("0.npz", data);
    if let Ok(mut npz) = d3g_data::npz::Npz::open(&path) {
        let mut keys = npz.names().unwrap_or_default();
        keys.truncate(16);
        keys.extend(["depth", "instances_objects"].map(String::from));
        for key in &keys {
            let shape = npz.shape(key);
            let _ = npz.array_i64(key);
            if let Ok(a) = npz.array_f32(key) {
                assert_eq!(shape.expect("a readable array has a header"), a.shape());
            }
        }
    }
    let image = Path::new("img.png");
    let _ = d3g_data::depth::load_file(&path, DepthUnit::Metres);
    let _ = d3g_data::depth::load_file_for(&path, DepthUnit::Metres, image, (4, 3));
    let path = common::write("depth.npy", data);
    let _ = d3g_data::npz::npy_shape(&path);
    let _ = d3g_data::npz::read_npy_f32(&path);
    let _ = d3g_data::depth::load_file(&path, DepthUnit::Metres);
});
