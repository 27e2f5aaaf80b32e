//! Property tests of the model card reader (`checkpoint::resolve_model`): arbitrary bytes,
//! mutated copies of the demo card and cards with any value in any field give `Ok` or an
//! error naming the card, never a panic; a card that resolves, written back, resolves to the
//! same card.
//!
//! The same reader runs under libFuzzer in `fuzz/` (docs/fuzzing.md).

use std::path::{Path, PathBuf};

use d3g_infer::model_files::resolve_model;
use proptest::prelude::*;

fn demo_card() -> Vec<u8> {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fixtures/demo/d3g-demo.json");
    std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// Writes `bytes` as `model.json` in a fresh temporary folder (the weights it names,
/// `model.safetensors`, need not exist for the card to resolve).
fn write(bytes: &[u8]) -> (tempfile::TempDir, PathBuf) {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("model.json");
    std::fs::write(&path, bytes).unwrap();
    (dir, path)
}

/// Resolves the card; an error names it, a success re-serializes to the same JSON.
fn check(bytes: &[u8]) -> Result<(), TestCaseError> {
    let (_dir, path) = write(bytes);
    match resolve_model(&path) {
        Ok(files) => {
            let written = serde_json::to_value(&files.card).unwrap();
            let read: serde_json::Value = serde_json::from_slice(bytes).unwrap();
            prop_assert_eq!(&written["step"], &read["step"]);
            prop_assert_eq!(&written["note"], &read["note"]);
            // What is written resolves again to the same card.
            let (_again, path) = write(written.to_string().as_bytes());
            let again = resolve_model(&path).unwrap();
            prop_assert_eq!(serde_json::to_value(&again.card).unwrap(), written);
        }
        Err(e) => {
            let message = format!("{e:#}");
            prop_assert!(message.contains("model.json"), "{}", message);
        }
    }
    Ok(())
}

/// Every leaf of a JSON value, as a JSON pointer.
fn leaves(value: &serde_json::Value, at: String, out: &mut Vec<String>) {
    match value {
        serde_json::Value::Object(map) => {
            for (k, v) in map {
                leaves(v, format!("{at}/{k}"), out);
            }
        }
        serde_json::Value::Array(items) => {
            for (i, v) in items.iter().enumerate() {
                leaves(v, format!("{at}/{i}"), out);
            }
        }
        _ => out.push(at),
    }
}

/// One edit of a byte string: overwrite, insert, delete or truncate at a position taken
/// modulo the current length.
#[derive(Debug, Clone)]
enum Edit {
    Set(usize, u8),
    Insert(usize, u8),
    Delete(usize),
    Truncate(usize),
}

fn edit() -> impl Strategy<Value = Edit> {
    let byte = prop_oneof![
        any::<u8>(),
        proptest::sample::select(b"{}[],:\"0123456789.-e \n".to_vec()),
    ];
    prop_oneof![
        4 => (any::<usize>(), byte.clone()).prop_map(|(i, b)| Edit::Set(i, b)),
        2 => (any::<usize>(), byte).prop_map(|(i, b)| Edit::Insert(i, b)),
        2 => any::<usize>().prop_map(Edit::Delete),
        1 => any::<usize>().prop_map(Edit::Truncate),
    ]
}

fn mutate(mut bytes: Vec<u8>, edits: &[Edit]) -> Vec<u8> {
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

fn json_value() -> impl Strategy<Value = serde_json::Value> {
    use serde_json::json;
    prop_oneof![
        Just(json!(0)),
        Just(json!(1)),
        Just(json!(-1)),
        Just(json!(3)),
        Just(json!(1u64 << 31)),
        Just(json!(u64::MAX)),
        Just(json!(0.5)),
        Just(json!(1e300)),
        Just(json!(null)),
        Just(json!(true)),
        Just(json!("Small")),
        Just(json!([])),
        Just(json!({})),
        any::<u32>().prop_map(|v| json!(v)),
    ]
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(256))]

    #[test]
    fn arbitrary_bytes_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..256)) {
        check(&bytes)?;
    }

    #[test]
    fn mutated_demo_cards_never_panic(edits in proptest::collection::vec(edit(), 1..8)) {
        check(&mutate(demo_card(), &edits))?;
    }

    #[test]
    fn any_value_in_any_field_never_panics(
        picks in proptest::collection::vec((any::<usize>(), json_value()), 1..4),
    ) {
        let mut card: serde_json::Value = serde_json::from_slice(&demo_card()).unwrap();
        for (pick, value) in picks {
            let mut fields = Vec::new();
            leaves(&card, String::new(), &mut fields);
            if fields.is_empty() {
                break;
            }
            let field = &fields[pick % fields.len()];
            *card.pointer_mut(field).unwrap() = value;
        }
        check(card.to_string().as_bytes())?;
    }
}

#[test]
fn demo_card_resolves_and_writes_back_unchanged() {
    let bytes = demo_card();
    let (_dir, path) = write(&bytes);
    let files = resolve_model(&path).unwrap();
    assert_eq!(
        serde_json::to_value(&files.card).unwrap(),
        serde_json::from_slice::<serde_json::Value>(&bytes).unwrap()
    );
}
