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
        D3gConfig::deformable_r50(),
        D3gConfig::cpu_small_deformable(),
        D3gConfig::cpu_small_deformable_rgbd(),
        D3gConfig::tiny_deformable(),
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

/// The values in a freshly built model's variables.
fn built_count(cfg: &D3gConfig) -> u64 {
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
    D3g::new(cfg, vb).unwrap();
    vm.all_vars().iter().map(|v| v.elem_count() as u64).sum()
}

#[test]
fn the_parameter_count_from_the_configuration_is_the_built_models() {
    use d3g_model::graph_head::{EdgeInit, PairFeatures};
    let edits: Vec<(&str, Edit)> = vec![
        ("tiny", |_| {}),
        ("learned queries, pre-norm", |c| {
            c.detr.query_selection = QuerySelection::Learned;
            c.detr.pre_norm = true;
        }),
        ("memory content", |c| {
            c.detr.query_selection = QuerySelection::TwoStageMemory
        }),
        ("denoising", |c| {
            c.detr.denoising = Some(DenoisingConfig::dn_detr(3))
        }),
        ("stride 16, 3 stages", |c| {
            c.detr.backbone.stride16 = true;
            c.detr.backbone.kind = BackboneKind::Small {
                channels: vec![8, 12, 16],
            };
        }),
        ("rgbd, depth pair features", |c| {
            *c = c.clone().with_input_channels(4);
            c.graph.pair_features = PairFeatures::BoxesDepth;
        }),
        ("summed edges, no layer norm", |c| {
            c.graph.edge_init = EdgeInit::Sum;
            c.graph.layer_norm = false;
            c.graph.pair_features = PairFeatures::Boxes;
        }),
        ("resnet18 at stride 16", |c| {
            c.detr.backbone.kind = BackboneKind::ResNet18;
            c.detr.backbone.stride16 = true;
            c.detr.image_size = 256;
        }),
        ("resnet34", |c| {
            c.detr.backbone.kind = BackboneKind::ResNet34;
            c.detr.image_size = 256;
        }),
    ];
    for (name, edit) in edits {
        let mut cfg = D3gConfig::tiny();
        edit(&mut cfg);
        cfg.validate().unwrap();
        assert_eq!(cfg.parameter_count(), built_count(&cfg), "{name}");
    }
    let deformable_edits: Vec<(&str, Edit)> = vec![
        ("tiny deformable", |_| {}),
        ("one level", |c| {
            c.detr.deformable.as_mut().unwrap().num_feature_levels = 1
        }),
        ("five levels, other points", |c| {
            let def = c.detr.deformable.as_mut().unwrap();
            (def.num_feature_levels, def.enc_n_points, def.dec_n_points) = (5, 3, 1);
        }),
        ("sigmoid classes, rgbd", |c| {
            *c = c.clone().with_input_channels(4);
            c.detr.deformable.as_mut().unwrap().sigmoid_classes = true;
        }),
        ("resnet18", |c| {
            c.detr.backbone.kind = BackboneKind::ResNet18;
            c.detr.backbone.small_stride = None;
            c.detr.image_size = 128;
        }),
        ("egtr head, three decoder layers", |c| {
            c.relation_head = d3g_model::config::RelationHead::Egtr(Default::default());
            c.detr.dec_layers = 3;
        }),
    ];
    for (name, edit) in deformable_edits {
        let mut cfg = D3gConfig::tiny_deformable();
        edit(&mut cfg);
        cfg.validate().unwrap();
        assert_eq!(cfg.parameter_count(), built_count(&cfg), "{name}");
    }
    for cfg in [
        D3gConfig::cpu_small(),
        D3gConfig::cpu_small_rgbd(),
        D3gConfig::detr_r50_rgbd(),
        D3gConfig::cpu_small_deformable_rgbd(),
        D3gConfig::deformable_r50(),
        D3gConfig::cpu_small_egtr(),
    ] {
        assert_eq!(cfg.parameter_count(), built_count(&cfg));
    }
    // The paper's model (building it takes a while): the ResNet-50 backbone's 23.56 M with
    // its batch-norm statistics, 43.66 M in all.
    let paper = D3gConfig::detr_r50().parameter_counts();
    assert_eq!(paper.backbone, 23_561_152);
    assert_eq!(paper.total(), 43_657_128);
}

#[test]
fn a_card_of_billions_of_parameters_is_refused_before_anything_is_built() {
    use d3g_model::limits::MAX_PARAMETERS;
    // Every field within its own bound; together 2.4 G parameters (9.7 GB in f32).
    let mut cfg = D3gConfig::cpu_small();
    cfg.detr.backbone.kind = BackboneKind::Small {
        channels: vec![4096; 4],
    };
    let count = cfg.parameter_count();
    assert!(count > 2_000_000_000, "{count}");
    let start = std::time::Instant::now();
    let err = cfg.validate().unwrap_err();
    assert!(matches!(&err, ModelError::Config { field, .. } if field == "parameters"));
    let msg = err.to_string();
    assert!(
        msg.contains(&count.to_string())
            && msg.contains("MAX_PARAMETERS")
            && msg.contains(&MAX_PARAMETERS.to_string()),
        "{msg}"
    );
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
    assert!(matches!(D3g::new(&cfg, vb), Err(ModelError::Config { .. })));
    assert!(vm.all_vars().is_empty());
    assert!(start.elapsed().as_secs() < 5);
    // Counting never overflows, whatever the numbers.
    cfg.detr.backbone.kind = BackboneKind::Small {
        channels: vec![usize::MAX; 3],
    };
    assert_eq!(cfg.parameter_count(), u64::MAX);
}
