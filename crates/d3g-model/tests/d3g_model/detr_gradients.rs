//! Finite-difference gradient checks (f64, tiny shapes) for every detector layer that trains:
//! multi-head attention, encoder and decoder layers (post- and pre-norm, with and without
//! positional encodings), the decoder stack with its final norm, the MLP, the box sine
//! embedding and the two-stage query selection. Each check also asserts that every parameter
//! receives a non-zero gradient, which fails if a fused op silently drops it.

use candle_core::{DType, Device, Module, Result, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use d3g_model::attention::MultiheadAttention;
use d3g_model::mlp::Mlp;
use d3g_model::position_encoding::box_sine_embed;
use d3g_model::query_selection::TwoStageQueries;
use d3g_model::transformer::{
    TransformerConfig, TransformerDecoder, TransformerDecoderLayer, TransformerEncoderLayer,
};

const EPS: f64 = 1e-6;
const PROBES: usize = 5;

fn cfg(pre_norm: bool) -> TransformerConfig {
    TransformerConfig {
        d_model: 8,
        nhead: 2,
        num_encoder_layers: 1,
        num_decoder_layers: 2,
        dim_feedforward: 12,
        dropout: 0.1, // inactive: the checks run with train = false
        pre_norm,
    }
}

pub(crate) fn rand_var(shape: &[usize]) -> Result<Var> {
    Var::from_tensor(&Tensor::randn(0f64, 1.0, shape, &Device::Cpu)?)
}

fn set_elem(v: &Var, i: usize, x: f64) -> Result<()> {
    let mut data = v.as_tensor().flatten_all()?.to_vec1::<f64>()?;
    data[i] = x;
    v.set(&Tensor::from_vec(data, v.shape(), &Device::Cpu)?)
}

/// Checks d(sum(f() ⊙ R))/dθ against central differences for sampled elements of every
/// variable in `vars` (model parameters and inputs), named for the failure message.
pub(crate) fn check(vars: &[(String, Var)], f: &dyn Fn() -> Result<Tensor>) -> Result<()> {
    let out = f()?;
    let r = Tensor::randn(0f64, 1.0, out.shape(), &Device::Cpu)?;
    let loss = |o: &Tensor| -> Result<f64> { (o * &r)?.sum_all()?.to_scalar::<f64>() };
    let grads = (&out * &r)?.sum_all()?.backward()?;
    let mut seed = 12345u64;
    for (name, var) in vars {
        let g = grads
            .get(var.as_tensor())
            .unwrap_or_else(|| panic!("no gradient reaches {name}"));
        let gv = g.flatten_all()?.to_vec1::<f64>()?;
        let norm: f64 = gv.iter().map(|x| x * x).sum::<f64>().sqrt();
        assert!(norm > 1e-10, "gradient of {name} is zero");
        let n = gv.len();
        for _ in 0..PROBES.min(n) {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            let i = (seed >> 33) as usize % n;
            let orig = var.as_tensor().flatten_all()?.to_vec1::<f64>()?[i];
            set_elem(var, i, orig + EPS)?;
            let lp = loss(&f()?)?;
            set_elem(var, i, orig - EPS)?;
            let lm = loss(&f()?)?;
            set_elem(var, i, orig)?;
            let num = (lp - lm) / (2.0 * EPS);
            let tol = 1e-6 + 1e-5 * num.abs().max(gv[i].abs());
            assert!(
                (num - gv[i]).abs() < tol,
                "{name}[{i}]: autograd {} vs finite difference {num}",
                gv[i]
            );
        }
    }
    Ok(())
}

pub(crate) fn params(vm: &VarMap) -> Vec<(String, Var)> {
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

pub(crate) fn with_inputs(vm: &VarMap, inputs: &[(&str, &Var)]) -> Vec<(String, Var)> {
    let mut v = params(vm);
    v.extend(inputs.iter().map(|(n, x)| (n.to_string(), (*x).clone())));
    v
}

#[test]
fn multihead_attention_gradients_match_finite_differences() -> Result<()> {
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F64, &Device::Cpu);
    let mha = MultiheadAttention::new(8, 2, 0.0, vb.pp("attn"))?;
    let q = rand_var(&[2, 3, 8])?;
    let k = rand_var(&[2, 4, 8])?;
    let v = rand_var(&[2, 4, 8])?;
    let vars = with_inputs(&vm, &[("query", &q), ("key", &k), ("value", &v)]);
    assert_eq!(
        vars.len(),
        4 + 3,
        "in_proj_weight/bias, out_proj.weight/bias + inputs"
    );
    check(&vars, &|| {
        mha.forward(q.as_tensor(), k.as_tensor(), v.as_tensor(), false)
    })
}

#[test]
fn encoder_layer_gradients_match_finite_differences() -> Result<()> {
    for pre_norm in [false, true] {
        for use_pos in [true, false] {
            let vm = VarMap::new();
            let vb = VarBuilder::from_varmap(&vm, DType::F64, &Device::Cpu);
            let layer = TransformerEncoderLayer::new(&cfg(pre_norm), vb.pp("enc"))?;
            let src = rand_var(&[2, 5, 8])?;
            let pos = Tensor::randn(0f64, 1.0, (1, 5, 8), &Device::Cpu)?;
            let vars = with_inputs(&vm, &[("src", &src)]);
            check(&vars, &|| {
                layer.forward(src.as_tensor(), use_pos.then_some(&pos), false)
            })?;
        }
    }
    Ok(())
}

#[test]
fn decoder_layer_gradients_match_finite_differences() -> Result<()> {
    for pre_norm in [false, true] {
        for use_pos in [true, false] {
            let vm = VarMap::new();
            let vb = VarBuilder::from_varmap(&vm, DType::F64, &Device::Cpu);
            let layer = TransformerDecoderLayer::new(&cfg(pre_norm), vb.pp("dec"))?;
            let tgt = rand_var(&[2, 3, 8])?;
            let memory = rand_var(&[2, 5, 8])?;
            let pos = Tensor::randn(0f64, 1.0, (1, 5, 8), &Device::Cpu)?;
            let qpos = Tensor::randn(0f64, 1.0, (2, 3, 8), &Device::Cpu)?;
            let vars = with_inputs(&vm, &[("tgt", &tgt), ("memory", &memory)]);
            check(&vars, &|| {
                layer.forward(
                    tgt.as_tensor(),
                    memory.as_tensor(),
                    use_pos.then_some(&pos),
                    use_pos.then_some(&qpos),
                    false,
                )
            })?;
        }
    }
    Ok(())
}

#[test]
fn decoder_stack_returns_normed_layers_and_has_gradients() -> Result<()> {
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F64, &Device::Cpu);
    let dec = TransformerDecoder::new(&cfg(false), vb.pp("decoder"))?;
    // random content (with tgt = 0 the first self-attention is degenerate at zero biases)
    let tgt = Tensor::randn(0f64, 1.0, (2, 3, 8), &Device::Cpu)?;
    let memory = rand_var(&[2, 5, 8])?;
    let qpos = Tensor::randn(0f64, 1.0, (1, 3, 8), &Device::Cpu)?;
    let hs = dec.forward(&tgt, memory.as_tensor(), None, Some(&qpos), false)?;
    assert_eq!(hs.dims(), &[2, 2, 3, 8]);
    // every returned layer went through the final LayerNorm (weight 1, bias 0 at init):
    // zero mean and unit (biased) variance per token
    let mean = hs.mean_keepdim(3)?.abs()?.max_all()?.to_scalar::<f64>()?;
    let var = hs.sqr()?.mean_keepdim(3)?.flatten_all()?.to_vec1::<f64>()?;
    assert!(mean < 1e-9, "{mean}");
    assert!(var.iter().all(|v| (v - 1.0).abs() < 1e-3), "{var:?}");
    let vars = with_inputs(&vm, &[("memory", &memory)]);
    check(&vars, &|| {
        dec.forward(&tgt, memory.as_tensor(), None, Some(&qpos), false)
    })
}

