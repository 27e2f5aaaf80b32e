//! Batch norm (trainable and frozen) against plain-loop references and finite differences.

use candle_core::{DType, Device, Result, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use d3g_model::batch_norm::{
    channel_affine, without_running_stats, BatchNorm2d, FrozenBatchNorm2d, EPS,
};
use d3g_model::isa;
use d3g_testkit::max_abs_diff;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn random_vec(n: usize, seed: u64, lo: f64, hi: f64) -> Vec<f64> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..n).map(|_| rng.random_range(lo..hi)).collect()
}

fn tensor(v: Vec<f64>, shape: &[usize]) -> Result<Tensor> {
    Tensor::from_vec(v, shape, &Device::Cpu)
}

/// Overwrites one variable of `map` in place.
fn set(map: &VarMap, name: &str, values: &[f64]) -> Result<()> {
    map.data().lock().unwrap()[name].set(&tensor(values.to_vec(), &[values.len()])?)
}

/// `bn` in train or eval mode, with or without its fused ReLU.
fn normalise(bn: &BatchNorm2d, x: &Tensor, train: bool, relu: bool) -> Result<Tensor> {
    match relu {
        true => bn.forward_relu(x, train),
        false => bn.forward(x, train),
    }
}

/// A fresh trainable batch norm with the given affine parameters in a `VarMap`.
fn trainable(weight: &[f64], bias: &[f64]) -> Result<(VarMap, BatchNorm2d)> {
    let map = VarMap::new();
    let vb = VarBuilder::from_varmap(&map, DType::F64, &Device::Cpu);
    let bn = BatchNorm2d::new(weight.len(), vb.pp("bn"))?;
    set(&map, "bn.weight", weight)?;
    set(&map, "bn.bias", bias)?;
    Ok((map, bn))
}

/// Reference train-mode batch norm with loops: returns (y, mean, biased var).
fn reference(
    x: &[f64],
    (b, c, hw): (usize, usize, usize),
    w: &[f64],
    bias: &[f64],
    relu: bool,
) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
    let mut y = vec![0.0; x.len()];
    let (mut means, mut vars) = (vec![0.0; c], vec![0.0; c]);
    for ch in 0..c {
        let idx: Vec<usize> = (0..b)
            .flat_map(|bi| (0..hw).map(move |p| (bi * c + ch) * hw + p))
            .collect();
        let mean = idx.iter().map(|&i| x[i]).sum::<f64>() / idx.len() as f64;
        let var = idx.iter().map(|&i| (x[i] - mean).powi(2)).sum::<f64>() / idx.len() as f64;
        for &i in &idx {
            let v = (x[i] - mean) / (var + EPS).sqrt() * w[ch] + bias[ch];
            y[i] = if relu { v.max(0.0) } else { v };
        }
        means[ch] = mean;
        vars[ch] = var;
    }
    (y, means, vars)
}

const SHAPE: [usize; 4] = [3, 4, 3, 5];

