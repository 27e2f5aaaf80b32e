//! Absurd sizes in a configuration (a model card read from disk) are errors naming their
//! field, raised before anything is allocated; every preset stays well inside the bounds.

use candle_core::{DType, Device};
use candle_nn::{VarBuilder, VarMap};
use d3g_model::backbone::BackboneKind;
use d3g_model::config::{D3gConfig, DenoisingConfig, QuerySelection};
use d3g_model::d3g::D3g;
use d3g_model::ModelError;

/// A change to a valid configuration.
type Edit = fn(&mut D3gConfig);

fn field_of(cfg: &D3gConfig) -> String {
    match cfg.validate() {
        Err(ModelError::Config { field, reason }) => {
            assert!(!reason.is_empty() && !reason.ends_with('.'), "{reason}");
            field
        }
        other => panic!("expected a config error, got {other:?}"),
    }
}

#[test]
fn a_model_card_with_a_huge_image_size_is_refused_before_building() {
    let mut json: serde_json::Value = serde_json::to_value(D3gConfig::cpu_small()).unwrap();
    json["detr"]["image_size"] = serde_json::json!(100_000);
    let cfg: D3gConfig = serde_json::from_value(json).unwrap();
    let err = cfg.validate().unwrap_err().to_string();
    assert_eq!(
        err,
        "invalid config: detr.image_size: must be at most 4096, got 100000"
    );
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
    assert!(matches!(D3g::new(&cfg, vb), Err(ModelError::Config { .. })));
    assert!(vm.all_vars().is_empty());
}

#[test]
fn every_size_has_an_upper_bound_naming_its_field() {
    let cases: Vec<(Edit, &str)> = vec![
        (|c| c.detr.image_size = 8192, "detr.image_size"),
        (|c| c.detr.hidden_dim = 8192, "detr.hidden_dim"),
        (|c| c.detr.dim_feedforward = 100_000, "detr.dim_feedforward"),
        (|c| c.detr.enc_layers = 65, "detr.enc_layers"),
        (|c| c.detr.dec_layers = 1000, "detr.dec_layers"),
        (|c| c.detr.num_queries = 1001, "detr.num_queries"),
        (|c| c.detr.num_classes = 100_001, "detr.num_classes"),
        (
            |c| c.detr.denoising = Some(DenoisingConfig::dn_detr(101)),
            "detr.denoising.groups",
        ),
        (
            |c| c.detr.denoising = Some(DenoisingConfig::dn_detr(0)),
            "detr.denoising.groups",
        ),
        (
            |c| {
                c.detr.denoising = Some(DenoisingConfig {
                    label_noise: f64::NAN,
                    ..DenoisingConfig::dn_detr(1)
                })
            },
            "detr.denoising.label_noise",
        ),
        (
            |c| {
                c.detr.denoising = Some(DenoisingConfig {
                    box_noise: 1.5,
                    ..DenoisingConfig::dn_detr(1)
                })
            },
            "detr.denoising.box_noise",
        ),
        (
            |c| {
                c.detr.query_selection = QuerySelection::Learned;
                c.detr.denoising = Some(DenoisingConfig::dn_detr(1));
            },
            "detr.denoising",
        ),
        (
            |c| {
                c.detr.backbone.kind = BackboneKind::Small {
                    channels: vec![8, 5000],
                }
            },
            "detr.backbone.kind.Small.channels[1]",
        ),
        (
            |c| {
                c.detr.backbone.kind = BackboneKind::Small {
                    channels: vec![8; 17],
                }
            },
            "detr.backbone.kind.Small.channels",
        ),
        // Within each field's bound, too much together.
        (
            |c| {
                c.detr.hidden_dim = 4096;
                c.detr.dim_feedforward = 16384;
                c.detr.enc_layers = 64;
                c.detr.dec_layers = 64;
                c.graph.in_dim = 4096;
            },
            "detr",
        ),
        // 4096 at stride 8: a 512×512 token grid.
        (|c| c.detr.image_size = 4096, "detr.image_size"),
        (|c| c.graph.hidden_dim = 8192, "graph.hidden_dim"),
        (|c| c.graph.num_layers = 65, "graph.num_layers"),
        (
            |c| {
                c.graph.hidden_dim = 4096;
                c.graph.num_layers = 64;
            },
            "graph",
        ),
        (
            |c| {
                c.detr.query_selection = QuerySelection::Learned;
                c.detr.num_queries = 1000;
                c.graph.hidden_dim = 2048;
            },
            "graph.hidden_dim",
        ),
    ];
    for (edit, field) in cases {
        let mut cfg = D3gConfig::tiny();
        edit(&mut cfg);
        assert_eq!(field_of(&cfg), field);
    }
}

#[test]
fn presets_and_large_but_sane_models_pass() {
    for cfg in [
        D3gConfig::detr_r50(),
        D3gConfig::detr_r50_rgbd(),
        D3gConfig::cpu_small(),
        D3gConfig::cpu_small_rgbd(),
        D3gConfig::tiny(),
    ] {
        cfg.validate().unwrap();
    }
    let mut big = D3gConfig::detr_r50();
    big.detr.image_size = 4096;
    big.detr.num_queries = 1000;
    big.detr.num_classes = 100_000;
    big.detr.enc_layers = 64;
    big.detr.dec_layers = 64;
    big.validate().unwrap();
}
