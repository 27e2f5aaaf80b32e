//! Every instruction-set path of the CPU kernels against the baseline path, on the same
//! inputs, in f32 (the training dtype, where the wide vector loops run): the fused graph
//! layer, convolution, batch norm with the fused residual end, and the max pool, forward
//! and every gradient.
//!
//! A correct path may round differently from another (a different but valid summation
//! order, FMA), so floating-point results are compared to a tolerance relative to their
//! scale; the pool's maximum and its index are exact for every correct implementation and
//! are compared exactly. Paths the CPU lacks are skipped with a notice.

use candle_core::{DType, Device, Result, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use d3g_model::batch_norm::BatchNorm2d;
use d3g_model::conv::{conv2d, Conv2dConfig};
use d3g_model::graph_head::{EdgeInit, GraphHeadConfig, GraphTransformerLayer};
use d3g_model::isa::{self, Isa};
use d3g_model::pool::{max_pool2d, MaxPool2dConfig};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn random(shape: &[usize], seed: u64) -> Tensor {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let n = shape.iter().product();
    let v: Vec<f32> = (0..n).map(|_| rng.random_range(-1.0f32..1.0)).collect();
    Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
}

fn values(t: &Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1::<f32>().unwrap()
}

/// Runs `outputs` under every available path and checks each against the baseline's:
/// `|a − b| ≤ 1e-5 · max(1, max |baseline|)` per named output, or exact equality where
/// `exact` says so.
fn check_paths(
    what: &str,
    exact: bool,
    mut outputs: impl FnMut() -> Result<Vec<(String, Vec<f32>)>>,
) -> Result<()> {
    let mut baseline: Option<Vec<(String, Vec<f32>)>> = None;
    isa::for_each_available(|path| {
        let got = outputs()?;
        let Some(want) = &baseline else {
            assert_eq!(path, Isa::Baseline, "the baseline runs first");
            baseline = Some(got);
            return Ok(());
        };
        assert_eq!(got.len(), want.len());
        for ((name, g), (_, w)) in got.iter().zip(want) {
            assert_eq!(g.len(), w.len(), "{what} {name}: length");
            if exact {
                let same = g.iter().zip(w).all(|(a, b)| a.to_bits() == b.to_bits());
                assert!(same, "{what} {name}: {path} differs from the baseline");
                continue;
            }
            let scale = w.iter().fold(1.0f32, |m, v| m.max(v.abs()));
            let diff = g
                .iter()
                .zip(w)
                .fold(0.0f32, |m, (a, b)| m.max((a - b).abs()));
            eprintln!("{what} {name}: {path} vs baseline, max |diff| {diff:e} (scale {scale})");
            assert!(
                diff <= 1e-5 * scale,
                "{what} {name}: {path} differs from the baseline by {diff} (scale {scale})"
            );
        }
        Ok(())
    })
}

/// Gradients of `loss` for `vars`, in order.
fn grads(loss: &Tensor, vars: &[&Var]) -> Result<Vec<Vec<f32>>> {
    let g = loss.backward()?;
    Ok(vars
        .iter()
        .map(|v| values(g.get(v).expect("every input takes part")))
        .collect())
}

#[test]
fn graph_layer_forward_and_gradients_agree_on_every_path() -> Result<()> {
    // F = 40 (2 heads of 20): full vector lanes and a tail on every path; 2·17·17 edge rows.
    let (b, n, f) = (2, 17, 40);
    let cfg = GraphHeadConfig {
        in_dim: f,
        hidden_dim: f,
        num_heads: 2,
        num_layers: 1,
        edge_init: EdgeInit::Concat,
        layer_norm: true,
        dropout: 0.0,
        pair_features: Default::default(),
    };
    let vm = VarMap::new();
    let layer =
        GraphTransformerLayer::new(&cfg, VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu))?;
    {
        let data = vm.data().lock().unwrap();
        let mut names: Vec<&String> = data.keys().collect();
        names.sort();
        for (i, name) in names.into_iter().enumerate() {
            let var = &data[name];
            let mut t = (random(var.dims(), 100 + i as u64) * 0.3)?;
            if name.contains("norm") && name.ends_with("weight") {
                t = (t + 1.0)?;
            }
            var.set(&t)?;
        }
    }
    let h = Var::from_tensor(&random(&[b, n, f], 1))?;
    let e = Var::from_tensor(&random(&[b, n, n, f], 2))?;
    let (mh, me) = (random(&[b, n, f], 3), random(&[b, n, n, f], 4));
    let mut params: Vec<(String, Var)> = vm.data().lock().unwrap().clone().into_iter().collect();
    params.sort_by(|a, b| a.0.cmp(&b.0));
    check_paths("graph layer", false, || {
        let (ho, eo) = layer.forward(&h, &e, true)?;
        let loss = ((&ho * &mh)?.sum_all()? + (&eo * &me)?.sum_all()?)?;
        let mut vars: Vec<&Var> = vec![&h, &e];
        vars.extend(params.iter().map(|(_, v)| v));
        let mut out = vec![
            ("h".to_string(), values(&ho)),
            ("e".to_string(), values(&eo)),
        ];
        let names = ["dh", "de"].map(String::from).into_iter();
        let names = names.chain(params.iter().map(|(n, _)| format!("d {n}")));
        out.extend(names.zip(grads(&loss, &vars)?));
        Ok(out)
    })
}

