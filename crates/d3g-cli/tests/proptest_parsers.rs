//! Property tests of the model card reader (`checkpoint::resolve_model`): arbitrary bytes,
//! mutated copies of the demo card and cards with any value in any field give `Ok` or an
//! error naming the card, never a panic; a card that resolves, written back, resolves to the
//! same card.
//!
//! The same reader runs under libFuzzer in `fuzz/` (docs/fuzzing.md).

use d3g_testkit::{edit_favouring, json_leaves, mutate, JSON_BYTES};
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
    fn mutated_demo_cards_never_panic(edits in proptest::collection::vec(edit_favouring(JSON_BYTES), 1..8)) {
        check(&mutate(demo_card(), &edits))?;
    }

    #[test]
    fn any_value_in_any_field_never_panics(
        picks in proptest::collection::vec((any::<usize>(), json_value()), 1..4),
    ) {
        let mut card: serde_json::Value = serde_json::from_slice(&demo_card()).unwrap();
        for (pick, value) in picks {
            let mut fields = Vec::new();
            json_leaves(&card, String::new(), &mut fields);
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
