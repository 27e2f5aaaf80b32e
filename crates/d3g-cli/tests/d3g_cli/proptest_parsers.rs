//! Property tests of the model card reader (`model_files::resolve_model`): arbitrary bytes,
//! mutated copies of the demo card and cards with any value in any field give `Ok` or an
//! error naming the card, never a panic; a card that resolves, written back, resolves to the
//! same card.
//!
//! The same reader runs under libFuzzer in `fuzz/` (docs/fuzzing.md).

use d3g_testkit::{
    edit_favouring, json_value, mutate, temp_file, with_leaves_replaced, JSON_BYTES,
};
use std::path::{Path, PathBuf};

use d3g_model::model_files::resolve_model;
use proptest::prelude::*;

fn demo_card() -> Vec<u8> {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fixtures/demo/d3g-demo.json");
    std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// Writes `bytes` as `model.json` in a fresh temporary folder (the weights it names,
/// `model.safetensors`, need not exist for the card to resolve).
fn write(bytes: &[u8]) -> (tempfile::TempDir, PathBuf) {
    temp_file("model.json", bytes)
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

/// Values for a card's fields: the shared ones, a few a card may hold, and any `u32`.
fn card_value() -> impl Strategy<Value = serde_json::Value> {
    use serde_json::json;
    let card = vec![json!(3), json!(1u64 << 31), json!(true), json!("Small")];
    prop_oneof![
        13 => json_value(card),
        1 => any::<u32>().prop_map(|v| json!(v)),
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
        card in with_leaves_replaced(serde_json::from_slice(&demo_card()).unwrap(), card_value()),
    ) {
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