#[test]
fn convolution_forward_and_gradients_agree_on_every_path() -> Result<()> {
    // Odd and even planes, stride 1 and 2, with and without dilation.
    let cases = [(1, 1, 1, 11, 9), (2, 1, 1, 10, 10), (1, 2, 2, 13, 8)];
    for (i, &(stride, padding, dilation, h, w)) in cases.iter().enumerate() {
        let cfg = Conv2dConfig {
            stride,
            padding,
            dilation,
        };
        let x = Var::from_tensor(&random(&[2, 5, h, w], 10 + i as u64))?;
        let k = Var::from_tensor(&random(&[7, 5, 3, 3], 20 + i as u64))?;
        let what = format!("conv s{stride} p{padding} d{dilation} {h}×{w}");
        check_paths(&what, false, || {
            let y = conv2d(&x, &k, cfg)?;
            let mask = random(y.dims(), 30);
            let loss = (&y * &mask)?.sum_all()?;
            let g = grads(&loss, &[&x, &k])?;
            Ok(vec![
                ("y".into(), values(&y)),
                ("dx".into(), g[0].clone()),
                ("dk".into(), g[1].clone()),
            ])
        })?;
    }
    Ok(())
}

#[test]
fn batch_norm_with_residual_end_agrees_on_every_path() -> Result<()> {
    let vm = VarMap::new();
    let bn = BatchNorm2d::new(
        6,
        VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu).pp("bn"),
    )?;
    // Planes of 7 × 9 = 63 values: full vector chunks and a tail.
    let x = Var::from_tensor(&random(&[3, 6, 7, 9], 40))?;
    let shortcut = Var::from_tensor(&random(&[3, 6, 7, 9], 41))?;
    let weight = vm.data().lock().unwrap()["bn.weight"].clone();
    let bias = vm.data().lock().unwrap()["bn.bias"].clone();
    weight.set(&(random(&[6], 42) + 1.0)?)?;
    bias.set(&random(&[6], 43))?;
    let mask = random(&[3, 6, 7, 9], 44);
    check_paths("batch norm", false, || {
        let y = bn.forward_add_relu(&x, &shortcut, true)?;
        let z = bn.forward(&x, true)?;
        let loss = ((&y * &mask)?.sum_all()? + (&z * &mask)?.sqr()?.sum_all()?)?;
        let names = ["dx", "dshortcut", "dweight", "dbias"].map(String::from);
        let g = grads(&loss, &[&x, &shortcut, &weight, &bias])?;
        let mut out = vec![("y".to_string(), values(&y)), ("z".to_string(), values(&z))];
        out.extend(names.into_iter().zip(g));
        Ok(out)
    })
}

#[test]
fn max_pool_is_exact_on_every_path() -> Result<()> {
    // Rows of more than 16 outputs (full AVX-512 and AVX2 vectors and a tail), ties on a
    // coarse grid and NaNs.
    let (h, w) = (37, 45);
    let mut rng = ChaCha8Rng::seed_from_u64(50);
    let v: Vec<f32> = (0..2 * 3 * h * w)
        .map(|i| {
            if i % 97 == 13 {
                f32::NAN
            } else {
                (rng.random_range(-8i32..8) as f32) * 0.5
            }
        })
        .collect();
    let x = Var::from_tensor(&Tensor::from_vec(v, (2, 3, h, w), &Device::Cpu)?)?;
    for cfg in [
        MaxPool2dConfig::resnet_stem(),
        MaxPool2dConfig {
            kernel: 2,
            stride: 2,
            padding: 0,
        },
        MaxPool2dConfig {
            kernel: 3,
            stride: 1,
            padding: 1,
        },
    ] {
        check_paths(&format!("max pool {cfg:?}"), true, || {
            let y = max_pool2d(&x, cfg)?;
            let mask = random(y.dims(), 51);
            let g = grads(&(&y * &mask)?.sum_all()?, &[&x])?;
            Ok(vec![("y".into(), values(&y)), ("dx".into(), g[0].clone())])
        })?;
    }
    Ok(())
}

#[test]
fn unsupported_paths_are_refused_and_none_restores_the_default() {
    // Inside `for_each_available`, whose lock keeps the other tests' switches out.
    let mut once = true;
    isa::for_each_available(|_| {
        if std::mem::take(&mut once) {
            for path in Isa::ALL {
                let got = isa::set_override(Some(path));
                assert_eq!(got.is_ok(), path.is_supported(), "{path}: {got:?}");
                if got.is_ok() {
                    assert_eq!(isa::active(), path);
                }
            }
            isa::set_override(None).unwrap();
            let default = isa::from_env().unwrap().unwrap_or(Isa::detected());
            assert_eq!(isa::active(), default);
        }
        Ok::<(), std::convert::Infallible>(())
    })
    .unwrap();
}
