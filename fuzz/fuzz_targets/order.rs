//! `<v>_order.csv` and `<v>_order.json`: the text parsers behind `d3g_data::order::read`,
//! and `read` itself on a file (byte-order mark, UTF-8 check, choice by extension).
#![no_main]

use std::path::Path;

use libfuzzer_sys::fuzz_target;

#[path = "common.rs"]
mod common;

fuzz_target!(|data: &[u8]| {
    if let Ok(text) = std::str::from_utf8(data) {
        for graph in [
            d3g_data::order::parse_csv(text, Path::new("fuzz_order.csv")),
            d3g_data::order::parse_json(text, Path::new("fuzz_order.json")),
        ]
        .into_iter()
        .flatten()
        {
            let n = graph.len();
            assert!(
                graph.iter().all(|row| row.len() == n),
                "graph is not square"
            );
            assert!(
                graph.iter().flatten().all(|&c| c <= 1),
                "graph entry is not 0/1"
            );
        }
    }
    for name in ["0_order.csv", "0_order.json"] {
        let path = common::write(name, data);
        let _ = d3g_data::order::read(&path);
    }
});
