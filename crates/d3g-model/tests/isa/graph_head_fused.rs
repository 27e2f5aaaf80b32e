//! The fused graph kernels (linear, pairwise score, layer norm) against the same maths in
//! plain candle ops, values and gradients, in f64.

use candle_core::{Device, Result, Tensor, Var};
use d3g_model::fused::{layer_norm, linear, linear_plain};
use d3g_model::graph_head::fused::{pairwise_score, pairwise_score_plain};
use d3g_model::isa;
use d3g_testkit::tensor::max_abs_diff;

fn randn(shape: &[usize], seed: u64) -> Tensor {
    // Deterministic pseudo-random values without a RNG dependency in the library.
    let n: usize = shape.iter().product();
    let mut s = seed
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    let v: Vec<f64> = (0..n)
        .map(|_| {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0
        })
        .collect();
    Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
}

/// Each fused op and its gradients equal the plain-candle formulation (f64).
#[test]
fn fused_ops_match_plain_candle_with_gradients() -> Result<()> {
    isa::for_each_available(|isa| {
        eprintln!("kernels: {isa}");
        let x = Var::from_tensor(&randn(&[2, 3, 5], 1))?;
        let w = Var::from_tensor(&randn(&[4, 5], 2))?;
        let b = Var::from_tensor(&randn(&[4], 3))?;
        let r = Var::from_tensor(&randn(&[2, 3, 4], 4))?;
        let m = randn(&[2, 3, 4], 5);
        for (res, relu) in [(None, false), (None, true), (Some(r.as_tensor()), false)] {
            for bias in [None, Some(b.as_tensor())] {
                let fused = linear(&x, &w, bias, res, relu)?;
                let plain = linear_plain(&x, &w, bias, res, relu)?;
                assert!(max_abs_diff(&fused, &plain) < 1e-12);
                let gf = (fused * &m)?.sum_all()?.backward()?;
                let gp = (plain * &m)?.sum_all()?.backward()?;
                for v in [x.as_tensor(), w.as_tensor(), b.as_tensor(), r.as_tensor()] {
                    match (gf.get(v), gp.get(v)) {
                        (Some(a), Some(c)) => assert!(max_abs_diff(a, c) < 1e-12),
                        (None, None) => {}
                        (a, c) => panic!(
                            "gradient presence differs: {} vs {}",
                            a.is_some(),
                            c.is_some()
                        ),
                    }
                }
            }
        }
        let q = Var::from_tensor(&randn(&[2, 3, 4], 6))?;
        let k = Var::from_tensor(&randn(&[2, 3, 4], 7))?;
        let p = Var::from_tensor(&randn(&[2, 3, 3, 4], 8))?;
        let mp = randn(&[2, 3, 3, 4], 9);
        let fused = pairwise_score(&q, &k, &p, 0.5)?;
        let plain = pairwise_score_plain(&q, &k, &p, 0.5)?;
        assert!(max_abs_diff(&fused, &plain) < 1e-12);
        let gf = (fused * &mp)?.sum_all()?.backward()?;
        let gp = (plain * &mp)?.sum_all()?.backward()?;
        for v in [&q, &k, &p] {
            assert!(max_abs_diff(gf.get(v).unwrap(), gp.get(v).unwrap()) < 1e-12);
        }
        let lw = Var::from_tensor(&randn(&[5], 10))?;
        let lb = Var::from_tensor(&randn(&[5], 11))?;
        let ml = randn(&[2, 3, 5], 12);
        let fused = layer_norm(&x, &lw, &lb, 1e-5)?;
        let plain = d3g_model::ops::layer_norm(&x, &lw, &lb, 1e-5)?;
        assert!(max_abs_diff(&fused, &plain) < 1e-12);
        let gf = (fused * &ml)?.sum_all()?.backward()?;
        let gp = (plain * &ml)?.sum_all()?.backward()?;
        for v in [&x, &lw, &lb] {
            assert!(max_abs_diff(gf.get(v).unwrap(), gp.get(v).unwrap()) < 1e-11);
        }
        Ok(())
    })
}

/// Inputs that need no gradient get none (the expensive input gradient is skipped).
#[test]
fn untracked_inputs_get_no_gradient() -> Result<()> {
    isa::for_each_available(|isa| {
        eprintln!("kernels: {isa}");
        let x = randn(&[6, 5], 1);
        let w = Var::from_tensor(&randn(&[4, 5], 2))?;
        let y = linear(&x, &w, None, None, false)?;
        let g = y.sum_all()?.backward()?;
        assert!(g.get(&x).is_none());
        assert!(g.get(&w).is_some());
        Ok(())
    })
}

