//! Parity of the candle graph head with an independent plain-`ndarray` implementation.
//!
//! The reference below is written from the equations of `models/graph_transformer_dense.py`
//! and `models/detr_gheads.py` (paolotron/D3G) with explicit loops: per-head sums, softmax
//! over i, clamp to [-5, 5], residual + LayerNorm, FFN with ReLU, and the 3-layer edge MLP.
//! It shares no code with the candle implementation (only the parameter names).

use std::collections::HashMap;

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use d3g_model::graph_head::parity::{self, ParityArgs};
use d3g_model::graph_head::{EdgeInit, GraphHead, GraphHeadConfig, GraphTransformerLayer};
use ndarray::{Array1, Array2, Array3, Array4, ArrayD, Axis, Ix1, Ix2};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

type Weights = HashMap<String, ArrayD<f64>>;

// ------------------------------------------------------------------ reference (ndarray)

fn w2(w: &Weights, name: &str) -> Array2<f64> {
    w[name].clone().into_dimensionality::<Ix2>().unwrap()
}

fn w1(w: &Weights, name: &str) -> Array1<f64> {
    w[name].clone().into_dimensionality::<Ix1>().unwrap()
}

/// `y = x Wᵀ + b` on one feature vector.
fn lin(x: &[f64], w: &Weights, name: &str, bias: bool) -> Vec<f64> {
    let wt = w2(w, &format!("{name}.weight"));
    let b = bias.then(|| w1(w, &format!("{name}.bias")));
    (0..wt.nrows())
        .map(|o| {
            let mut acc = b.as_ref().map_or(0.0, |b| b[o]);
            for (c, xc) in x.iter().enumerate() {
                acc += wt[[o, c]] * xc;
            }
            acc
        })
        .collect()
}

fn layer_norm(x: &[f64], w: &Weights, name: &str, enabled: bool) -> Vec<f64> {
    if !enabled {
        return x.to_vec();
    }
    let (g, b) = (
        w1(w, &format!("{name}.weight")),
        w1(w, &format!("{name}.bias")),
    );
    let n = x.len() as f64;
    let mean = x.iter().sum::<f64>() / n;
    let var = x.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / n;
    x.iter()
        .enumerate()
        .map(|(c, v)| (v - mean) / (var + 1e-5).sqrt() * g[c] + b[c])
        .collect()
}

fn relu(v: Vec<f64>) -> Vec<f64> {
    v.into_iter().map(|x| x.max(0.0)).collect()
}

fn add(a: &[f64], b: &[f64]) -> Vec<f64> {
    a.iter().zip(b).map(|(x, y)| x + y).collect()
}

