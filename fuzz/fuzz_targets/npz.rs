//! `.npz` archives and standalone `.npy` files (`d3g_data::npz`): every array of the
//! archive read as `i64` and as `f32`, the keys the reader asks for by name, and the same
//! bytes as a `.npy` file, and both as a `--depth` file (`d3g_data::depth::load_file`).
#![no_main]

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
            let _ = npz.array_i64(key);
            let _ = npz.array_f32(key);
        }
    }
    let _ = d3g_data::depth::load_file(&path, DepthUnit::Metres);
    let path = common::write("depth.npy", data);
    let _ = d3g_data::npz::read_npy_f32(&path);
    let _ = d3g_data::depth::load_file(&path, DepthUnit::Metres);
});
