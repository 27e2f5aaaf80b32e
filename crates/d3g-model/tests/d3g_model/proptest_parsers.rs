//! Property tests of the safetensors reader (`weights::read_tensors`, `weights::load_into`,
//! `weights::read_header`): arbitrary bytes, forged headers and mutated files give `Ok` or
//! an error naming the file, never a panic; the header alone accepts what the full reader
//! accepts and counts its values; saved tensors read back bit for bit.
//!
//! The same reader runs under libFuzzer in `fuzz/` (docs/fuzzing.md).

use d3g_testkit::{edit, mutate};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use candle_nn::{Init, VarMap};
use d3g_model::weights::{load_into, read_header, read_tensors, save_tensors, LoadOptions};
use proptest::prelude::*;

/// The variables of a small model: two f32 tensors and an f64 one.
fn small_model() -> VarMap {
    let varmap = VarMap::new();
    for (name, dims, dtype) in [
        ("a.weight", &[2usize, 3][..], DType::F32),
        ("a.bias", &[3][..], DType::F32),
        ("b.weight", &[2, 2][..], DType::F64),
    ] {
        varmap
            .get(dims, name, Init::Const(0.0), dtype, &Device::Cpu)
            .unwrap();
    }
    varmap
}

/// Writes `bytes` to `model.safetensors` in a fresh temporary folder.
fn write(bytes: &[u8]) -> (tempfile::TempDir, PathBuf) {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("model.safetensors");
    std::fs::write(&path, bytes).unwrap();
    (dir, path)
}

/// Reads and loads `path` strictly and leniently; every error names the file. The header
/// alone (`read_header`) accepts every file the full reader accepts, and counts its values.
fn read_and_load(path: &Path) {
    let name = path.display().to_string();
    let header = read_header(path);
    if let Err(e) = &header {
        assert!(e.to_string().contains(&name), "{e}");
    }
    let tensors = match read_tensors(path) {
        Ok(tensors) => tensors,
        Err(e) => {
            assert!(e.to_string().contains(&name), "{e}");
            return;
        }
    };
    let header = header.expect("the header of a readable file is sound");
    assert_eq!(header.tensors, tensors.len());
    let values: usize = tensors.values().map(|t| t.elem_count()).sum();
    assert_eq!(header.values, values as u64);
    for opts in [LoadOptions::strict(), LoadOptions::lenient()] {
        if let Err(e) = load_into(&small_model(), path, &opts) {
            assert!(e.to_string().contains(&name), "{e}");
        }
    }
}

/// A safetensors file of `header` (a JSON object) and `data`.
fn safetensors(header: &serde_json::Value, data: &[u8]) -> Vec<u8> {
    let mut h = header.to_string().into_bytes();
    while !h.len().is_multiple_of(8) {
        h.push(b' ');
    }
    let mut out = (h.len() as u64).to_le_bytes().to_vec();
    out.extend_from_slice(&h);
    out.extend_from_slice(data);
    out
}

/// A valid file for `small_model`, with f16 / bf16 / f64 storage as chosen.
fn valid_file(values: &[f32; 13], dtypes: [DType; 3]) -> Vec<u8> {
    let t = |v: &[f32], dims: &[usize], dtype: DType| {
        Tensor::from_slice(v, dims, &Device::Cpu)
            .unwrap()
            .to_dtype(dtype)
            .unwrap()
    };
    let mut tensors = BTreeMap::new();
    tensors.insert("a.weight".to_string(), t(&values[..6], &[2, 3], dtypes[0]));
    tensors.insert("a.bias".to_string(), t(&values[6..9], &[3], dtypes[1]));
    tensors.insert("b.weight".to_string(), t(&values[9..], &[2, 2], dtypes[2]));
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("m.safetensors");
    save_tensors(&tensors, &path).unwrap();
    std::fs::read(&path).unwrap()
}

fn float_dtype() -> impl Strategy<Value = DType> {
    prop_oneof![
        Just(DType::F32),
        Just(DType::F64),
        Just(DType::F16),
        Just(DType::BF16)
    ]
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(256))]

    #[test]
    fn arbitrary_bytes_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..256)) {
        let (_dir, path) = write(&bytes);
        read_and_load(&path);
    }

    #[test]
    fn forged_headers_never_panic(
        tensors in proptest::collection::vec(
            (
                prop_oneof![Just("a.weight"), Just("a.bias"), Just("b.weight"), Just("x")],
                prop_oneof![
                    Just("F32"), Just("F64"), Just("F16"), Just("BF16"), Just("I64"),
                    Just("U8"), Just("BOOL"), Just("F8_E4M3"), Just("Q"),
                ],
                proptest::collection::vec(
                    prop_oneof![0u64..5, Just(u64::MAX), Just(1 << 32)],
                    0..4,
                ),
                (0u64..64, 0u64..64),
            ),
            0..4,
        ),
        data in proptest::collection::vec(any::<u8>(), 0..64),
    ) {
        let mut header = serde_json::Map::new();
        for (name, dtype, shape, (start, len)) in tensors {
            header.insert(
                name.to_string(),
                serde_json::json!({
                    "dtype": dtype,
                    "shape": shape,
                    "data_offsets": [start, start + len],
                }),
            );
        }
        let bytes = safetensors(&serde_json::Value::Object(header), &data);
        let (_dir, path) = write(&bytes);
        read_and_load(&path);
    }

    #[test]
    fn mutated_files_never_panic(
        values in any::<[f32; 13]>(),
        dtypes in [float_dtype(), float_dtype(), float_dtype()],
        edits in proptest::collection::vec(edit(), 1..6),
    ) {
        let bytes = mutate(valid_file(&values, dtypes), &edits);
        let (_dir, path) = write(&bytes);
        read_and_load(&path);
    }

    #[test]
    fn saved_tensors_read_back_exactly(
        values in proptest::collection::vec(any::<f32>(), 0..24),
        dtype in float_dtype(),
    ) {
        let n = values.len();
        let t = Tensor::from_slice(&values, n, &Device::Cpu).unwrap().to_dtype(dtype).unwrap();
        let mut tensors = BTreeMap::new();
        tensors.insert("t".to_string(), t.clone());
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("t.safetensors");
        save_tensors(&tensors, &path).unwrap();
        let back = read_tensors(&path).unwrap();
        let got = &back["t"];
        prop_assert_eq!(got.dtype(), dtype);
        prop_assert_eq!(got.dims(), &[n][..]);
        let bits = |t: &Tensor| -> Vec<u64> {
            match t.dtype() {
                DType::F64 => t.to_vec1::<f64>().unwrap().iter().map(|v| v.to_bits()).collect(),
                _ => t
                    .to_dtype(DType::F64)
                    .unwrap()
                    .to_vec1::<f64>()
                    .unwrap()
                    .iter()
                    .map(|v| if v.is_nan() { u64::MAX } else { v.to_bits() })
                    .collect(),
            }
        };
        prop_assert_eq!(bits(got), bits(&t));
    }

    #[test]
    fn finite_valid_files_load_strictly(
        values in proptest::array::uniform13(-1e4f32..1e4),
        dtypes in [float_dtype(), float_dtype(), float_dtype()],
    ) {
        let (_dir, path) = write(&valid_file(&values, dtypes));
        let report = load_into(&small_model(), &path, &LoadOptions::strict()).unwrap();
        prop_assert_eq!(report.loaded.len(), 3);
    }
}