/// Sets every variable of `vm` to seeded values (norm weights around 1).
fn randomise(vm: &candle_nn::VarMap, seed: u64) -> Result<()> {
    let data = vm.data().lock().unwrap();
    let mut names: Vec<&String> = data.keys().collect();
    names.sort();
    for (i, name) in names.into_iter().enumerate() {
        let var = &data[name];
        let mut t = (randn(var.dims(), seed + i as u64) * 0.3)?;
        if name.contains("norm") && name.ends_with("weight") {
            t = (t + 1.0)?;
        }
        var.set(&t)?;
    }
    Ok(())
}

/// The fused edge stream (`GraphTransformerLayer::forward`) against the layer in separate
/// ops (`forward_unfused`): outputs and the gradients of every parameter and both inputs,
/// with and without layer norm, with the loss on both streams or on one, at a width with
/// full vector lanes and a tail (F = 40, 2 heads of 20) and with more edge rows (2·17·17
/// = 578) than one chunk, on 1 and 3 threads.
#[test]
fn fused_edge_stream_matches_the_unfused_layer() -> Result<()> {
    isa::for_each_available(|isa| {
        eprintln!("kernels: {isa}");
        use candle_nn::{VarBuilder, VarMap};
        use d3g_model::graph_head::{EdgeInit, GraphHeadConfig, GraphTransformerLayer};
        let (b, n, f) = (2, 17, 40);
        for layer_norm in [true, false] {
            let cfg = GraphHeadConfig {
                in_dim: f,
                hidden_dim: f,
                num_heads: 2,
                num_layers: 1,
                edge_init: EdgeInit::Concat,
                layer_norm,
                dropout: 0.0,
                pair_features: Default::default(),
            };
            let vm = VarMap::new();
            let layer = GraphTransformerLayer::new(
                &cfg,
                VarBuilder::from_varmap(&vm, candle_core::DType::F64, &Device::Cpu),
            )?;
            randomise(&vm, 50)?;
            let h = Var::from_tensor(&randn(&[b, n, f], 1))?;
            let e = Var::from_tensor(&randn(&[b, n, n, f], 2))?;
            let (mh, me) = (randn(&[b, n, f], 3), randn(&[b, n, n, f], 4));
            let mut vars: Vec<(String, Tensor)> = vm
                .data()
                .lock()
                .unwrap()
                .iter()
                .map(|(k, v)| (k.clone(), v.as_tensor().clone()))
                .collect();
            vars.push(("input h".into(), h.as_tensor().clone()));
            vars.push(("input e".into(), e.as_tensor().clone()));
            for threads in [1, 3] {
                let pool = rayon::ThreadPoolBuilder::new()
                    .num_threads(threads)
                    .build()
                    .unwrap();
                for (on_h, on_e) in [(true, true), (true, false), (false, true)] {
                    let run =
                    |fused: bool| -> Result<(Tensor, Tensor, candle_core::backprop::GradStore)> {
                        pool.install(|| {
                            let (ho, eo) = if fused {
                                layer.forward(&h, &e, true)?
                            } else {
                                layer.forward_unfused(&h, &e, true)?
                            };
                            let mut loss =
                                Tensor::zeros((), candle_core::DType::F64, &Device::Cpu)?;
                            if on_h {
                                loss = (loss + (&ho * &mh)?.sum_all()?)?;
                            }
                            if on_e {
                                loss = (loss + (&eo * &me)?.sum_all()?)?;
                            }
                            let grads = loss.backward()?;
                            Ok((ho, eo, grads))
                        })
                    };
                    let (hf, ef, gf) = run(true)?;
                    let (hu, eu, gu) = run(false)?;
                    let what = format!(
                        "layer_norm {layer_norm}, {threads} threads, loss on h {on_h} e {on_e}"
                    );
                    assert!(max_abs_diff(&hf, &hu) < 1e-10, "h differs ({what})");
                    assert!(max_abs_diff(&ef, &eu) < 1e-10, "e differs ({what})");
                    for (name, v) in &vars {
                        // A parameter the loss does not reach has no gradient in the unfused
                        // layer and a zero one in the fused op (its parameters travel together).
                        let zero = v.zeros_like()?;
                        let a = gf.get(v).unwrap_or(&zero);
                        let c = gu.get(v).unwrap_or(&zero);
                        let d = max_abs_diff(a, c);
                        assert!(d < 1e-9, "gradient of {name} differs by {d} ({what})");
                        assert!(
                            gu.get(v).is_none() || gf.get(v).is_some(),
                            "fused op lost the gradient of {name} ({what})"
                        );
                    }
                }
            }
        }
        Ok(())
    })
}