/// One `GraphTransformerLayerDense` (residual, norms as configured) on `(B, N, F)` nodes and
/// `(B, N, N, F)` edges.
fn ref_layer(
    w: &Weights,
    p: &str,
    h: &Array3<f64>,
    e: &Array4<f64>,
    heads: usize,
    ln: bool,
) -> (Array3<f64>, Array4<f64>) {
    let (nb, n, f) = h.dim();
    let z = f / heads;
    let mut h_out = Array3::<f64>::zeros((nb, n, f));
    let mut e_out = Array4::<f64>::zeros((nb, n, n, f));
    for b in 0..nb {
        let row = |t: &Array3<f64>, i: usize| t.index_axis(Axis(0), b).row(i).to_vec();
        let q: Vec<Vec<f64>> = (0..n)
            .map(|i| lin(&row(h, i), w, &format!("{p}.attention.Q"), false))
            .collect();
        let k: Vec<Vec<f64>> = (0..n)
            .map(|i| lin(&row(h, i), w, &format!("{p}.attention.K"), false))
            .collect();
        let v: Vec<Vec<f64>> = (0..n)
            .map(|i| lin(&row(h, i), w, &format!("{p}.attention.V"), false))
            .collect();
        // score[i][j][c] = Q_i,c K_j,c / sqrt(z) * proj_e(e_ij)_c
        let mut score = vec![vec![vec![0.0; f]; n]; n];
        for i in 0..n {
            for j in 0..n {
                let eij: Vec<f64> = (0..f).map(|c| e[[b, i, j, c]]).collect();
                let pe = lin(&eij, w, &format!("{p}.attention.proj_e"), false);
                for c in 0..f {
                    score[i][j][c] = q[i][c] * k[j][c] / (z as f64).sqrt() * pe[c];
                }
            }
        }
        // Attention per head, normalised over i for each j.
        let mut attn_h = vec![vec![0.0; f]; n];
        for s in 0..heads {
            let raw: Vec<Vec<f64>> = (0..n)
                .map(|i| {
                    (0..n)
                        .map(|j| {
                            score[i][j][s * z..(s + 1) * z]
                                .iter()
                                .sum::<f64>()
                                .clamp(-5.0, 5.0)
                        })
                        .collect()
                })
                .collect();
            for j in 0..n {
                let mx = (0..n).map(|i| raw[i][j]).fold(f64::NEG_INFINITY, f64::max);
                let denom: f64 = (0..n).map(|i| (raw[i][j] - mx).exp()).sum();
                for i in 0..n {
                    let a = (raw[i][j] - mx).exp() / denom;
                    for c in s * z..(s + 1) * z {
                        attn_h[i][c] += a * v[j][c];
                    }
                }
            }
        }
        for i in 0..n {
            let h1 = layer_norm(
                &add(&row(h, i), &lin(&attn_h[i], w, &format!("{p}.O_h"), true)),
                w,
                &format!("{p}.norm1_h"),
                ln,
            );
            let f1 = relu(lin(&h1, w, &format!("{p}.FFN_h_layer1"), true));
            let h2 = layer_norm(
                &add(&h1, &lin(&f1, w, &format!("{p}.FFN_h_layer2"), true)),
                w,
                &format!("{p}.norm2_h"),
                ln,
            );
            for c in 0..f {
                h_out[[b, i, c]] = h2[c];
            }
            for j in 0..n {
                let eij: Vec<f64> = (0..f).map(|c| e[[b, i, j, c]]).collect();
                let e1 = layer_norm(
                    &add(&eij, &lin(&score[i][j], w, &format!("{p}.O_e"), true)),
                    w,
                    &format!("{p}.norm1_e"),
                    ln,
                );
                let g1 = relu(lin(&e1, w, &format!("{p}.FFN_e_layer1"), true));
                let e2 = layer_norm(
                    &add(&e1, &lin(&g1, w, &format!("{p}.FFN_e_layer2"), true)),
                    w,
                    &format!("{p}.norm2_e"),
                    ln,
                );
                for c in 0..f {
                    e_out[[b, i, j, c]] = e2[c];
                }
            }
        }
    }
    (h_out, e_out)
}

/// The whole head: `(L, B, N, F0)` → `(L, B, N, N)` logits, `[i][j]` = "i lies on j".
fn ref_head(w: &Weights, cfg: &GraphHeadConfig, hs: &Array4<f64>) -> Array4<f64> {
    let (nl, nb, n, _) = hs.dim();
    let f = cfg.hidden_dim;
    let mut h = Array3::<f64>::zeros((nl * nb, n, f));
    let mut e = Array4::<f64>::zeros((nl * nb, n, n, f));
    for l in 0..nl {
        for b in 0..nb {
            let x = |i: usize| {
                hs.index_axis(Axis(0), l)
                    .index_axis(Axis(0), b)
                    .row(i)
                    .to_vec()
            };
            let e1: Vec<Vec<f64>> = (0..n).map(|i| lin(&x(i), w, "proj_e1", true)).collect();
            let e2: Vec<Vec<f64>> = (0..n).map(|i| lin(&x(i), w, "proj_e2", true)).collect();
            for i in 0..n {
                let hi = lin(&x(i), w, "proj_node_input", true);
                for c in 0..f {
                    h[[l * nb + b, i, c]] = hi[c];
                }
                for j in 0..n {
                    let eij: Vec<f64> = match cfg.edge_init {
                        EdgeInit::Concat => e1[i].iter().chain(&e2[j]).copied().collect(),
                        EdgeInit::Sum => (0..f).map(|c| e1[j][c] + e2[i][c]).collect(),
                        EdgeInit::Diff => (0..f).map(|c| e1[j][c] - e2[i][c]).collect(),
                        EdgeInit::Mul => (0..f).map(|c| e1[j][c] * e2[i][c]).collect(),
                    };
                    for c in 0..f {
                        e[[l * nb + b, i, j, c]] = eij[c];
                    }
                }
            }
        }
    }
    for layer in 0..cfg.num_layers {
        (h, e) = ref_layer(
            w,
            &format!("graph_transformer_layers.{layer}"),
            &h,
            &e,
            cfg.num_heads,
            cfg.layer_norm,
        );
    }
    let mut out = Array4::<f64>::zeros((nl, nb, n, n));
    for lb in 0..nl * nb {
        for i in 0..n {
            for j in 0..n {
                let eij: Vec<f64> = (0..f).map(|c| e[[lb, i, j, c]]).collect();
                let y = relu(lin(&eij, w, "edge_cls.layers.0", true));
                let y = relu(lin(&y, w, "edge_cls.layers.1", true));
                out[[lb / nb, lb % nb, i, j]] = lin(&y, w, "edge_cls.layers.2", true)[0];
            }
        }
    }
    out
}

