//! Gradients of the graph layer and head: every parameter gets a non-zero gradient that
//! matches central finite differences (f64, small shapes), and dropout behaves.
//!
//! candle 0.11's fused softmax / layer-norm kernels drop gradients silently; the head uses
//! its own fused ops with hand-written backward passes, so these tests are what proves them.

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use d3g_model::graph_head::{EdgeInit, GraphHead, GraphHeadConfig, GraphTransformerLayer};
use d3g_model::isa;
use d3g_testkit::tensor::max_abs_diff;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn random(shape: &[usize], seed: u64, scale: f64) -> Tensor {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let n: usize = shape.iter().product();
    let v: Vec<f64> = (0..n)
        .map(|_| rng.random_range(-1.0..1.0) * scale)
        .collect();
    Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
}

/// Re-draws every parameter of `vm` (so norms and biases are not at their trivial init).
fn randomise(vm: &VarMap, seed: u64) {
    let data = vm.data().lock().unwrap();
    let mut names: Vec<&String> = data.keys().collect();
    names.sort();
    for (i, name) in names.into_iter().enumerate() {
        let var = &data[name];
        let scale = if var.rank() == 2 {
            1.5 / (var.dim(1).unwrap() as f64).sqrt()
        } else {
            0.5
        };
        let mut t = random(var.dims(), seed + i as u64, scale);
        if name.contains("norm") && name.ends_with("weight") {
            t = (t + 1.0).unwrap();
        }
        var.set(&t).unwrap();
    }
}

/// Checks analytic against central-difference gradients for every entry of every variable.
fn check_gradients(vars: &[(String, Var)], loss: &dyn Fn() -> f64, loss_t: &dyn Fn() -> Tensor) {
    let grads = loss_t().backward().unwrap();
    let eps = 1e-6;
    for (name, var) in vars {
        let g = grads
            .get(var)
            .unwrap_or_else(|| panic!("no gradient reaches {name}"));
        let g = g.flatten_all().unwrap().to_vec1::<f64>().unwrap();
        let norm: f64 = g.iter().map(|v| v * v).sum::<f64>().sqrt();
        assert!(norm > 1e-8, "{name}: gradient is zero");
        let base = var.flatten_all().unwrap().to_vec1::<f64>().unwrap();
        for idx in 0..base.len() {
            let mut v = base.clone();
            v[idx] = base[idx] + eps;
            var.set(&Tensor::from_vec(v.clone(), var.dims(), &Device::Cpu).unwrap())
                .unwrap();
            let up = loss();
            v[idx] = base[idx] - eps;
            var.set(&Tensor::from_vec(v, var.dims(), &Device::Cpu).unwrap())
                .unwrap();
            let down = loss();
            let fd = (up - down) / (2.0 * eps);
            let err = (fd - g[idx]).abs();
            assert!(
                err <= 1e-6 * fd.abs().max(1.0),
                "{name}[{idx}]: analytic {} vs finite difference {fd}",
                g[idx]
            );
        }
        var.set(&Tensor::from_vec(base, var.dims(), &Device::Cpu).unwrap())
            .unwrap();
    }
}

