//! Helpers shared by the tests of the d3g crates (a dev-dependency only): random byte edits
//! of a valid file, and JSON files with any value in any field ([`json_value`],
//! [`with_leaves_replaced`]), for the property tests of the parsers; crafted `.npy` / `.npz`
//! files of the size-limit tests ([`forge`]); a file written into a fresh folder
//! ([`temp_file`]), a copied folder ([`copy_tree`]) and the listing of a folder that the
//! output tests compare ([`file_names`], [`tree`]); the largest difference of two results
//! ([`max_abs_diff`], and with the `candle` feature [`tensor::max_abs_diff`]).

#![deny(missing_docs)]

pub mod forge;
#[cfg(feature = "candle")]
pub mod tensor;

use std::path::{Path, PathBuf};

use proptest::prelude::*;

/// `bytes` written as `name` in a fresh temporary folder, which lives as long as the
/// returned guard. Panics when the write fails, as a test should.
pub fn temp_file(name: &str, bytes: &[u8]) -> (tempfile::TempDir, PathBuf) {
    let dir = tempfile::tempdir().expect("a temporary folder");
    let path = dir.path().join(name);
    std::fs::write(&path, bytes).unwrap_or_else(|e| panic!("writing {}: {e}", path.display()));
    (dir, path)
}

/// Copies the folder `from` to `to` (created if missing), every depth. Panics when a read or
/// write fails, as a test should.
pub fn copy_tree(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap_or_else(|e| panic!("creating {}: {e}", to.display()));
    for entry in
        std::fs::read_dir(from).unwrap_or_else(|e| panic!("listing {}: {e}", from.display()))
    {
        let entry = entry.unwrap();
        let target = to.join(entry.file_name());
        if entry.file_type().unwrap().is_dir() {
            copy_tree(&entry.path(), &target);
        } else {
            std::fs::copy(entry.path(), &target)
                .unwrap_or_else(|e| panic!("copying to {}: {e}", target.display()));
        }
    }
}

/// The names of a folder's entries, sorted: what an output test compares to prove that a
/// write left nothing behind (temporary files included). Panics when the folder cannot be
/// read, as a test should.
pub fn file_names(dir: &Path) -> Vec<String> {
    let mut names: Vec<String> = std::fs::read_dir(dir)
        .unwrap_or_else(|e| panic!("listing {}: {e}", dir.display()))
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    names
}

/// The files under `dir` (every depth), as paths relative to it with their bytes, sorted:
/// what an output test compares to prove a tree was left as it was, or equals a fresh one.
pub fn tree(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap_or_else(|e| panic!("listing {}: {e}", d.display())) {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                let rel = p.strip_prefix(dir).unwrap().to_string_lossy().into_owned();
                let bytes =
                    std::fs::read(&p).unwrap_or_else(|e| panic!("reading {}: {e}", p.display()));
                out.push((rel, bytes));
            }
        }
    }
    out.sort();
    out
}

/// One edit of a byte string: overwrite, insert, delete or truncate at a position taken
/// modulo the current length.
#[derive(Debug, Clone)]
pub enum Edit {
    /// Overwrite the byte at the position.
    Set(usize, u8),
    /// Insert a byte before the position.
    Insert(usize, u8),
    /// Delete the byte at the position.
    Delete(usize),
    /// Cut the bytes from the position on.
    Truncate(usize),
}

/// JSON's punctuation, digits and whitespace: the bytes to favour when editing JSON.
pub const JSON_BYTES: &[u8] = b"{}[],:\"0123456789.-eE \n";

/// Edits with any byte.
pub fn edit() -> impl Strategy<Value = Edit> {
    edits_of(any::<u8>().boxed())
}

/// Edits whose bytes are drawn half the time from `favoured` (a format's own punctuation
/// and digits reach past its tokenizer more often than random bytes).
pub fn edit_favouring(favoured: &'static [u8]) -> impl Strategy<Value = Edit> {
    edits_of(prop_oneof![any::<u8>(), proptest::sample::select(favoured.to_vec())].boxed())
}

fn edits_of(byte: BoxedStrategy<u8>) -> impl Strategy<Value = Edit> {
    prop_oneof![
        4 => (any::<usize>(), byte.clone()).prop_map(|(i, b)| Edit::Set(i, b)),
        2 => (any::<usize>(), byte).prop_map(|(i, b)| Edit::Insert(i, b)),
        2 => any::<usize>().prop_map(Edit::Delete),
        1 => any::<usize>().prop_map(Edit::Truncate),
    ]
}

/// `bytes` after `edits`, in order.
pub fn mutate(mut bytes: Vec<u8>, edits: &[Edit]) -> Vec<u8> {
    for e in edits {
        let len = bytes.len();
        match *e {
            Edit::Set(i, b) if len > 0 => bytes[i % len] = b,
            Edit::Insert(i, b) => bytes.insert(i % (len + 1), b),
            Edit::Delete(i) if len > 0 => {
                bytes.remove(i % len);
            }
            Edit::Truncate(i) => bytes.truncate(i % (len + 1)),
            _ => {}
        }
    }
    bytes
}

/// `max |a[i] − b[i]|` (0 for empty slices). A NaN difference gives NaN, so that a test
/// comparing the result with a tolerance fails on it. Panics when the lengths differ, as a
/// test should.
pub fn max_abs_diff(a: &[f64], b: &[f64]) -> f64 {
    assert_eq!(
        a.len(),
        b.len(),
        "max_abs_diff of slices of different lengths"
    );
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, |max, d| if d > max || d.is_nan() { d } else { max })
}

/// JSON values to put into a field of a file: numbers at the edges of their types, a
/// fraction, null and empty containers, and the format's own `extra` values, drawn alike.
pub fn json_value(extra: Vec<serde_json::Value>) -> impl Strategy<Value = serde_json::Value> {
    use serde_json::json;
    let mut values = vec![
        json!(0),
        json!(1),
        json!(-1),
        json!(u64::MAX),
        json!(0.5),
        json!(1e300),
        json!(null),
        json!([]),
        json!({}),
    ];
    values.extend(extra);
    proptest::sample::select(values)
}

/// `base` with one to three leaves replaced in turn, each by a value of `values`: the leaf
/// taken is the drawn index modulo the leaves there are at that point (a replaced leaf that
/// is an object or array brings its own).
pub fn with_leaves_replaced(
    base: serde_json::Value,
    values: impl Strategy<Value = serde_json::Value>,
) -> impl Strategy<Value = serde_json::Value> {
    proptest::collection::vec((any::<usize>(), values), 1..4).prop_map(move |picks| {
        let mut value = base.clone();
        for (pick, replacement) in picks {
            let mut fields = Vec::new();
            json_leaves(&value, String::new(), &mut fields);
            if fields.is_empty() {
                break;
            }
            let field = &fields[pick % fields.len()];
            *value
                .pointer_mut(field)
                .unwrap_or_else(|| panic!("no leaf at {field}")) = replacement;
        }
        value
    })
}

/// Every leaf of a JSON value, as a JSON pointer below `at`, appended to `out`.
pub fn json_leaves(value: &serde_json::Value, at: String, out: &mut Vec<String>) {
    match value {
        serde_json::Value::Object(map) => {
            for (k, v) in map {
                json_leaves(v, format!("{at}/{k}"), out);
            }
        }
        serde_json::Value::Array(items) => {
            for (i, v) in items.iter().enumerate() {
                json_leaves(v, format!("{at}/{i}"), out);
            }
        }
        _ => out.push(at),
    }
}
