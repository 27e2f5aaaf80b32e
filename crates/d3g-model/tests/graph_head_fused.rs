//! The fused graph kernels (linear, pairwise score, layer norm) against the same maths in
//! plain candle ops, values and gradients, in f64.

use candle_core::{Device, Result, Tensor, Var};
use d3g_model::graph_head::fused::{
    layer_norm, linear, linear_plain, pairwise_score, pairwise_score_plain,
};

fn max_diff(a: &Tensor, b: &Tensor) -> f64 {
    (a - b)
        .unwrap()
        .abs()
        .unwrap()
        .flatten_all()
        .unwrap()
        .max(0)
        .unwrap()
        .to_scalar::<f64>()
        .unwrap()
}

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
    let x = Var::from_tensor(&randn(&[2, 3, 5], 1))?;
    let w = Var::from_tensor(&randn(&[4, 5], 2))?;
    let b = Var::from_tensor(&randn(&[4], 3))?;
    let r = Var::from_tensor(&randn(&[2, 3, 4], 4))?;
    let m = randn(&[2, 3, 4], 5);
    for (res, relu) in [(None, false), (None, true), (Some(r.as_tensor()), false)] {
        for bias in [None, Some(b.as_tensor())] {
            let fused = linear(&x, &w, bias, res, relu)?;
            let plain = linear_plain(&x, &w, bias, res, relu)?;
            assert!(max_diff(&fused, &plain) < 1e-12);
            let gf = (fused * &m)?.sum_all()?.backward()?;
            let gp = (plain * &m)?.sum_all()?.backward()?;
            for v in [x.as_tensor(), w.as_tensor(), b.as_tensor(), r.as_tensor()] {
                match (gf.get(v), gp.get(v)) {
                    (Some(a), Some(c)) => assert!(max_diff(a, c) < 1e-12),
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
    assert!(max_diff(&fused, &plain) < 1e-12);
    let gf = (fused * &mp)?.sum_all()?.backward()?;
    let gp = (plain * &mp)?.sum_all()?.backward()?;
    for v in [&q, &k, &p] {
        assert!(max_diff(gf.get(v).unwrap(), gp.get(v).unwrap()) < 1e-12);
    }
    let lw = Var::from_tensor(&randn(&[5], 10))?;
    let lb = Var::from_tensor(&randn(&[5], 11))?;
    let ml = randn(&[2, 3, 5], 12);
    let fused = layer_norm(&x, &lw, &lb, 1e-5)?;
    let plain = d3g_model::ops::layer_norm(&x, &lw, &lb, 1e-5)?;
    assert!(max_diff(&fused, &plain) < 1e-12);
    let gf = (fused * &ml)?.sum_all()?.backward()?;
    let gp = (plain * &ml)?.sum_all()?.backward()?;
    for v in [&x, &lw, &lb] {
        assert!(max_diff(gf.get(v).unwrap(), gp.get(v).unwrap()) < 1e-11);
    }
    Ok(())
}

/// Inputs that need no gradient get none (the expensive input gradient is skipped).
#[test]
fn untracked_inputs_get_no_gradient() -> Result<()> {
    let x = randn(&[6, 5], 1);
    let w = Var::from_tensor(&randn(&[4, 5], 2))?;
    let y = linear(&x, &w, None, None, false)?;
    let g = y.sum_all()?.backward()?;
    assert!(g.get(&x).is_none());
    assert!(g.get(&w).is_some());
    Ok(())
}
