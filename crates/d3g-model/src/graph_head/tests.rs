//! Unit tests of the head's configuration, construction and orientation helpers.

use super::*;
use candle_core::{DType, Device};
use candle_nn::VarMap;

#[test]
fn validate_reports_each_rule() {
    let ok = GraphHeadConfig::d3g();
    assert!(ok.validate().is_ok());
    let cases: [(GraphHeadConfig, &str); 6] = [
        (
            GraphHeadConfig {
                in_dim: 0,
                ..ok.clone()
            },
            "in_dim",
        ),
        (
            GraphHeadConfig {
                hidden_dim: 1,
                num_heads: 1,
                ..ok.clone()
            },
            "hidden_dim",
        ),
        (
            GraphHeadConfig {
                num_heads: 0,
                ..ok.clone()
            },
            "num_heads",
        ),
        (
            GraphHeadConfig {
                num_heads: 3,
                ..ok.clone()
            },
            "num_heads",
        ),
        (
            GraphHeadConfig {
                hidden_dim: 9,
                num_heads: 3,
                ..ok.clone()
            },
            "hidden_dim",
        ),
        (
            GraphHeadConfig {
                dropout: 1.0,
                ..ok.clone()
            },
            "dropout",
        ),
    ];
    for (cfg, field) in cases {
        match cfg.validate() {
            Err(ModelError::Config { field: f, .. }) => assert_eq!(f, field, "{cfg:?}"),
            other => panic!("{cfg:?}: expected a config error on {field}, got {other:?}"),
        }
    }
    // Odd widths are fine when the edge features are not split in halves.
    let sum = GraphHeadConfig {
        hidden_dim: 9,
        num_heads: 3,
        edge_init: EdgeInit::Sum,
        ..ok
    };
    assert!(sum.validate().is_ok());
}

#[test]
fn config_serde_round_trip() {
    let cfg = GraphHeadConfig {
        edge_init: EdgeInit::Diff,
        ..GraphHeadConfig::cpu_small(64)
    };
    let json = serde_json::to_string(&cfg).unwrap();
    assert!(json.contains("\"edge_init\":\"diff\""), "{json}");
    assert_eq!(serde_json::from_str::<GraphHeadConfig>(&json).unwrap(), cfg);
    // A config written before pair features existed reads as the paper's head.
    assert!(json.contains(",\"pair_features\":\"none\""), "{json}");
    let old = json.replace(",\"pair_features\":\"none\"", "");
    assert_eq!(serde_json::from_str::<GraphHeadConfig>(&old).unwrap(), cfg);
    let depth = json.replace("\"none\"", "\"boxes_depth\"");
    let parsed: GraphHeadConfig = serde_json::from_str(&depth).unwrap();
    assert_eq!(parsed.pair_features, PairFeatures::BoxesDepth);
    assert_eq!("mul".parse::<EdgeInit>().unwrap(), EdgeInit::Mul);
    assert!("div".parse::<EdgeInit>().is_err());
}

