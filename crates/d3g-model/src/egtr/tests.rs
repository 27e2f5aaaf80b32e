//! The EGTR head's batched shortcut against its definition, its edge logits, its keys.

use super::*;
use candle_core::{Device, Var};
use candle_nn::VarMap;

/// A head of width `d` for `layers` layers with every parameter drawn at random (f64), and
/// random inputs: `qk` per layer and the last decoder output.
fn random_case(
    b: usize,
    q: usize,
    d: usize,
    layers: usize,
) -> (EgtrHead, Vec<(Tensor, Tensor)>, Tensor) {
    let dev = Device::Cpu;
    let varmap = VarMap::new();
    let vb = VarBuilder::from_varmap(&varmap, DType::F64, &dev);
    let head = EgtrHead::new(&EgtrConfig::default(), d, layers, vb).unwrap();
    // Biases start at 0 and weights small: redraw everything so each term matters.
    for (_, var) in varmap.data().lock().unwrap().iter() {
        let t = Tensor::randn(0.0f64, 0.5, var.shape(), &dev).unwrap();
        var.set(&t).unwrap();
    }
    let rnd = || Tensor::randn(0.0f64, 1.0, (b, q, d), &dev).unwrap();
    let qk = (0..layers).map(|_| (rnd(), rnd())).collect();
    (head, qk, rnd())
}

/// The official formula, materialising `R` `(B, Q, Q, T, 2d)`.
fn naive(head: &EgtrHead, qk: &[(Tensor, Tensor)], last: &Tensor) -> (Tensor, Tensor) {
    let (b, q, d) = last.dims3().unwrap();
    let mut subjects = Vec::new();
    let mut objects = Vec::new();
    for ((query, key), (pq, pk)) in qk.iter().zip(head.proj_q.iter().zip(&head.proj_k)) {
        subjects.push(pq.forward(query).unwrap());
        objects.push(pk.forward(key).unwrap());
    }
    subjects.push(head.final_sub_proj.forward(last).unwrap());
    objects.push(head.final_obj_proj.forward(last).unwrap());
    let t = subjects.len();
    let terms: Vec<Tensor> = subjects
        .iter()
        .zip(&objects)
        .map(|(s, o)| {
            let s = s.unsqueeze(2).unwrap().broadcast_as((b, q, q, d)).unwrap();
            let o = o.unsqueeze(1).unwrap().broadcast_as((b, q, q, d)).unwrap();
            Tensor::cat(&[s, o], 3).unwrap()
        })
        .collect();
    let r = Tensor::stack(&terms, 3).unwrap(); // (B, Q, Q, T, 2d)
    assert_eq!(r.dims(), [b, q, q, t, 2 * d]);
    let gate = candle_nn::ops::sigmoid(&head.rel_predictor_gate.forward(&r).unwrap()).unwrap();
    let z = r.broadcast_mul(&gate).unwrap().sum(3).unwrap();
    let run = |layers: &[Linear; 3]| {
        let x = layers[0].forward(&z).unwrap().relu().unwrap();
        let x = layers[1].forward(&x).unwrap().relu().unwrap();
        layers[2].forward(&x).unwrap().squeeze(3).unwrap()
    };
    (run(&head.rel_predictor), run(&head.connectivity_layer))
}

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

#[test]
fn the_shortcut_equals_the_gated_sum_of_pair_features() {
    for (b, q, d, layers) in [(2, 5, 6, 3), (1, 4, 8, 1), (1, 1, 4, 2)] {
        let (head, qk, last) = random_case(b, q, d, layers);
        let got = head.forward(&qk, &last).unwrap();
        let (rel, conn) = naive(&head, &qk, &last);
        assert_eq!(got.relation.dims(), [b, q, q]);
        let (e_rel, e_conn) = (
            max_diff(&got.relation, &rel),
            max_diff(&got.connectivity, &conn),
        );
        assert!(
            e_rel <= 1e-10 && e_conn <= 1e-10,
            "{b}×{q}, d {d}, {layers} layers: {e_rel:e}, {e_conn:e}"
        );
        // Not a trivial agreement: the relation of (i, j) is not that of (j, i).
        if q > 1 {
            let v = rel.to_vec3::<f64>().unwrap();
            assert!((v[0][0][1] - v[0][1][0]).abs() > 1e-6);
        }
    }
}

#[test]
fn the_shortcut_has_the_gradient_of_the_definition() {
    let (head, qk, last) = random_case(1, 3, 4, 2);
    let last = Var::from_tensor(&last).unwrap();
    let key0 = Var::from_tensor(&qk[0].1).unwrap();
    let mut qk_var = qk.clone();
    qk_var[0].1 = key0.as_tensor().clone();
    let grads = |fast: bool| {
        let (rel, conn) = if fast {
            let out = head.forward(&qk_var, last.as_tensor()).unwrap();
            (out.relation, out.connectivity)
        } else {
            naive(&head, &qk_var, last.as_tensor())
        };
        let loss = ((rel.sqr().unwrap() + conn.sin().unwrap()).unwrap())
            .sum_all()
            .unwrap();
        let g = loss.backward().unwrap();
        (
            g.get(last.as_tensor()).unwrap().clone(),
            g.get(key0.as_tensor()).unwrap().clone(),
        )
    };
    let (fast, slow) = (grads(true), grads(false));
    assert!(max_diff(&fast.0, &slow.0) <= 1e-10);
    assert!(max_diff(&fast.1, &slow.1) <= 1e-10);
}