#[test]
fn mlp_gradients_match_finite_differences() -> Result<()> {
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F64, &Device::Cpu);
    let mlp = Mlp::new(6, 5, 4, 3, vb.pp("bbox_embed"))?;
    let x = rand_var(&[2, 3, 6])?;
    let vars = with_inputs(&vm, &[("x", &x)]);
    assert_eq!(vars.len(), 6 + 1);
    check(&vars, &|| mlp.forward(x.as_tensor()))
}

#[test]
fn box_sine_embedding_gradient_matches_finite_differences() -> Result<()> {
    let boxes = Var::from_tensor(&Tensor::rand(0f64, 1.0, (2, 3, 4), &Device::Cpu)?)?;
    check(&[("boxes".to_string(), boxes.clone())], &|| {
        box_sine_embed(boxes.as_tensor(), 6, 10000.0)
    })
}

#[test]
fn two_stage_query_selection_gradients_match_finite_differences() -> Result<()> {
    // Reference boxes are detached on purpose, which finite differences cannot see; so the
    // check is split where no detach lies between parameter and output: (a) the proposal
    // head on its own outputs, (b) one refined decoder layer on its outputs, w.r.t. the
    // parameters that do not feed the (detached) reference.
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F64, &Device::Cpu);
    let c = TransformerConfig {
        num_decoder_layers: 1,
        ..cfg(false)
    };
    let dec = TransformerDecoder::new(&c, vb.pp("transformer").pp("decoder"))?;
    let bbox = Mlp::new(8, 8, 4, 3, vb.pp("bbox_embed"))?;
    let two = TwoStageQueries::new(8, 3, 5, vb.pp("transformer"))?;
    let memory = rand_var(&[2, 6, 8])?;
    let pos = Tensor::randn(0f64, 1.0, (1, 6, 8), &Device::Cpu)?;
    let all = params(&vm);
    let keys: Vec<&str> = all.iter().map(|(k, _)| k.as_str()).collect();
    for k in [
        "transformer.enc_output.weight",
        "transformer.enc_output_norm.weight",
        "transformer.enc_class_embed.weight",
        "transformer.enc_bbox_embed.layers.2.bias",
        "transformer.tgt_embed.weight",
        "transformer.decoder.ref_point_head.layers.1.weight",
    ] {
        assert!(keys.contains(&k), "{k} missing from {keys:?}");
    }
    let run = || two.forward(memory.as_tensor(), &pos, (2, 3), &dec, &bbox, None, false);
    let proposal: Vec<(String, Var)> = all
        .iter()
        .filter(|(k, _)| k.starts_with("transformer.enc_"))
        .cloned()
        .chain([("memory".to_string(), memory.clone())])
        .collect();
    assert_eq!(proposal.len(), 2 + 2 + 2 + 6 + 1);
    check(&proposal, &|| {
        let (l, b) = run()?.enc_outputs;
        Tensor::cat(&[l.flatten_all()?, b.flatten_all()?], 0)
    })?;
    let decoding: Vec<(String, Var)> = all
        .iter()
        .filter(|(k, _)| !k.starts_with("transformer.enc_"))
        .cloned()
        .collect();
    check(&decoding, &|| {
        let out = run()?;
        assert_eq!(out.hs.dims(), &[1, 2, 3, 8]);
        assert_eq!(out.boxes.dims(), &[1, 2, 3, 4]);
        Tensor::cat(&[out.hs.flatten_all()?, out.boxes.flatten_all()?], 0)
    })
}