#[test]
fn parameter_names_follow_the_reference_state_dict() -> Result<()> {
    let cfg = GraphHeadConfig {
        num_layers: 1,
        ..GraphHeadConfig::cpu_small(16)
    };
    let vm = VarMap::new();
    GraphHead::new(
        &cfg,
        VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu).pp("graph_embed"),
    )?;
    let data = vm.data().lock().unwrap();
    let mut names: Vec<(String, Vec<usize>)> = data
        .iter()
        .map(|(k, v)| (k.clone(), v.dims().to_vec()))
        .collect();
    names.sort();
    let l = "graph_embed.graph_transformer_layers.0";
    let mut expected: Vec<(String, Vec<usize>)> = vec![
        ("graph_embed.proj_e1.weight".into(), vec![64, 16]),
        ("graph_embed.proj_e1.bias".into(), vec![64]),
        ("graph_embed.proj_e2.weight".into(), vec![64, 16]),
        ("graph_embed.proj_e2.bias".into(), vec![64]),
        ("graph_embed.proj_node_input.weight".into(), vec![128, 16]),
        ("graph_embed.proj_node_input.bias".into(), vec![128]),
        ("graph_embed.edge_cls.layers.0.weight".into(), vec![64, 128]),
        ("graph_embed.edge_cls.layers.0.bias".into(), vec![64]),
        ("graph_embed.edge_cls.layers.1.weight".into(), vec![64, 64]),
        ("graph_embed.edge_cls.layers.1.bias".into(), vec![64]),
        ("graph_embed.edge_cls.layers.2.weight".into(), vec![1, 64]),
        ("graph_embed.edge_cls.layers.2.bias".into(), vec![1]),
    ];
    for p in ["Q", "K", "V", "proj_e"] {
        expected.push((format!("{l}.attention.{p}.weight"), vec![128, 128]));
    }
    for p in ["O_h", "O_e"] {
        expected.push((format!("{l}.{p}.weight"), vec![128, 128]));
        expected.push((format!("{l}.{p}.bias"), vec![128]));
    }
    for s in ["h", "e"] {
        for n in ["norm1", "norm2"] {
            expected.push((format!("{l}.{n}_{s}.weight"), vec![128]));
            expected.push((format!("{l}.{n}_{s}.bias"), vec![128]));
        }
        expected.push((format!("{l}.FFN_{s}_layer1.weight"), vec![256, 128]));
        expected.push((format!("{l}.FFN_{s}_layer1.bias"), vec![256]));
        expected.push((format!("{l}.FFN_{s}_layer2.weight"), vec![128, 256]));
        expected.push((format!("{l}.FFN_{s}_layer2.bias"), vec![128]));
    }
    expected.sort();
    assert_eq!(names, expected);
    Ok(())
}

#[test]
fn pair_features_add_only_pair_embed_and_start_as_the_paper_head() -> Result<()> {
    let dev = Device::Cpu;
    let plain_cfg = GraphHeadConfig {
        num_layers: 1,
        ..GraphHeadConfig::cpu_small(16)
    };
    let pair_cfg = GraphHeadConfig {
        pair_features: PairFeatures::Boxes,
        ..plain_cfg.clone()
    };
    let (plain_vm, pair_vm) = (VarMap::new(), VarMap::new());
    let plain = GraphHead::new(
        &plain_cfg,
        VarBuilder::from_varmap(&plain_vm, DType::F32, &dev),
    )?;
    let paired = GraphHead::new(
        &pair_cfg,
        VarBuilder::from_varmap(&pair_vm, DType::F32, &dev),
    )?;
    let plain_names: Vec<String> = plain_vm.data().lock().unwrap().keys().cloned().collect();
    let mut extra: Vec<(String, Vec<usize>)> = pair_vm
        .data()
        .lock()
        .unwrap()
        .iter()
        .filter(|(k, _)| !plain_names.contains(k))
        .map(|(k, v)| (k.clone(), v.dims().to_vec()))
        .collect();
    extra.sort();
    let p = pair_geometry::BOX_FEATURES;
    assert_eq!(
        extra,
        vec![
            ("pair_embed.layers.0.bias".to_string(), vec![128]),
            ("pair_embed.layers.0.weight".to_string(), vec![128, p]),
            ("pair_embed.layers.1.bias".to_string(), vec![128]),
            ("pair_embed.layers.1.weight".to_string(), vec![128, 128]),
        ]
    );
    // Same shared weights: the zero-initialised output layer makes the logits identical.
    for (k, v) in plain_vm.data().lock().unwrap().iter() {
        pair_vm.data().lock().unwrap()[k].set(v.as_tensor())?;
    }
    let hs = Tensor::randn(0f32, 1.0, (2, 1, 3, 16), &dev)?;
    let boxes = Tensor::rand(0.2f32, 0.6, (2, 1, 3, 4), &dev)?;
    let pairs = PairInputs {
        boxes: &boxes,
        depth: None,
    };
    let a = plain.forward(&hs, false)?;
    let b = paired.forward_with_pairs(&hs, Some(&pairs), false)?;
    assert_eq!(d3g_testkit::tensor::max_abs_diff(&a, &b), 0.0);
    // Missing or misshapen boxes are errors naming what is wrong.
    let err = paired.forward(&hs, false).unwrap_err().to_string();
    assert!(err.contains("pair_features"), "{err}");
    let short = boxes.narrow(0, 0, 1)?;
    let err = paired
        .forward_with_pairs(
            &hs,
            Some(&PairInputs {
                boxes: &short,
                depth: None,
            }),
            false,
        )
        .unwrap_err()
        .to_string();
    assert!(err.contains("pair boxes"), "{err}");
    // The features reach the logits once the output layer is trained: a gradient step
    // on pair_embed changes them.
    let loss = b.sqr()?.sum_all()?;
    let grads = loss.backward()?;
    let w = pair_vm.data().lock().unwrap()["pair_embed.layers.1.weight"].clone();
    let g = grads
        .get(w.as_tensor())
        .expect("pair_embed gets a gradient");
    assert!(g.abs()?.max_all()?.to_scalar::<f32>()? > 0.0);
    w.set(&(w.as_tensor() - (g * 10.0)?)?)?;
    let c = paired.forward_with_pairs(&hs, Some(&pairs), false)?;
    assert!(d3g_testkit::tensor::max_abs_diff(&c, &b) > 0.0);
    Ok(())
}