// ------------------------------------------------------------------ helpers

/// Parameter names and shapes of a head built with `cfg`, relative to `graph_embed.`.
fn param_shapes(cfg: &GraphHeadConfig) -> Vec<(String, Vec<usize>)> {
    let vm = VarMap::new();
    GraphHead::new(cfg, VarBuilder::from_varmap(&vm, DType::F64, &Device::Cpu)).unwrap();
    let mut v: Vec<_> = vm
        .data()
        .lock()
        .unwrap()
        .iter()
        .map(|(k, t)| (k.clone(), t.dims().to_vec()))
        .collect();
    v.sort();
    v
}

/// Random weights (uniform ±scale/√fan_in; norms around 1) for every parameter of `cfg`.
fn random_weights(cfg: &GraphHeadConfig, seed: u64, scale: f64) -> Weights {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    param_shapes(cfg)
        .into_iter()
        .map(|(name, shape)| {
            let fan_in = if shape.len() == 2 { shape[1] } else { 1 };
            let n: usize = shape.iter().product();
            let data: Vec<f64> = if name.contains("norm") && name.ends_with("weight") {
                (0..n).map(|_| 1.0 + rng.random_range(-0.3..0.3)).collect()
            } else {
                (0..n)
                    .map(|_| rng.random_range(-1.0..1.0) * scale / (fan_in as f64).sqrt())
                    .collect()
            };
            (name, ArrayD::from_shape_vec(shape, data).unwrap())
        })
        .collect()
}

fn to_tensors(w: &Weights, dtype: DType, prefix: &str) -> HashMap<String, Tensor> {
    w.iter()
        .map(|(k, a)| {
            let t = Tensor::from_vec(
                a.iter().copied().collect::<Vec<f64>>(),
                a.shape(),
                &Device::Cpu,
            )
            .unwrap();
            (format!("{prefix}{k}"), t.to_dtype(dtype).unwrap())
        })
        .collect()
}

fn random_array(shape: &[usize], seed: u64) -> ArrayD<f64> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let n: usize = shape.iter().product();
    ArrayD::from_shape_vec(shape, (0..n).map(|_| rng.random_range(-1.5..1.5)).collect()).unwrap()
}

fn tensor_of(a: &ArrayD<f64>, dtype: DType) -> Tensor {
    Tensor::from_vec(
        a.iter().copied().collect::<Vec<_>>(),
        a.shape(),
        &Device::Cpu,
    )
    .unwrap()
    .to_dtype(dtype)
    .unwrap()
}

fn max_abs_diff(t: &Tensor, a: &ArrayD<f64>) -> f64 {
    assert_eq!(t.dims(), a.shape());
    let v = t
        .to_dtype(DType::F64)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f64>()
        .unwrap();
    v.iter()
        .zip(a.iter())
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
}

fn cfg(edge_init: EdgeInit, layers: usize) -> GraphHeadConfig {
    GraphHeadConfig {
        in_dim: 6,
        hidden_dim: 8,
        num_heads: 2,
        num_layers: layers,
        edge_init,
        layer_norm: true,
        dropout: 0.0,
        pair_features: Default::default(),
    }
}

// ------------------------------------------------------------------ tests