#[test]
fn train_forward_matches_loops_and_updates_running_stats() -> Result<()> {
    isa::for_each_available(|isa| {
        eprintln!("kernels: {isa}");
        let n = SHAPE.iter().product();
        let xs = random_vec(n, 1, -2.0, 3.0);
        let (w, b) = (vec![1.5, -0.5, 1.0, 2.0], vec![0.1, 0.0, -0.3, 0.7]);
        for relu in [false, true] {
            let (map, bn) = trainable(&w, &b)?;
            let x = tensor(xs.clone(), &SHAPE)?;
            let y = normalise(&bn, &x, true, relu)?
                .flatten_all()?
                .to_vec1::<f64>()?;
            let (want, mean, var) = reference(&xs, (3, 4, 15), &w, &b, relu);
            assert!(max_abs_diff(&y, &want) < 1e-12, "relu {relu}");
            // PyTorch: running = 0.9·running + 0.1·batch (unbiased variance for running_var).
            let m = 45.0;
            let rm: Vec<f64> = mean.iter().map(|v| 0.1 * v).collect();
            let rv: Vec<f64> = var.iter().map(|v| 0.9 + 0.1 * v * m / (m - 1.0)).collect();
            assert!(max_abs_diff(&bn.running_mean().to_vec1::<f64>()?, &rm) < 1e-12);
            assert!(max_abs_diff(&bn.running_var().to_vec1::<f64>()?, &rv) < 1e-12);
            // The VarMap holds the same variables, so checkpoints see the update.
            let data = map.data().lock().unwrap();
            assert!(
                max_abs_diff(&data["bn.running_mean"].as_tensor().to_vec1::<f64>()?, &rm) < 1e-12
            );
            drop(data);
            // Eval mode uses the running statistics.
            let e = bn.forward(&x, false)?.flatten_all()?.to_vec1::<f64>()?;
            let want_e: Vec<f64> = (0..n)
                .map(|i| {
                    (xs[i] - rm[(i / 15) % 4]) / (rv[(i / 15) % 4] + EPS).sqrt() * w[(i / 15) % 4]
                        + b[(i / 15) % 4]
                })
                .collect();
            assert!(max_abs_diff(&e, &want_e) < 1e-12);
        }
        Ok(())
    })
}

/// Central differences of `L = Σ f(..) ⊙ r` at every entry of `at`, compared with `analytic`.
fn check_fd(
    at: &[f64],
    analytic: &[f64],
    loss: impl Fn(&[f64]) -> Result<f64>,
    what: &str,
) -> Result<()> {
    let eps = 1e-6;
    for j in 0..at.len() {
        let mut p = at.to_vec();
        p[j] += eps;
        let lp = loss(&p)?;
        p[j] -= 2.0 * eps;
        let lm = loss(&p)?;
        let fd = (lp - lm) / (2.0 * eps);
        assert!(
            (fd - analytic[j]).abs() < 1e-6 * (1.0 + fd.abs()),
            "{what}[{j}]: fd {fd} vs {}",
            analytic[j]
        );
    }
    Ok(())
}

#[test]
fn train_gradients_match_finite_differences() -> Result<()> {
    isa::for_each_available(|isa| {
        eprintln!("kernels: {isa}");
        let n = SHAPE.iter().product();
        let xs = random_vec(n, 2, -2.0, 2.0);
        let rs = random_vec(n, 3, -1.0, 1.0);
        let (w, b) = (vec![1.5, -0.5, 1.0, 2.0], vec![0.1, 0.2, -0.3, 0.7]);
        for relu in [false, true] {
            let r = tensor(rs.clone(), &SHAPE)?;
            let loss_of = |x: &[f64], w: &[f64], b: &[f64]| -> Result<f64> {
                let (_, bn) = trainable(w, b)?;
                (normalise(&bn, &tensor(x.to_vec(), &SHAPE)?, true, relu)? * &r)?
                    .sum_all()?
                    .to_scalar::<f64>()
            };
            let (map, bn) = trainable(&w, &b)?;
            let x = Var::from_vec(xs.clone(), &SHAPE[..], &Device::Cpu)?;
            let grads = (normalise(&bn, x.as_tensor(), true, relu)? * &r)?
                .sum_all()?
                .backward()?;
            let data = map.data().lock().unwrap();
            let g = |t: &Tensor| -> Result<Vec<f64>> {
                grads
                    .get(t)
                    .expect("gradient")
                    .flatten_all()?
                    .to_vec1::<f64>()
            };
            let (gx, gw, gb) = (
                g(x.as_tensor())?,
                g(data["bn.weight"].as_tensor())?,
                g(data["bn.bias"].as_tensor())?,
            );
            assert!(grads.get(data["bn.running_mean"].as_tensor()).is_none());
            assert!(grads.get(data["bn.running_var"].as_tensor()).is_none());
            drop(data);
            check_fd(&xs, &gx, |p| loss_of(p, &w, &b), "dx")?;
            check_fd(&w, &gw, |p| loss_of(&xs, p, &b), "dweight")?;
            check_fd(&b, &gb, |p| loss_of(&xs, &w, p), "dbias")?;
        }
        Ok(())
    })
}

