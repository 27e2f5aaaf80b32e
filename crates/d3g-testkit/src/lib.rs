//! Helpers of the property tests that mutate user files (a dev-dependency only): random
//! byte edits of a valid file, and the JSON leaves a test replaces one at a time; crafted
//! `.npy` / `.npz` files of the size-limit tests ([`forge`]); the listing of a folder that
//! the output tests compare ([`file_names`], [`tree`]).

#![deny(missing_docs)]

pub mod forge;

use std::path::Path;

use proptest::prelude::*;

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