#[test]
fn layer_matches_ndarray_reference_f64_and_f32() {
    let c = cfg(EdgeInit::Concat, 1);
    // Large weights so that some summed scores leave [-5, 5] and the clamp matters.
    let w = random_weights(&c, 7, 3.0);
    let h = random_array(&[2, 4, 8], 1).into_dimensionality().unwrap();
    let e = random_array(&[2, 4, 4, 8], 2)
        .into_dimensionality()
        .unwrap();
    let (h_ref, e_ref) = ref_layer(&w, "graph_transformer_layers.0", &h, &e, 2, true);
    let (h_ref, e_ref) = (h_ref.into_dyn(), e_ref.into_dyn());
    for (dtype, tol) in [(DType::F64, 1e-10), (DType::F32, 1e-5)] {
        let vb = VarBuilder::from_tensors(to_tensors(&w, dtype, ""), dtype, &Device::Cpu);
        let layer =
            GraphTransformerLayer::new(&c, vb.pp("graph_transformer_layers").pp(0)).unwrap();
        let (ho, eo) = layer
            .forward(
                &tensor_of(&h.clone().into_dyn(), dtype),
                &tensor_of(&e.clone().into_dyn(), dtype),
                false,
            )
            .unwrap();
        let (dh, de) = (max_abs_diff(&ho, &h_ref), max_abs_diff(&eo, &e_ref));
        assert!(
            dh < tol && de < tol,
            "{dtype:?}: h diff {dh:e}, e diff {de:e}"
        );
    }
}

#[test]
fn clamp_is_active_in_the_parity_case() {
    // Guards the test above: with these weights some raw scores exceed the clamp, so a
    // missing or misplaced clamp would be caught.
    let c = cfg(EdgeInit::Concat, 1);
    let w = random_weights(&c, 7, 3.0);
    let h = random_array(&[2, 4, 8], 1);
    let e = random_array(&[2, 4, 4, 8], 2);
    let (hv, ev) = (
        h.iter().copied().collect::<Vec<_>>(),
        e.iter().copied().collect::<Vec<_>>(),
    );
    let p = "graph_transformer_layers.0.attention";
    let mut max_raw: f64 = 0.0;
    for b in 0..2 {
        for i in 0..4 {
            let q = lin(
                &hv[(b * 4 + i) * 8..(b * 4 + i + 1) * 8],
                &w,
                &format!("{p}.Q"),
                false,
            );
            for j in 0..4 {
                let k = lin(
                    &hv[(b * 4 + j) * 8..(b * 4 + j + 1) * 8],
                    &w,
                    &format!("{p}.K"),
                    false,
                );
                let at = ((b * 4 + i) * 4 + j) * 8;
                let pe = lin(&ev[at..at + 8], &w, &format!("{p}.proj_e"), false);
                let raw: f64 = (0..4).map(|c| q[c] * k[c] * pe[c] / 2f64.sqrt()).sum();
                max_raw = max_raw.max(raw.abs());
            }
        }
    }
    assert!(max_raw > 5.0, "max |score| {max_raw}");
}

#[test]
fn head_matches_ndarray_reference_for_every_edge_init() {
    let hs = random_array(&[2, 2, 3, 6], 3);
    for (mode, seed) in [
        (EdgeInit::Concat, 11),
        (EdgeInit::Sum, 12),
        (EdgeInit::Diff, 13),
        (EdgeInit::Mul, 14),
    ] {
        let c = cfg(mode, 2);
        let w = random_weights(&c, seed, 2.0);
        let expected = ref_head(&w, &c, &hs.clone().into_dimensionality().unwrap()).into_dyn();
        for (dtype, tol) in [(DType::F64, 1e-10), (DType::F32, 1e-4)] {
            let vb = VarBuilder::from_tensors(to_tensors(&w, dtype, ""), dtype, &Device::Cpu);
            let head = GraphHead::new(&c, vb).unwrap();
            let out = head.forward(&tensor_of(&hs, dtype), false).unwrap();
            let d = max_abs_diff(&out, &expected);
            assert!(d < tol, "{mode:?} {dtype:?}: diff {d:e}");
        }
    }
}

#[test]
fn head_without_layer_norm_matches_reference() {
    let c = GraphHeadConfig {
        layer_norm: false,
        ..cfg(EdgeInit::Concat, 1)
    };
    let w = random_weights(&c, 21, 1.0);
    let hs = random_array(&[1, 2, 3, 6], 4);
    let expected = ref_head(&w, &c, &hs.clone().into_dimensionality().unwrap()).into_dyn();
    let head = GraphHead::new(
        &c,
        VarBuilder::from_tensors(to_tensors(&w, DType::F64, ""), DType::F64, &Device::Cpu),
    )
    .unwrap();
    let d = max_abs_diff(
        &head.forward(&tensor_of(&hs, DType::F64), false).unwrap(),
        &expected,
    );
    assert!(d < 1e-10, "diff {d:e}");
}