#[test]
fn eval_mode_gradients_reach_weight_bias_and_input() -> Result<()> {
    isa::for_each_available(|isa| {
        eprintln!("kernels: {isa}");
        let n = SHAPE.iter().product();
        let xs = random_vec(n, 4, -2.0, 2.0);
        let r = tensor(random_vec(n, 5, -1.0, 1.0), &SHAPE)?;
        let (w, b) = (vec![1.5, -0.5, 1.0, 2.0], vec![0.1, 0.2, -0.3, 0.7]);
        let stats = |map: &VarMap| -> Result<()> {
            set(map, "bn.running_mean", &[0.5, -0.2, 0.0, 1.0])?;
            set(map, "bn.running_var", &[2.0, 0.5, 1.0, 3.0])
        };
        let loss_of = |x: &[f64], w: &[f64], b: &[f64]| -> Result<f64> {
            let (map, bn) = trainable(w, b)?;
            stats(&map)?;
            (bn.forward_relu(&tensor(x.to_vec(), &SHAPE)?, false)? * &r)?
                .sum_all()?
                .to_scalar::<f64>()
        };
        let (map, bn) = trainable(&w, &b)?;
        stats(&map)?;
        let x = Var::from_vec(xs.clone(), &SHAPE[..], &Device::Cpu)?;
        let grads = (bn.forward_relu(x.as_tensor(), false)? * &r)?
            .sum_all()?
            .backward()?;
        let data = map.data().lock().unwrap();
        let g = |t: &Tensor| -> Result<Vec<f64>> {
            grads
                .get(t)
                .expect("gradient")
                .flatten_all()?
                .to_vec1::<f64>()
        };
        let (gx, gw, gb) = (
            g(x.as_tensor())?,
            g(data["bn.weight"].as_tensor())?,
            g(data["bn.bias"].as_tensor())?,
        );
        assert!(grads.get(data["bn.running_var"].as_tensor()).is_none());
        drop(data);
        check_fd(&xs, &gx, |p| loss_of(p, &w, &b), "dx")?;
        check_fd(&w, &gw, |p| loss_of(&xs, p, &b), "dweight")?;
        check_fd(&b, &gb, |p| loss_of(&xs, &w, p), "dbias")?;
        Ok(())
    })
}

#[test]
fn frozen_batch_norm_is_detr_formula_with_input_gradient_only() -> Result<()> {
    let map = VarMap::new();
    let vb = VarBuilder::from_varmap(&map, DType::F64, &Device::Cpu);
    let bn = FrozenBatchNorm2d::new(2, vb.pp("bn1"))?;
    let mut names: Vec<String> = map.data().lock().unwrap().keys().cloned().collect();
    names.sort();
    assert_eq!(
        names,
        [
            "bn1.bias",
            "bn1.running_mean",
            "bn1.running_var",
            "bn1.weight"
        ]
    );
    // A checkpoint loaded into the map after construction, as `weights::load_into` does.
    for (k, v) in [
        ("weight", [2.0, 0.5]),
        ("bias", [1.0, -1.0]),
        ("running_mean", [0.5, 0.0]),
        ("running_var", [4.0, 0.25]),
    ] {
        set(&map, &format!("bn1.{k}"), &v)?;
    }
    let xs = vec![1.0, -2.0, 3.0, 0.5];
    let x = Var::from_vec(xs.clone(), (1, 2, 1, 2), &Device::Cpu)?;
    let y = bn.forward(x.as_tensor())?;
    // scale = w / √(rv + eps), shift = b − rm·scale, as DETR's FrozenBatchNorm2d.
    let s = [2.0 / (4.0 + EPS).sqrt(), 0.5 / (0.25 + EPS).sqrt()];
    let want = [
        xs[0] * s[0] + 1.0 - 0.5 * s[0],
        xs[1] * s[0] + 1.0 - 0.5 * s[0],
        xs[2] * s[1] - 1.0,
        xs[3] * s[1] - 1.0,
    ];
    assert!(max_abs_diff(&y.flatten_all()?.to_vec1::<f64>()?, &want) < 1e-12);
    let grads = y.sum_all()?.backward()?;
    let gx = grads
        .get(x.as_tensor())
        .expect("input gradient")
        .flatten_all()?
        .to_vec1::<f64>()?;
    assert!(max_abs_diff(&gx, &[s[0], s[0], s[1], s[1]]) < 1e-12);
    for (_, v) in map.data().lock().unwrap().iter() {
        assert!(
            grads.get(v.as_tensor()).is_none(),
            "frozen buffers get no gradient"
        );
    }
    Ok(())
}

