//! The plain-`ndarray` reference of the graph head, written from the equations of
//! `models/graph_transformer_dense.py` and `models/detr_gheads.py` (paolotron/D3G) with
//! explicit loops, and the helpers that turn its weights into tensors.

use std::collections::HashMap;

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use d3g_model::graph_head::{EdgeInit, GraphHead, GraphHeadConfig};
use ndarray::{Array1, Array2, Array3, Array4, ArrayD, Axis, Ix1, Ix2};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Parameters by state-dict name.
pub type Weights = HashMap<String, ArrayD<f64>>;

pub fn w2(w: &Weights, name: &str) -> Array2<f64> {
    w[name].clone().into_dimensionality::<Ix2>().unwrap()
}

pub fn w1(w: &Weights, name: &str) -> Array1<f64> {
    w[name].clone().into_dimensionality::<Ix1>().unwrap()
}

/// `y = x Wᵀ + b` on one feature vector.
pub fn lin(x: &[f64], w: &Weights, name: &str, bias: bool) -> Vec<f64> {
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

pub fn layer_norm(x: &[f64], w: &Weights, name: &str, enabled: bool) -> Vec<f64> {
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

pub fn relu(v: Vec<f64>) -> Vec<f64> {
    v.into_iter().map(|x| x.max(0.0)).collect()
}

pub fn add(a: &[f64], b: &[f64]) -> Vec<f64> {
    a.iter().zip(b).map(|(x, y)| x + y).collect()
}

/// One `GraphTransformerLayerDense` (residual, norms as configured) on `(B, N, F)` nodes and
/// `(B, N, N, F)` edges.
pub fn ref_layer(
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
pub fn ref_head(w: &Weights, cfg: &GraphHeadConfig, hs: &Array4<f64>) -> Array4<f64> {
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
pub fn param_shapes(cfg: &GraphHeadConfig) -> Vec<(String, Vec<usize>)> {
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
pub fn random_weights(cfg: &GraphHeadConfig, seed: u64, scale: f64) -> Weights {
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

pub fn to_tensors(w: &Weights, dtype: DType, prefix: &str) -> HashMap<String, Tensor> {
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

pub fn random_array(shape: &[usize], seed: u64) -> ArrayD<f64> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let n: usize = shape.iter().product();
    ArrayD::from_shape_vec(shape, (0..n).map(|_| rng.random_range(-1.5..1.5)).collect()).unwrap()
}

pub fn tensor_of(a: &ArrayD<f64>, dtype: DType) -> Tensor {
    Tensor::from_vec(
        a.iter().copied().collect::<Vec<_>>(),
        a.shape(),
        &Device::Cpu,
    )
    .unwrap()
    .to_dtype(dtype)
    .unwrap()
}

/// The largest difference of a tensor and the reference array of its shape.
pub fn max_abs_diff(t: &Tensor, a: &ArrayD<f64>) -> f64 {
    assert_eq!(t.dims(), a.shape());
    let v = t
        .to_dtype(DType::F64)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f64>()
        .unwrap();
    let reference: Vec<f64> = a.iter().copied().collect();
    d3g_testkit::max_abs_diff(&v, &reference)
}

pub fn cfg(edge_init: EdgeInit, layers: usize) -> GraphHeadConfig {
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