#[test]
fn parity_run_round_trips_through_safetensors() {
    let dir = tempfile::tempdir().unwrap();
    for (dtype, tol) in [(DType::F64, 1e-10), (DType::F32, 1e-4)] {
        let c = cfg(EdgeInit::Concat, 2);
        let w = random_weights(&c, 31, 2.0);
        let hs = random_array(&[2, 1, 4, 6], 5);
        let (wp, ip, op) = (
            dir.path().join("w.safetensors"),
            dir.path().join("i.safetensors"),
            dir.path().join("o.safetensors"),
        );
        let mut tensors = to_tensors(&w, dtype, "graph_embed.");
        // Keys outside the head (a whole D3G state dict) are ignored.
        tensors.insert(
            "class_embed.weight".into(),
            Tensor::zeros((3, 2), dtype, &Device::Cpu).unwrap(),
        );
        candle_core::safetensors::save(&tensors, &wp).unwrap();
        candle_core::safetensors::save(
            &HashMap::from([("hs".to_string(), tensor_of(&hs, dtype))]),
            &ip,
        )
        .unwrap();
        let report = parity::run(&ParityArgs {
            heads: 2,
            weights: wp,
            inputs: ip,
            out: op.clone(),
            edge_init: None,
        })
        .unwrap();
        assert_eq!(report.config, c);
        assert_eq!(report.output_shape, vec![2, 1, 4, 4]);
        let out = candle_core::safetensors::load(&op, &Device::Cpu).unwrap();
        let logits = &out["edge_logits"];
        assert_eq!(logits.dtype(), dtype);
        let expected = ref_head(&w, &c, &hs.clone().into_dimensionality().unwrap()).into_dyn();
        let d = max_abs_diff(logits, &expected);
        assert!(d < tol, "{dtype:?}: diff {d:e}");
    }
}

#[test]
fn parity_run_needs_the_edge_mode_when_it_cannot_be_inferred() {
    let dir = tempfile::tempdir().unwrap();
    let c = cfg(EdgeInit::Mul, 1);
    let w = random_weights(&c, 41, 1.0);
    let hs = random_array(&[1, 1, 3, 6], 6);
    let (wp, ip, op) = (
        dir.path().join("w.safetensors"),
        dir.path().join("i.safetensors"),
        dir.path().join("o.safetensors"),
    );
    candle_core::safetensors::save(&to_tensors(&w, DType::F64, "graph_embed."), &wp).unwrap();
    candle_core::safetensors::save(
        &HashMap::from([("hs".to_string(), tensor_of(&hs, DType::F64))]),
        &ip,
    )
    .unwrap();
    let args = ParityArgs {
        heads: 2,
        weights: wp,
        inputs: ip,
        out: op.clone(),
        edge_init: None,
    };
    let err = parity::run(&args).unwrap_err().to_string();
    assert!(
        err.contains("proj_e1") && err.contains("w.safetensors"),
        "{err}"
    );
    parity::run(&ParityArgs {
        edge_init: Some(EdgeInit::Mul),
        ..args
    })
    .unwrap();
    let logits = &candle_core::safetensors::load(&op, &Device::Cpu).unwrap()["edge_logits"];
    let expected = ref_head(&w, &c, &hs.into_dimensionality().unwrap()).into_dyn();
    assert!(max_abs_diff(logits, &expected) < 1e-10);
}