#[test]
fn channel_affine_f32_matches_f64_and_checks_shapes() -> Result<()> {
    isa::for_each_available(|isa| {
        eprintln!("kernels: {isa}");
        let xs = random_vec(2 * 3 * 4, 6, -1.0, 1.0);
        let x = tensor(xs, &[2, 3, 2, 2])?;
        let a = tensor(vec![1.0, -2.0, 0.5], &[3])?;
        let s = tensor(vec![0.0, 0.1, -0.1], &[3])?;
        let y64 = channel_affine(&x, &a, &s, true)?
            .flatten_all()?
            .to_vec1::<f64>()?;
        let f = |t: &Tensor| t.to_dtype(DType::F32);
        let y32 = channel_affine(&f(&x)?, &f(&a)?, &f(&s)?, true)?
            .to_dtype(DType::F64)?
            .flatten_all()?
            .to_vec1::<f64>()?;
        assert!(max_abs_diff(&y64, &y32) < 1e-6);
        assert!(y64.iter().all(|&v| v >= 0.0));
        assert!(channel_affine(&x, &tensor(vec![1.0, 2.0], &[2])?, &s, false).is_err());
        Ok(())
    })
}

#[test]
fn train_mode_rejects_a_single_value_per_channel() -> Result<()> {
    let (_, bn) = trainable(&[1.0, 1.0], &[0.0, 0.0])?;
    assert!(bn
        .forward(&tensor(vec![1.0, 2.0], &[1, 2, 1, 1])?, true)
        .is_err());
    Ok(())
}

#[test]
fn running_stats_can_be_left_alone_per_thread() -> Result<()> {
    let (_map, bn) = trainable(&[1.0, 2.0], &[0.0, 0.5])?;
    let x = tensor(random_vec(2 * 2 * 3 * 3, 9, -2.0, 3.0), &[2, 2, 3, 3])?;
    let stats = |bn: &BatchNorm2d| -> Result<Vec<f64>> {
        let mut v = bn.running_mean().to_vec1::<f64>()?;
        v.extend(bn.running_var().to_vec1::<f64>()?);
        Ok(v)
    };
    let before = stats(&bn)?;
    let y_frozen = without_running_stats(|| bn.forward(&x, true))?;
    assert_eq!(
        stats(&bn)?,
        before,
        "no update inside without_running_stats"
    );
    let y = bn.forward(&x, true)?;
    assert_ne!(stats(&bn)?, before, "updates again afterwards");
    let same = (y - y_frozen)?.abs()?.max_all()?.to_scalar::<f64>()?;
    assert_eq!(same, 0.0, "the output still uses the batch statistics");
    Ok(())
}

/// One run of [`add_relu_is_batch_norm_then_sum_then_relu`].
struct Outcome {
    y: Vec<f64>,
    /// Running mean and variance after the step.
    stats: [Vec<f64>; 2],
    /// dx, dshortcut, dweight, dbias.
    grads: Vec<Vec<f64>>,
}

