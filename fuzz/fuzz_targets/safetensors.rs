//! Safetensors weight files (`d3g_model::weights`): `read_header` (which must accept every
//! file `read_tensors` accepts, with the same value count), `read_tensors`, and `load_into`
//! a small model under the strict and the lenient options (shape checks, f16/f64
//! conversion, the non-finite check).
#![no_main]

use candle_core::{DType, Device};
use candle_nn::{Init, VarMap};
use d3g_model::weights::{self, LoadOptions};
use libfuzzer_sys::fuzz_target;

#[path = "common.rs"]
mod common;

fn small_model() -> VarMap {
    let varmap = VarMap::new();
    for (name, dims, dtype) in [
        ("a.weight", &[2usize, 3][..], DType::F32),
        ("a.bias", &[3][..], DType::F32),
        ("b.weight", &[2, 2][..], DType::F64),
    ] {
        varmap
            .get(dims, name, Init::Const(0.0), dtype, &Device::Cpu)
            .expect("variable");
    }
    varmap
}

fuzz_target!(|data: &[u8]| {
    let path = common::write("model.safetensors", data);
    let header = weights::read_header(&path);
    let Ok(tensors) = weights::read_tensors(&path) else {
        return;
    };
    let header = header.expect("read_header accepts what read_tensors accepts");
    let values: usize = tensors.values().map(|t| t.elem_count()).sum();
    assert_eq!(header.values, values as u64);
    for opts in [LoadOptions::strict(), LoadOptions::lenient()] {
        let _ = weights::load_into(&small_model(), &path, &opts);
    }
});