#[test]
fn parity_run_reports_bad_files_by_name() {
    let dir = tempfile::tempdir().unwrap();
    let c = cfg(EdgeInit::Concat, 1);
    let w = random_weights(&c, 51, 1.0);
    let wp = dir.path().join("w.safetensors");
    let ip = dir.path().join("i.safetensors");
    let op = dir.path().join("o.safetensors");
    let args = |wp: &std::path::Path, ip: &std::path::Path| ParityArgs {
        heads: 2,
        weights: wp.to_path_buf(),
        inputs: ip.to_path_buf(),
        out: op.clone(),
        edge_init: None,
    };
    let hs = HashMap::from([(
        "hs".to_string(),
        Tensor::zeros((1, 1, 3, 6), DType::F32, &Device::Cpu).unwrap(),
    )]);
    candle_core::safetensors::save(&hs, &ip).unwrap();

    // A missing parameter is named.
    let mut t = to_tensors(&w, DType::F32, "graph_embed.");
    t.remove("graph_embed.graph_transformer_layers.0.O_e.bias");
    candle_core::safetensors::save(&t, &wp).unwrap();
    let err = parity::run(&args(&wp, &ip)).unwrap_err().to_string();
    assert!(
        err.contains("missing: graph_embed.graph_transformer_layers.0.O_e.bias"),
        "{err}"
    );

    // A mis-shaped and an unexpected parameter are named.
    let mut t = to_tensors(&w, DType::F32, "graph_embed.");
    t.insert(
        "graph_embed.edge_cls.layers.1.weight".into(),
        Tensor::zeros((4, 3), DType::F32, &Device::Cpu).unwrap(),
    );
    t.insert(
        "graph_embed.extra.weight".into(),
        Tensor::zeros(2, DType::F32, &Device::Cpu).unwrap(),
    );
    candle_core::safetensors::save(&t, &wp).unwrap();
    let err = parity::run(&args(&wp, &ip)).unwrap_err().to_string();
    assert!(
        err.contains("shape mismatch: graph_embed.edge_cls.layers.1.weight"),
        "{err}"
    );
    assert!(
        err.contains("unexpected: graph_embed.extra.weight"),
        "{err}"
    );

    // Wrong rank of a parameter used for inference is named.
    let mut t = to_tensors(&w, DType::F32, "graph_embed.");
    t.insert(
        "graph_embed.proj_node_input.weight".into(),
        Tensor::zeros(8, DType::F32, &Device::Cpu).unwrap(),
    );
    candle_core::safetensors::save(&t, &wp).unwrap();
    let err = parity::run(&args(&wp, &ip)).unwrap_err().to_string();
    assert!(
        err.contains("graph_embed.proj_node_input.weight") && err.contains("rank 2"),
        "{err}"
    );

    // A NaN in a weight is named.
    let mut t = to_tensors(&w, DType::F32, "graph_embed.");
    t.insert(
        "graph_embed.proj_e2.bias".into(),
        Tensor::new(&[f32::NAN, 0.0, 0.0, 0.0], &Device::Cpu).unwrap(),
    );
    candle_core::safetensors::save(&t, &wp).unwrap();
    let err = parity::run(&args(&wp, &ip)).unwrap_err().to_string();
    assert!(
        err.contains("graph_embed.proj_e2.bias") && err.contains("NaN"),
        "{err}"
    );

    // Inputs: NaN, wrong rank of hs, missing hs, truncated file, absent file.
    candle_core::safetensors::save(&to_tensors(&w, DType::F32, "graph_embed."), &wp).unwrap();
    let nan = HashMap::from([(
        "hs".to_string(),
        Tensor::full(f32::NAN, (1, 1, 3, 6), &Device::Cpu).unwrap(),
    )]);
    candle_core::safetensors::save(&nan, &ip).unwrap();
    let err = parity::run(&args(&wp, &ip)).unwrap_err().to_string();
    assert!(err.contains("hs") && err.contains("NaN"), "{err}");
    candle_core::safetensors::save(&to_tensors(&w, DType::F32, "graph_embed."), &wp).unwrap();
    let bad = HashMap::from([(
        "hs".to_string(),
        Tensor::zeros((1, 3, 6), DType::F32, &Device::Cpu).unwrap(),
    )]);
    candle_core::safetensors::save(&bad, &ip).unwrap();
    let err = parity::run(&args(&wp, &ip)).unwrap_err().to_string();
    assert!(
        err.contains("hs") && err.contains("rank 4") && err.contains("i.safetensors"),
        "{err}"
    );
    let other = HashMap::from([(
        "x".to_string(),
        Tensor::zeros((1, 1, 3, 6), DType::F32, &Device::Cpu).unwrap(),
    )]);
    candle_core::safetensors::save(&other, &ip).unwrap();
    let err = parity::run(&args(&wp, &ip)).unwrap_err().to_string();
    assert!(err.contains("no tensor named hs"), "{err}");
    let bytes = std::fs::read(&wp).unwrap();
    let truncated = dir.path().join("truncated.safetensors");
    std::fs::write(&truncated, &bytes[..bytes.len() / 2]).unwrap();
    let err = parity::run(&args(&truncated, &ip)).unwrap_err().to_string();
    assert!(
        err.contains("truncated.safetensors") && err.contains("safetensors"),
        "{err}"
    );
    let err = parity::run(&args(&dir.path().join("absent.safetensors"), &ip))
        .unwrap_err()
        .to_string();
    assert!(err.contains("absent.safetensors"), "{err}");
    assert!(!op.exists(), "no output is written on error");
}