#[test]
fn edge_logits_are_the_logit_of_the_product_and_stay_finite() {
    let dev = Device::Cpu;
    let rs = [-3.0f64, 0.0, 2.0, 0.5, 40.0, -40.0, 700.0, 30.0];
    let cs = [1.0f64, 0.0, -1.5, 4.0, 40.0, 3.0, 700.0, -30.0];
    let r = Tensor::from_slice(&rs, 8, &dev).unwrap();
    let c = Tensor::from_slice(&cs, 8, &dev).unwrap();
    let got = edge_logits(&r, &c).unwrap().to_vec1::<f64>().unwrap();
    let s = |x: f64| 1.0 / (1.0 + (-x).exp());
    for k in 0..4 {
        let p = s(rs[k]) * s(cs[k]);
        let want = (p / (1.0 - p)).ln();
        assert!((got[k] - want).abs() < 1e-12, "{k}: {} vs {want}", got[k]);
    }
    // Both large: 1 − p ≈ e^{−r} + e^{−c}, logit ≈ 40 − ln 2.
    assert!((got[4] - (40.0 - 2f64.ln())).abs() < 1e-9, "{}", got[4]);
    // One very negative: logit(p) ≈ r + log σ(c).
    assert!((got[5] - (-40.0 + s(3.0).ln())).abs() < 1e-9, "{}", got[5]);
    assert!((got[6] - (700.0 - 2f64.ln())).abs() < 1e-6, "{}", got[6]);
    assert!((got[7] + 30.0).abs() < 1e-6, "{}", got[7]);
    // f32 with saturating logits: finite, and ordered as the probabilities.
    let r32 = Tensor::from_slice(&[100.0f32, 100.0, -100.0], 3, &dev).unwrap();
    let c32 = Tensor::from_slice(&[100.0f32, 5.0, -100.0], 3, &dev).unwrap();
    let v = edge_logits(&r32, &c32).unwrap().to_vec1::<f32>().unwrap();
    assert!(v.iter().all(|x| x.is_finite()), "{v:?}");
    assert!(v[0] > v[1] && v[1] > v[2], "{v:?}");
    // The relation alone is its own logit.
    let logits = RelationLogits {
        relation: r.clone(),
        connectivity: c,
    };
    let alone = logits.edge_logits(EdgeProbability::Relation).unwrap();
    assert_eq!(max_diff(&alone, &r), 0.0);
}

#[test]
fn parameters_have_the_official_names_and_shapes() {
    let varmap = VarMap::new();
    let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
    EgtrHead::new(&EgtrConfig::default(), 16, 3, vb).unwrap();
    let data = varmap.data().lock().unwrap();
    let shape = |k: &str| {
        data.get(k)
            .unwrap_or_else(|| panic!("no {k}"))
            .dims()
            .to_vec()
    };
    assert_eq!(shape("proj_q.0.weight"), [16, 16]);
    assert_eq!(shape("proj_k.2.bias"), [16]);
    assert_eq!(shape("final_sub_proj.weight"), [16, 16]);
    assert_eq!(shape("final_obj_proj.bias"), [16]);
    assert_eq!(shape("rel_predictor_gate.weight"), [1, 32]);
    assert_eq!(shape("rel_predictor.layers.0.weight"), [16, 32]);
    assert_eq!(shape("rel_predictor.layers.2.weight"), [1, 16]);
    assert_eq!(shape("connectivity_layer.layers.1.weight"), [16, 16]);
    // 3 + 3 + 2 projections, the gate, two 3-layer MLPs: 2 tensors each.
    assert_eq!(data.len(), 2 * (8 + 1 + 6));
    for key in data.keys() {
        assert!(
            PARAMETER_PREFIXES.iter().any(|p| key.starts_with(p)),
            "{key} has no listed prefix"
        );
    }
    let bias = data["rel_predictor.layers.0.bias"].as_tensor();
    assert_eq!(
        bias.abs()
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap(),
        0.0
    );
}

#[test]
fn mismatched_inputs_are_errors() {
    let (head, qk, last) = random_case(1, 3, 4, 2);
    let err = head.forward(&qk[..1], &last).unwrap_err().to_string();
    assert!(
        err.contains("1 layers") && err.contains("built for 2"),
        "{err}"
    );
    let mut wrong = qk.clone();
    wrong[1].0 = Tensor::zeros((1, 2, 4), DType::F64, &Device::Cpu).unwrap();
    let err = head.forward(&wrong, &last).unwrap_err().to_string();
    assert!(err.contains("[1, 3, 4]"), "{err}");
}

#[test]
fn the_config_reads_with_and_without_its_field() {
    let cfg: EgtrConfig = serde_json::from_str("{}").unwrap();
    assert_eq!(
        cfg.edge_probability,
        EdgeProbability::RelationTimesConnectivity
    );
    let cfg: EgtrConfig = serde_json::from_str(r#"{"edge_probability":"relation"}"#).unwrap();
    assert_eq!(cfg.edge_probability, EdgeProbability::Relation);
    assert!(serde_json::from_str::<EgtrConfig>(r#"{"edge":"relation"}"#).is_err());
}