#[test]
fn blocked_by_is_the_transpose() -> Result<()> {
    let raw = Tensor::arange(0f32, 8.0, &Device::Cpu)?.reshape((1, 2, 2, 2))?;
    let t = blocked_by_logits(&raw)?;
    assert_eq!(
        t.squeeze(0)?.to_vec3::<f32>()?,
        vec![
            vec![vec![0., 2.], vec![1., 3.]],
            vec![vec![4., 6.], vec![5., 7.]]
        ]
    );
    assert!(blocked_by_logits(&Tensor::zeros(3, DType::F32, &Device::Cpu)?).is_err());
    Ok(())
}

#[test]
fn forward_rejects_bad_input_by_name() -> Result<()> {
    // Degenerate but valid shapes give empty outputs rather than panics.
    let cfg0 = GraphHeadConfig {
        num_layers: 1,
        ..GraphHeadConfig::cpu_small(8)
    };
    let vm0 = VarMap::new();
    let head0 = GraphHead::new(
        &cfg0,
        VarBuilder::from_varmap(&vm0, DType::F32, &Device::Cpu),
    )?;
    let empty = Tensor::zeros((2, 1, 0, 8), DType::F32, &Device::Cpu)?;
    assert_eq!(head0.forward(&empty, false)?.dims(), &[2, 1, 0, 0]);
    let empty = Tensor::zeros((0, 3, 4, 8), DType::F32, &Device::Cpu)?;
    assert_eq!(head0.forward(&empty, false)?.dims(), &[0, 3, 4, 4]);
    let cfg = GraphHeadConfig {
        num_layers: 1,
        ..GraphHeadConfig::cpu_small(8)
    };
    let vm = VarMap::new();
    let head = GraphHead::new(&cfg, VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu))?;
    let bad = Tensor::zeros((2, 3, 8), DType::F32, &Device::Cpu)?;
    assert!(head
        .forward(&bad, false)
        .unwrap_err()
        .to_string()
        .contains("hs"));
    let bad = Tensor::zeros((1, 2, 3, 7), DType::F32, &Device::Cpu)?;
    assert!(head
        .forward(&bad, false)
        .unwrap_err()
        .to_string()
        .contains("in_dim"));
    let ok = Tensor::zeros((2, 1, 3, 8), DType::F32, &Device::Cpu)?;
    assert_eq!(head.forward(&ok, false)?.dims(), &[2, 1, 3, 3]);
    Ok(())
}