fn named_vars(vm: &VarMap) -> Vec<(String, Var)> {
    let mut v: Vec<(String, Var)> = vm
        .data()
        .lock()
        .unwrap()
        .iter()
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

fn small_cfg(edge_init: EdgeInit, layers: usize) -> GraphHeadConfig {
    GraphHeadConfig {
        in_dim: 5,
        hidden_dim: 4,
        num_heads: 2,
        num_layers: layers,
        edge_init,
        layer_norm: true,
        dropout: 0.0,
        pair_features: Default::default(),
    }
}

#[test]
fn layer_gradients_match_finite_differences() {
    isa::for_each_available(|isa| {
        eprintln!("kernels: {isa}");
        let cfg = small_cfg(EdgeInit::Concat, 1);
        let vm = VarMap::new();
        let layer = GraphTransformerLayer::new(
            &cfg,
            VarBuilder::from_varmap(&vm, DType::F64, &Device::Cpu),
        )
        .unwrap();
        randomise(&vm, 100);
        let h = Var::from_tensor(&random(&[2, 3, 4], 1, 1.0)).unwrap();
        let e = Var::from_tensor(&random(&[2, 3, 3, 4], 2, 1.0)).unwrap();
        let (mh, me) = (random(&[2, 3, 4], 3, 1.0), random(&[2, 3, 3, 4], 4, 1.0));
        let loss_t = || {
            let (ho, eo) = layer.forward(&h, &e, false).unwrap();
            ((ho * &mh).unwrap().sum_all().unwrap() + (eo * &me).unwrap().sum_all().unwrap())
                .unwrap()
        };
        let loss = || loss_t().to_scalar::<f64>().unwrap();
        let mut vars = named_vars(&vm);
        assert_eq!(vars.len(), 4 + 2 * 2 + 4 * 2 + 4 * 2);
        vars.push(("input h".into(), h.clone()));
        vars.push(("input e".into(), e.clone()));
        check_gradients(&vars, &loss, &loss_t);
        Ok::<(), std::convert::Infallible>(())
    })
    .unwrap()
}

#[test]
fn head_gradients_match_finite_differences() {
    isa::for_each_available(|isa| {
        eprintln!("kernels: {isa}");
        for (mode, seed) in [(EdgeInit::Concat, 200), (EdgeInit::Mul, 300)] {
            let cfg = small_cfg(mode, 2);
            let vm = VarMap::new();
            let head = GraphHead::new(&cfg, VarBuilder::from_varmap(&vm, DType::F64, &Device::Cpu))
                .unwrap();
            randomise(&vm, seed);
            let hs = Var::from_tensor(&random(&[2, 1, 3, 5], seed + 1, 1.0)).unwrap();
            let target = random(&[2, 1, 3, 3], seed + 2, 1.0);
            let loss_t = || {
                (head.forward(&hs, false).unwrap() * &target)
                    .unwrap()
                    .sum_all()
                    .unwrap()
            };
            let loss = || loss_t().to_scalar::<f64>().unwrap();
            // The last layer's node stream does not reach the logits (as in the reference,
            // where those parameters get no gradient): V, O_h, norm*_h and FFN_h of layer 1.
            let dead = |n: &str| {
                n.starts_with("graph_transformer_layers.1.")
                    && (n.contains("_h") || n.contains("attention.V"))
            };
            let (mut vars, unused): (Vec<_>, Vec<_>) =
                named_vars(&vm).into_iter().partition(|(n, _)| !dead(n));
            assert_eq!(unused.len(), 1 + 2 + 2 + 2 + 2 + 2);
            let grads = loss_t().backward().unwrap();
            for (name, var) in &unused {
                assert!(
                    grads.get(var).is_none(),
                    "{name} should not reach the logits"
                );
            }
            vars.push(("input hs".into(), hs.clone()));
            check_gradients(&vars, &loss, &loss_t);
        }
        Ok::<(), std::convert::Infallible>(())
    })
    .unwrap()
}

#[test]
fn dropout_only_in_training() {
    let cfg = GraphHeadConfig {
        dropout: 0.5,
        ..small_cfg(EdgeInit::Concat, 1)
    };
    let vm = VarMap::new();
    let head =
        GraphHead::new(&cfg, VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu)).unwrap();
    randomise_f32(&vm);
    let hs = random(&[1, 2, 4, 5], 9, 1.0).to_dtype(DType::F32).unwrap();
    let a = head.forward(&hs, false).unwrap();
    let b = head.forward(&hs, false).unwrap();
    let spread = |x: &Tensor| {
        let v = x.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let (lo, hi) = v
            .iter()
            .fold((f32::MAX, f32::MIN), |(l, h), &x| (l.min(x), h.max(x)));
        hi - lo
    };
    // With every ReLU of `edge_cls` dead the logits are one constant and no dropout mask
    // could change them: the weights must give a head whose output depends on its input.
    assert!(
        spread(&a) > 1e-3,
        "the test head is degenerate (constant logits)"
    );
    let diff = max_abs_diff;
    assert_eq!(diff(&a, &b), 0.0, "eval mode is deterministic");
    // candle's dropout masks cannot be seeded: a single draw on a shape this small can
    // leave the output (nearly) unchanged, so take the largest change over a few draws.
    let changed = (0..8)
        .map(|_| diff(&a, &head.forward(&hs, true).unwrap()))
        .fold(0.0, f64::max);
    assert!(changed > 1e-4, "training mode applies dropout");
    let no_drop = GraphHead::new(
        &GraphHeadConfig {
            dropout: 0.0,
            ..cfg
        },
        VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu),
    )
    .unwrap();
    assert_eq!(
        diff(&no_drop.forward(&hs, true).unwrap(), &a),
        0.0,
        "dropout 0 trains deterministically"
    );
}

/// Seeded values for every variable, in name order (a `VarMap` is a `HashMap`, whose
/// iteration order changes from run to run).
fn randomise_f32(vm: &VarMap) {
    let data = vm.data().lock().unwrap();
    let mut vars: Vec<_> = data.iter().collect();
    vars.sort_by(|a, b| a.0.cmp(b.0));
    for (i, (_, var)) in vars.into_iter().enumerate() {
        var.set(
            &random(var.dims(), 500 + i as u64, 0.7)
                .to_dtype(DType::F32)
                .unwrap(),
        )
        .unwrap();
    }
}
