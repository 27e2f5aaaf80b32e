//! Loading fixtures/rcnn/*.safetensors, and comparing values with them.

use std::path::PathBuf;

use candle_core::{DType, Tensor};
use safetensors::{Dtype, SafeTensors};

/// The bytes of fixtures/rcnn/`name`.
pub fn bytes(name: &str) -> Vec<u8> {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../fixtures/rcnn")
        .join(name);
    std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// A tensor's shape and values as f64 (from F64, F32, I64 or U8).
pub fn get(st: &SafeTensors, name: &str) -> (Vec<usize>, Vec<f64>) {
    let t = st.tensor(name).unwrap_or_else(|e| panic!("{name}: {e}"));
    let d = t.data();
    let v: Vec<f64> = match t.dtype() {
        Dtype::F64 => d
            .chunks_exact(8)
            .map(|c| f64::from_le_bytes(c.try_into().unwrap()))
            .collect(),
        Dtype::F32 => d
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().unwrap()) as f64)
            .collect(),
        Dtype::I64 => d
            .chunks_exact(8)
            .map(|c| i64::from_le_bytes(c.try_into().unwrap()) as f64)
            .collect(),
        Dtype::U8 => d.iter().map(|&b| b as f64).collect(),
        other => panic!("{name}: dtype {other:?}"),
    };
    (t.shape().to_vec(), v)
}

/// Whether the file holds `name`.
pub fn has(st: &SafeTensors, name: &str) -> bool {
    st.names().contains(&name)
}

/// The dtype of `name`.
pub fn dtype(st: &SafeTensors, name: &str) -> Dtype {
    st.tensor(name).unwrap().dtype()
}

/// The largest absolute difference of two equally long value lists.
pub fn max_abs_diff(a: &[f64], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
}

/// A tensor's values as f64, flattened.
pub fn flat(t: &Tensor) -> Vec<f64> {
    t.to_dtype(DType::F64)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap()
}

/// The tensors of `st` whose names start with `prefix`, under their names without it, as f64
/// tensors (for `VarBuilder::from_tensors`).
pub fn with_prefix(
    st: &SafeTensors,
    prefix: &str,
    dev: &candle_core::Device,
) -> std::collections::HashMap<String, Tensor> {
    st.names()
        .into_iter()
        .filter_map(|name| {
            let rest = name.strip_prefix(prefix)?;
            let (shape, v) = get(st, name);
            Some((rest.to_string(), Tensor::from_vec(v, shape, dev).unwrap()))
        })
        .collect()
}

/// The tensor `name` of `st` as an f64 tensor.
pub fn tensor(st: &SafeTensors, name: &str, dev: &candle_core::Device) -> Tensor {
    let (shape, v) = get(st, name);
    Tensor::from_vec(v, shape, dev).unwrap()
}

/// Sets every variable of `map` to the fixture tensor `prefix` + its name (so that a model
/// built from `map` has the fixture's weights and its variables stay trackable for gradients).
pub fn fill_varmap(map: &candle_nn::VarMap, st: &SafeTensors, prefix: &str) {
    let data = map.data().lock().unwrap();
    for (name, var) in data.iter() {
        let t = tensor(st, &format!("{prefix}{name}"), var.device());
        var.set(&t).unwrap_or_else(|e| panic!("{name}: {e}"));
    }
}
