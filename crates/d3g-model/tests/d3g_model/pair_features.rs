//! Pair geometry in the whole model: the paper's presets have none, `boxes_depth` needs an
//! RGB-D input, and with it the graph logits read the depth plane (and only through the
//! graph head: the detector's outputs do not change when only the head's features do).

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use d3g_model::config::D3gConfig;
use d3g_model::d3g::{D3g, ForwardOptions};
use d3g_model::graph_head::PairFeatures;
use d3g_model::ModelError;
use d3g_testkit::tensor::max_abs_diff;

fn with_pairs(cfg: D3gConfig, kind: PairFeatures) -> D3gConfig {
    let mut cfg = cfg;
    cfg.graph.pair_features = kind;
    cfg
}

#[test]
fn paper_presets_have_no_pair_features() {
    for cfg in [D3gConfig::detr_r50(), D3gConfig::detr_r50_rgbd()] {
        assert_eq!(cfg.graph.pair_features, PairFeatures::None);
    }
    assert_eq!(
        D3gConfig::cpu_small().graph.pair_features,
        PairFeatures::Boxes
    );
    let rgbd = D3gConfig::cpu_small_rgbd();
    assert_eq!(rgbd.graph.pair_features, PairFeatures::BoxesDepth);
    assert_eq!(rgbd.input_channels(), 4);
    rgbd.validate().unwrap();
}

#[test]
fn boxes_depth_needs_an_rgbd_model() {
    let err = with_pairs(D3gConfig::tiny(), PairFeatures::BoxesDepth)
        .validate()
        .unwrap_err();
    match err {
        ModelError::Config { field, reason } => {
            assert_eq!(field, "graph.pair_features");
            assert!(reason.contains("depth"), "{reason}");
        }
        other => panic!("expected a config error, got {other:?}"),
    }
    with_pairs(D3gConfig::tiny(), PairFeatures::Boxes)
        .validate()
        .unwrap();
    with_pairs(
        D3gConfig::tiny().with_input_channels(4),
        PairFeatures::BoxesDepth,
    )
    .validate()
    .unwrap();
}

#[test]
fn graph_logits_read_the_depth_plane() {
    let dev = Device::Cpu;
    let cfg = with_pairs(
        D3gConfig::tiny().with_input_channels(4),
        PairFeatures::BoxesDepth,
    );
    let vm = VarMap::new();
    let model = D3g::new(&cfg, VarBuilder::from_varmap(&vm, DType::F32, &dev)).unwrap();
    // Give the zero-initialised output layer of pair_embed some weight, so the features
    // reach the logits.
    let w = vm.data().lock().unwrap()["graph_embed.pair_embed.layers.1.weight"].clone();
    w.set(&Tensor::randn(0f32, 0.5, w.dims(), &dev).unwrap())
        .unwrap();
    // Zero the depth plane's stem weights: the detector then ignores depth entirely.
    let stem = vm.data().lock().unwrap()[&cfg.stem_weight_key()].clone();
    d3g_model::backbone::zero_extra_input_planes(&stem).unwrap();
    let s = cfg.detr.image_size;
    let rgb = Tensor::randn(0f32, 1.0, (2, 3, s, s), &dev).unwrap();
    let flat = Tensor::zeros((2, 1, s, s), DType::F32, &dev).unwrap();
    let ramp = Tensor::arange(0f32, (s * s) as f32, &dev)
        .unwrap()
        .affine(3.0 / (s * s) as f64, -1.5)
        .unwrap()
        .reshape((1, 1, s, s))
        .unwrap()
        .repeat((2, 1, 1, 1))
        .unwrap();
    let run = |depth: &Tensor| {
        let input = Tensor::cat(&[&rgb, depth], 1).unwrap();
        model.forward(&input, ForwardOptions::inference()).unwrap()
    };
    let (a, b) = (run(&flat), run(&ramp));
    assert_eq!(max_abs_diff(&a.detr.pred_boxes, &b.detr.pred_boxes), 0.0);
    let (ga, gb) = (a.graph_logits.unwrap(), b.graph_logits.unwrap());
    assert_eq!(ga.dims(), gb.dims());
    assert!(
        max_abs_diff(&ga, &gb) > 1e-4,
        "the graph logits ignore depth"
    );
}