/// The fused end of a residual block, `ReLU(bn(x) + shortcut)`, equals batch norm followed by
/// the sum and the ReLU as tensor ops (values, running statistics and every gradient,
/// shortcut included), in train and eval mode; the fused gradients also match finite
/// differences.
#[test]
fn add_relu_is_batch_norm_then_sum_then_relu() -> Result<()> {
    isa::for_each_available(|isa| {
        eprintln!("kernels: {isa}");
        let n = SHAPE.iter().product();
        let xs = random_vec(n, 12, -2.0, 2.0);
        let ss = random_vec(n, 13, -1.5, 1.5);
        let r = tensor(random_vec(n, 14, -1.0, 1.0), &SHAPE)?;
        let (w, b) = (vec![1.5, -0.5, 1.0, 2.0], vec![0.1, 0.2, -0.3, 0.7]);
        for train in [true, false] {
            let run = |fused: bool| -> Result<Outcome> {
                let (map, bn) = trainable(&w, &b)?;
                let x = Var::from_vec(xs.clone(), &SHAPE[..], &Device::Cpu)?;
                let s = Var::from_vec(ss.clone(), &SHAPE[..], &Device::Cpu)?;
                let y = if fused {
                    bn.forward_add_relu(x.as_tensor(), s.as_tensor(), train)?
                } else {
                    (bn.forward(x.as_tensor(), train)? + s.as_tensor())?.relu()?
                };
                let grads = (&y * &r)?.sum_all()?.backward()?;
                let data = map.data().lock().unwrap();
                let params = [
                    x.as_tensor(),
                    s.as_tensor(),
                    data["bn.weight"].as_tensor(),
                    data["bn.bias"].as_tensor(),
                ];
                let g = params
                    .iter()
                    .map(|t| grads.get(t).expect("gradient").flatten_all()?.to_vec1())
                    .collect::<Result<Vec<Vec<f64>>>>()?;
                let flat = |t: &Tensor| t.flatten_all()?.to_vec1::<f64>();
                Ok(Outcome {
                    y: flat(&y)?,
                    stats: [flat(bn.running_mean())?, flat(bn.running_var())?],
                    grads: g,
                })
            };
            let (fused, plain) = (run(true)?, run(false)?);
            assert!(
                max_abs_diff(&fused.y, &plain.y) < 1e-12,
                "train {train}: output"
            );
            assert!(fused.y.contains(&0.0), "the ReLU clips something");
            assert_eq!(fused.stats, plain.stats, "running stats");
            for (i, (a, p)) in fused.grads.iter().zip(&plain.grads).enumerate() {
                assert!(max_abs_diff(a, p) < 1e-10, "train {train}: gradient {i}");
            }
            if train {
                let loss_of = |x: &[f64], s: &[f64]| -> Result<f64> {
                    let (_, bn) = trainable(&w, &b)?;
                    let y = bn.forward_add_relu(
                        &tensor(x.to_vec(), &SHAPE)?,
                        &tensor(s.to_vec(), &SHAPE)?,
                        true,
                    )?;
                    (y * &r)?.sum_all()?.to_scalar::<f64>()
                };
                check_fd(&xs, &fused.grads[0], |p| loss_of(p, &ss), "dx")?;
                check_fd(&ss, &fused.grads[1], |p| loss_of(&xs, p), "dshortcut")?;
            }
        }
        Ok(())
    })
}

#[test]
fn a_shortcut_of_another_shape_is_an_error() -> Result<()> {
    let (_, bn) = trainable(&[1.0; 4], &[0.0; 4])?;
    let x = tensor(random_vec(SHAPE.iter().product(), 15, -1.0, 1.0), &SHAPE)?;
    let wrong = Tensor::zeros((3, 4, 3, 4), DType::F64, &Device::Cpu)?;
    for train in [true, false] {
        let err = bn
            .forward_add_relu(&x, &wrong, train)
            .unwrap_err()
            .to_string();
        assert!(err.contains("shape") || err.contains("match"), "{err}");
    }
    Ok(())
}
