//! The evaluation JSON Lines file (`d3g_metrics::evaluate_reader`), under both protocols.
#![no_main]

use std::path::Path;

use d3g_metrics::{evaluate_reader, EvalConfig, ImageRecord, Protocol};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    for protocol in [Protocol::D3g, Protocol::Clean] {
        let cfg = EvalConfig::new(protocol);
        let _ = evaluate_reader(data, Path::new("fuzz.jsonl"), &cfg);
    }
    // A record that parses and validates survives a write → read round trip.
    for line in data.split(|&b| b == b'\n') {
        if let Ok(record) = serde_json::from_slice::<ImageRecord>(line) {
            if record.validate().is_ok() {
                let text = serde_json::to_string(&record).expect("serialize a valid record");
                let back: ImageRecord = serde_json::from_str(&text).expect("re-read a record");
                assert_eq!(back, record);
            }
        }
    }
});
