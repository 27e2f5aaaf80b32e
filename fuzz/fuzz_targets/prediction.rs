//! The prediction JSON that `d3g plan` reads (`d3g_plan::PredictionFile`): load and check
//! it from a file and from memory, plan on it with its own thresholds (for every target
//! object too), and compare its stored lists with its matrix.
#![no_main]

use d3g_plan::PredictionFile;
use d3g_plan::{plan_prediction, render_text, stored_list_disagreements, PlanConfig};
use libfuzzer_sys::fuzz_target;

#[path = "common.rs"]
mod common;

fuzz_target!(|data: &[u8]| {
    let path = common::write("prediction.json", data);
    let loaded = PredictionFile::load(&path);
    if let Ok(text) = std::str::from_utf8(data) {
        assert_eq!(
            PredictionFile::from_json(text).ok(),
            loaded.as_ref().ok().cloned(),
            "file and memory readers disagree"
        );
    }
    let Ok(pred) = loaded else {
        return;
    };
    let _ = stored_list_disagreements(&pred);
    let cfg = PlanConfig {
        score_thresh: pred.score_thresh,
        edge_thresh: pred.edge_thresh,
    };
    let targets = std::iter::once(None).chain((0..pred.objects.len().min(8)).map(Some));
    for target in targets {
        if let Ok(plan) = plan_prediction(&pred, &cfg, target) {
            let _ = render_text(&plan, &|i| format!("#{i}"));
        }
    }
});