#[test]
fn two_stage_references_are_detached_between_layers() -> Result<()> {
    // Layer 1's boxes depend on bbox_embed through its own delta only: the gradient through
    // the detached reference (layer 0's box) is cut, so autograd differs from the full
    // finite difference, by design (Deformable DETR's iterative refinement).
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F64, &Device::Cpu);
    let dec = TransformerDecoder::new(&cfg(false), vb.pp("transformer").pp("decoder"))?;
    let bbox = Mlp::new(8, 8, 4, 3, vb.pp("bbox_embed"))?;
    let two = TwoStageQueries::new(8, 3, 5, vb.pp("transformer"))?;
    let memory = Tensor::randn(0f64, 1.0, (1, 6, 8), &Device::Cpu)?;
    let pos = Tensor::randn(0f64, 1.0, (1, 6, 8), &Device::Cpu)?;
    let out = two.forward(&memory, &pos, (2, 3), &dec, &bbox, None, false)?;
    let enc_boxes = out.enc_outputs.1;
    let grads = out.boxes.get(1)?.sum_all()?.backward()?;
    // the proposal head reaches layer 1 only through detached references
    let enc_w = vm.data().lock().unwrap()["transformer.enc_bbox_embed.layers.0.weight"].clone();
    assert!(grads.get(enc_w.as_tensor()).is_none());
    assert!(grads.get(&enc_boxes).is_none());
    Ok(())
}
