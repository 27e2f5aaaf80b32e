//! Multi-scale deformable attention against PyTorch (`fixtures/deformable/`, made by
//! `scripts/torch_reference_msda.py` from `F.grid_sample` and the reference `MSDeformAttn`
//! maths), against finite differences, and the CPU kernel against the composed candle path.

use std::collections::HashMap;
use std::path::PathBuf;

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use d3g_model::deformable::msda::{
    grid_init_bias, ms_deform_attn_core, ms_deform_attn_core_composed, Levels, MsDeformAttn,
    MsDeformAttnConfig,
};
use d3g_model::ModelError;
use d3g_testkit::tensor::max_abs_diff;

type Core = fn(&Tensor, &Levels, &Tensor, &Tensor) -> d3g_model::Result<Tensor>;

/// Both implementations of the core: the dispatching one (the CPU kernel for f32 / f64) and
/// the composed candle ops.
const CORES: [(&str, Core); 2] = [
    ("kernel", ms_deform_attn_core),
    ("composed", ms_deform_attn_core_composed),
];

/// f64 and f32, with the tolerance each is held to against the f64 reference ([`diff`]).
const DTYPES: [(DType, f64); 2] = [(DType::F64, 1e-10), (DType::F32, 1e-5)];

fn fixture(name: &str) -> HashMap<String, Tensor> {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../fixtures/deformable")
        .join(name);
    d3g_model::weights::read_tensors(&path).unwrap_or_else(|e| panic!("{e}"))
}

fn get(f: &HashMap<String, Tensor>, key: &str, dtype: DType) -> Tensor {
    f.get(key)
        .unwrap_or_else(|| panic!("fixture lacks {key}"))
        .to_dtype(dtype)
        .unwrap()
}

fn levels_of(f: &HashMap<String, Tensor>) -> Levels {
    let hw = f["levels"].to_vec2::<i64>().unwrap();
    Levels::new(hw.iter().map(|r| (r[0] as usize, r[1] as usize)).collect()).unwrap()
}

/// `max |a − b| / max(1, max |b|)` after casting `a` to f64 (`b` is the f64 reference): the
/// error relative to the reference's scale (location gradients grow with the level sizes).
fn diff(a: &Tensor, b: &Tensor) -> f64 {
    let scale = b
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar::<f64>()
        .unwrap();
    max_abs_diff(&a.to_dtype(DType::F64).unwrap(), b) / scale.max(1.0)
}

#[test]
fn core_matches_pytorch_grid_sample_with_gradients() {
    let f = fixture("core.safetensors");
    let levels = levels_of(&f);
    assert_eq!(levels.shapes(), [(6, 7), (3, 4), (2, 2), (1, 1)]);
    let reference = |k: &str| get(&f, k, DType::F64);
    for (name, core) in CORES {
        for (dtype, tol) in DTYPES {
            let var = |k: &str| Var::from_tensor(&get(&f, k, dtype)).unwrap();
            let (value, loc, attw) = (var("value"), var("loc"), var("attw"));
            let out = core(&value, &levels, &loc, &attw).unwrap();
            let grads = (&out * get(&f, "grad_out", dtype))
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            let errs = [
                ("out", diff(&out, &reference("out"))),
                (
                    "value",
                    diff(grads.get(&value).unwrap(), &reference("grad_value")),
                ),
                (
                    "loc",
                    diff(grads.get(&loc).unwrap(), &reference("grad_loc")),
                ),
                (
                    "attw",
                    diff(grads.get(&attw).unwrap(), &reference("grad_attw")),
                ),
            ];
            eprintln!("core {name} {dtype:?}: {errs:?}");
            for (what, err) in errs {
                assert!(err < tol, "{name} {dtype:?} {what}: relative error {err:e}");
            }
        }
    }
}

#[test]
fn core_fixture_samples_outside_and_across_borders() {
    // Guards the parity test: the fixture has samples with every corner outside the level,
    // with some corners outside, and with all four inside.
    let f = fixture("core.safetensors");
    let levels = levels_of(&f);
    let loc = f["loc"].flatten_all().unwrap().to_vec1::<f64>().unwrap();
    let (m, l, p) = (2, 4, 3);
    let mut seen = [0usize; 5];
    for (i, xy) in loc.chunks_exact(2).enumerate() {
        let (h, w) = levels.shapes()[(i / p) % l];
        let (x, y) = (xy[0] * w as f64 - 0.5, xy[1] * h as f64 - 0.5);
        let (x0, y0) = (x.floor() as i64, y.floor() as i64);
        let inside = [(0, 0), (1, 0), (0, 1), (1, 1)]
            .iter()
            .filter(|(dx, dy)| {
                (0..w as i64).contains(&(x0 + dx)) && (0..h as i64).contains(&(y0 + dy))
            })
            .count();
        seen[inside] += 1;
    }
    assert_eq!(loc.len(), 2 * 2 * 5 * m * l * p);
    assert!(
        seen[0] > 0 && seen[4] > 0 && seen[1] + seen[2] > 0,
        "{seen:?}"
    );
}

fn module_cfg() -> MsDeformAttnConfig {
    MsDeformAttnConfig {
        d_model: 8,
        n_levels: 4,
        n_heads: 2,
        n_points: 3,
    }
}

const PARAMS: [&str; 8] = [
    "sampling_offsets.weight",
    "sampling_offsets.bias",
    "attention_weights.weight",
    "attention_weights.bias",
    "value_proj.weight",
    "value_proj.bias",
    "output_proj.weight",
    "output_proj.bias",
];

#[test]
fn layer_matches_pytorch_msdeformattn_with_padding() {
    let f = fixture("module.safetensors");
    let levels = levels_of(&f);
    let mask = f["padding_mask"].clone();
    assert!(
        mask.sum_all()
            .unwrap()
            .to_dtype(DType::F64)
            .unwrap()
            .to_scalar::<f64>()
            .unwrap()
            > 0.0
    );
    let reference = |k: &str| get(&f, k, DType::F64);
    for (dtype, tol) in DTYPES {
        let varmap = VarMap::new();
        {
            let mut data = varmap.data().lock().unwrap();
            for k in PARAMS {
                data.insert(k.to_string(), Var::from_tensor(&get(&f, k, dtype)).unwrap());
            }
        }
        let layer = MsDeformAttn::new(
            module_cfg(),
            VarBuilder::from_varmap(&varmap, dtype, &Device::Cpu),
        )
        .unwrap();
        let var = |k: &str| Var::from_tensor(&get(&f, k, dtype)).unwrap();
        let (query, refp, input) = (var("query"), var("reference_points"), var("input"));
        let out = layer
            .forward(&query, &refp, &input, &levels, Some(&mask))
            .unwrap();
        let grads = (&out * get(&f, "grad_out", dtype))
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        let mut errs = vec![
            ("out".to_string(), diff(&out, &reference("out"))),
            (
                "query".into(),
                diff(grads.get(&query).unwrap(), &reference("grad_query")),
            ),
            (
                "reference_points".into(),
                diff(
                    grads.get(&refp).unwrap(),
                    &reference("grad_reference_points"),
                ),
            ),
            (
                "input".into(),
                diff(grads.get(&input).unwrap(), &reference("grad_input")),
            ),
        ];
        let vars = varmap.data().lock().unwrap();
        for k in PARAMS {
            let g = grads
                .get(vars[k].as_tensor())
                .unwrap_or_else(|| panic!("no gradient for {k}"));
            errs.push((k.to_string(), diff(g, &reference(&format!("grad.{k}")))));
        }
        eprintln!("layer {dtype:?}: {errs:?}");
        for (what, err) in errs {
            assert!(err < tol, "{dtype:?} {what}: relative error {err:e}");
        }
    }
}

#[test]
fn padding_rows_do_not_reach_the_output() {
    // Changing the input at padded positions changes neither output nor the gradient of
    // the unpadded rows; changing it at an unpadded position does.
    let f = fixture("module.safetensors");
    let levels = levels_of(&f);
    let varmap = VarMap::new();
    {
        let mut data = varmap.data().lock().unwrap();
        for k in PARAMS {
            data.insert(k.to_string(), Var::from_tensor(&f[k]).unwrap());
        }
    }
    let layer = MsDeformAttn::new(
        module_cfg(),
        VarBuilder::from_varmap(&varmap, DType::F64, &Device::Cpu),
    )
    .unwrap();
    let mask = f["padding_mask"].clone();
    let input = f["input"].clone();
    let run = |inp: &Tensor| {
        layer
            .forward(
                &f["query"],
                &f["reference_points"],
                inp,
                &levels,
                Some(&mask),
            )
            .unwrap()
    };
    let base = run(&input);
    let noise = (Tensor::randn(0f64, 100.0, input.shape(), &Device::Cpu).unwrap())
        .broadcast_mul(&mask.to_dtype(DType::F64).unwrap().unsqueeze(2).unwrap())
        .unwrap();
    assert_eq!(max_abs_diff(&run(&(&input + &noise).unwrap()), &base), 0.0);
    let unpadded = mask
        .to_dtype(DType::F64)
        .unwrap()
        .affine(-1.0, 1.0)
        .unwrap();
    let noise = noise
        .abs()
        .unwrap()
        .broadcast_add(&unpadded.unsqueeze(2).unwrap())
        .unwrap();
    assert!(max_abs_diff(&run(&(&input + &noise).unwrap()), &base) > 1e-3);
}

#[test]
fn grid_init_bias_matches_hand_values() {
    let cfg = MsDeformAttnConfig {
        d_model: 16,
        n_levels: 1,
        n_heads: 8,
        n_points: 2,
    };
    let g = grid_init_bias(cfg);
    // Per head: direction (cos, sin)/max(|cos|, |sin|), then ×1 and ×2 for the two points.
    let dirs: [(f32, f32); 8] = [
        (1.0, 0.0),
        (1.0, 1.0),
        (0.0, 1.0),
        (-1.0, 1.0),
        (-1.0, 0.0),
        (-1.0, -1.0),
        (0.0, -1.0),
        (1.0, -1.0),
    ];
    let expected: Vec<f32> = dirs
        .iter()
        .flat_map(|&(x, y)| [x, y, 2.0 * x, 2.0 * y])
        .collect();
    assert_eq!(g.len(), expected.len());
    for (i, (a, e)) in g.iter().zip(&expected).enumerate() {
        assert!((a - e).abs() < 1e-6, "element {i}: {a} vs {e}");
    }
    // Head 2's x is cos(π/2)/1: not exactly zero.
    assert!(g[8].abs() < 1e-15);
}

#[test]
fn grid_init_bias_matches_reference_reset_parameters() {
    let f = fixture("module.safetensors");
    let reference = f["grid_init_bias"].to_vec1::<f32>().unwrap();
    let ours = grid_init_bias(MsDeformAttnConfig {
        d_model: 256,
        n_levels: 4,
        n_heads: 8,
        n_points: 4,
    });
    assert_eq!(ours.len(), reference.len());
    // The reference computes θ, cos and sin in f32 (values up to n_points = 4): a few ulp.
    let err = ours
        .iter()
        .zip(&reference)
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max);
    assert!(err < 1e-5, "max error {err:e}");
}

/// A small random core problem in f64 whose locations keep at least 1e-3 (in pixels) away
/// from integer corner positions, where the bilinear weights have a kink.
fn random_problem(seed: u64) -> (Levels, Tensor, Tensor, Tensor) {
    use rand::{Rng, SeedableRng};
    let levels = Levels::new(vec![(3, 4), (2, 3), (1, 1)]).unwrap();
    let (b, m, dh, lq, l, p) = (2, 2, 3, 3, 3, 2);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut uniform = |n: usize| {
        (0..n)
            .map(|_| rng.random_range(-1.0..1.0))
            .collect::<Vec<f64>>()
    };
    let value = Tensor::from_vec(
        uniform(b * levels.total() * m * dh),
        (b, levels.total(), m, dh),
        &Device::Cpu,
    )
    .unwrap();
    let attw =
        Tensor::from_vec(uniform(b * lq * m * l * p), (b, lq, m, l, p), &Device::Cpu).unwrap();
    let mut loc = Vec::new();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed + 1);
    for i in 0..b * lq * m * l * p {
        let (h, w) = levels.shapes()[(i / p) % l];
        for side in [w, h] {
            loop {
                let v: f64 = rng.random_range(-0.2..1.2);
                let px = v * side as f64 - 0.5;
                if (px - px.round()).abs() > 1e-3 {
                    loc.push(v);
                    break;
                }
            }
        }
    }
    let loc = Tensor::from_vec(loc, (b, lq, m, l, p, 2), &Device::Cpu).unwrap();
    (levels, value, loc, attw)
}

#[test]
fn core_gradients_match_finite_differences() {
    const H: f64 = 1e-6;
    let (levels, value, loc, attw) = random_problem(7);
    let g = Tensor::randn(0f64, 1.0, (2, 3, 6), &Device::Cpu).unwrap();
    for (name, core) in CORES {
        let loss = |v: &Tensor, lo: &Tensor, a: &Tensor| -> f64 {
            (core(v, &levels, lo, a).unwrap() * &g)
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f64>()
                .unwrap()
        };
        let vars = [&value, &loc, &attw].map(|t| Var::from_tensor(t).unwrap());
        let grads = (core(&vars[0], &levels, &vars[1], &vars[2]).unwrap() * &g)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        for (k, what) in ["value", "loc", "attw"].iter().enumerate() {
            let analytic = grads
                .get(&vars[k])
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1::<f64>()
                .unwrap();
            let base = [&value, &loc, &attw][k]
                .flatten_all()
                .unwrap()
                .to_vec1::<f64>()
                .unwrap();
            let mut worst = 0f64;
            for i in 0..base.len() {
                let nudged = |d: f64| {
                    let mut v = base.clone();
                    v[i] += d;
                    Tensor::from_vec(v, [&value, &loc, &attw][k].shape(), &Device::Cpu).unwrap()
                };
                let mut args = [value.clone(), loc.clone(), attw.clone()];
                args[k] = nudged(H);
                let up = loss(&args[0], &args[1], &args[2]);
                args[k] = nudged(-H);
                let down = loss(&args[0], &args[1], &args[2]);
                worst = worst.max(((up - down) / (2.0 * H) - analytic[i]).abs());
            }
            eprintln!("finite differences {name} {what}: {worst:e}");
            assert!(
                worst < 1e-7,
                "{name} {what}: finite-difference error {worst:e}"
            );
            assert!(
                analytic.iter().any(|g| g.abs() > 1e-3),
                "{name} {what}: zero gradient"
            );
        }
    }
}

#[test]
fn shape_errors_are_errors() {
    let (levels, value, loc, attw) = random_problem(3);
    let input_err = |r: d3g_model::Result<Tensor>| matches!(r, Err(ModelError::Input { .. }));
    for (name, core) in CORES {
        assert!(core(&value, &levels, &loc, &attw).is_ok(), "{name}");
        let other = Levels::new(vec![(3, 4), (2, 3), (1, 2)]).unwrap();
        assert!(
            input_err(core(&value, &other, &loc, &attw)),
            "{name}: S differs"
        );
        let two = Levels::new(vec![(3, 4), (2, 3)]).unwrap();
        let v2 = value.narrow(1, 0, two.total()).unwrap();
        assert!(
            input_err(core(&v2, &two, &loc, &attw)),
            "{name}: level count differs"
        );
        let v3 = value.flatten_from(2).unwrap();
        assert!(
            input_err(core(&v3, &levels, &loc, &attw)),
            "{name}: value rank"
        );
        let l5 = loc.narrow(5, 0, 1).unwrap();
        assert!(
            input_err(core(&value, &levels, &l5, &attw)),
            "{name}: last dim 1"
        );
        let a4 = attw.narrow(4, 0, 1).unwrap();
        assert!(
            input_err(core(&value, &levels, &loc, &a4)),
            "{name}: P differs"
        );
        let a32 = attw.to_dtype(DType::F32).unwrap();
        assert!(
            input_err(core(&value, &levels, &loc, &a32)),
            "{name}: mixed dtypes"
        );
    }

    let cfg = MsDeformAttnConfig {
        d_model: 8,
        n_levels: 3,
        n_heads: 2,
        n_points: 2,
    };
    let bad = MsDeformAttnConfig { n_heads: 3, ..cfg };
    let vb = VarBuilder::zeros(DType::F64, &Device::Cpu);
    assert!(matches!(
        MsDeformAttn::new(bad, vb.clone()),
        Err(ModelError::Config { .. })
    ));
    let layer = MsDeformAttn::new(cfg, vb).unwrap();
    let t = |s: &[usize]| Tensor::zeros(s, DType::F64, &Device::Cpu).unwrap();
    let (q, r, x) = (t(&[2, 3, 8]), t(&[2, 3, 3, 2]), t(&[2, levels.total(), 8]));
    let mask = Tensor::zeros((2, levels.total()), DType::U8, &Device::Cpu).unwrap();
    assert_eq!(
        layer
            .forward(&q, &r, &x, &levels, Some(&mask))
            .unwrap()
            .dims(),
        [2, 3, 8]
    );
    let cases: [(&str, Tensor, Tensor, Tensor, Option<Tensor>); 6] = [
        ("query width", t(&[2, 3, 6]), r.clone(), x.clone(), None),
        (
            "reference levels",
            q.clone(),
            t(&[2, 3, 2, 2]),
            x.clone(),
            None,
        ),
        (
            "reference boxes",
            q.clone(),
            t(&[2, 3, 3, 4]),
            x.clone(),
            None,
        ),
        ("input length", q.clone(), r.clone(), t(&[2, 5, 8]), None),
        (
            "mask shape",
            q.clone(),
            r.clone(),
            x.clone(),
            Some(t(&[2, 5])),
        ),
        (
            "mask dtype",
            q.clone(),
            r.clone(),
            x.clone(),
            Some(t(&[2, levels.total()])),
        ),
    ];
    for (what, q, r, x, m) in cases {
        assert!(
            input_err(layer.forward(&q, &r, &x, &levels, m.as_ref())),
            "{what}"
        );
    }
    let two = Levels::new(vec![(3, 4), (2, 3)]).unwrap();
    assert!(
        input_err(layer.forward(&q, &r, &x, &two, None)),
        "level count"
    );
}

/// A random core problem at detector-like proportions (dims `(B, M, Dh, Lq, P)`), `loc` in
/// [−0.2, 1.2], softmaxed weights; inputs and the upstream gradient in `dtype`.
fn large_problem(
    dtype: DType,
    (b, m, dh, lq, p): (usize, usize, usize, usize, usize),
) -> [Tensor; 4] {
    use rand::{Rng, SeedableRng};
    let levels = Levels::new(vec![(8, 9), (4, 5), (2, 3), (1, 1)]).unwrap();
    let l = levels.len();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
    let mut t = |shape: &[usize], lo: f64, hi: f64| {
        let n = shape.iter().product();
        let v: Vec<f64> = (0..n).map(|_| rng.random_range(lo..hi)).collect();
        Tensor::from_vec(v, shape, &Device::Cpu)
            .unwrap()
            .to_dtype(dtype)
            .unwrap()
    };
    let value = t(&[b, levels.total(), m, dh], -1.0, 1.0);
    let loc = t(&[b, lq, m, l, p, 2], -0.2, 1.2);
    let logits = t(&[b, lq, m, l * p], -2.0, 2.0);
    let attw = d3g_model::ops::softmax(&logits, candle_core::D::Minus1)
        .unwrap()
        .reshape((b, lq, m, l, p))
        .unwrap();
    let grad = t(&[b, lq, m * dh], -1.0, 1.0);
    [value, loc, attw, grad]
}

fn large_levels() -> Levels {
    Levels::new(vec![(8, 9), (4, 5), (2, 3), (1, 1)]).unwrap()
}

/// Output and the three gradients of `sum(core(..) · grad)`, as f64 vectors.
fn run_core(core: Core, levels: &Levels, [value, loc, attw, grad]: &[Tensor; 4]) -> Vec<Vec<f64>> {
    let vars = [value, loc, attw].map(|t| Var::from_tensor(t).unwrap());
    let out = core(&vars[0], levels, &vars[1], &vars[2]).unwrap();
    let grads = (&out * grad)
        .unwrap()
        .sum_all()
        .unwrap()
        .backward()
        .unwrap();
    let flat = |t: &Tensor| {
        t.to_dtype(DType::F64)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f64>()
            .unwrap()
    };
    let mut res = vec![flat(&out)];
    res.extend(
        vars.iter()
            .map(|v| flat(grads.get(v).expect("every input has a gradient"))),
    );
    res
}

#[test]
fn kernel_matches_composed_path_at_detector_proportions() {
    let levels = large_levels();
    for (dtype, tol) in [(DType::F64, 1e-12), (DType::F32, 1e-4)] {
        let problem = large_problem(dtype, (2, 4, 8, 40, 4));
        let kernel = run_core(ms_deform_attn_core, &levels, &problem);
        let composed = run_core(ms_deform_attn_core_composed, &levels, &problem);
        for (what, (k, c)) in ["out", "value", "loc", "attw"]
            .iter()
            .zip(kernel.iter().zip(&composed))
        {
            let scale = c.iter().fold(1f64, |m, v| m.max(v.abs()));
            let err = k.iter().zip(c).fold(0f64, |m, (a, b)| m.max((a - b).abs()));
            assert!(
                err <= tol * scale,
                "{dtype:?} {what}: {err:e} (scale {scale})"
            );
        }
    }
}

#[test]
fn kernel_gives_the_same_bits_for_any_thread_count() {
    let levels = large_levels();
    for dtype in [DType::F32, DType::F64] {
        let problem = large_problem(dtype, (2, 4, 8, 40, 4));
        let in_pool = |threads: usize| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap()
                .install(|| run_core(ms_deform_attn_core, &levels, &problem))
        };
        let one = in_pool(1);
        for threads in [2, 3, 5] {
            let many = in_pool(threads);
            for (what, (a, b)) in ["out", "value", "loc", "attw"]
                .iter()
                .zip(one.iter().zip(&many))
            {
                let same = a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits());
                assert!(
                    same,
                    "{dtype:?} {what}: 1 thread and {threads} threads differ"
                );
            }
        }
    }
}

#[test]
fn kernel_takes_strided_inputs_and_partial_gradients() {
    // Non-contiguous inputs are made contiguous; inputs without a gradient get none.
    let levels = large_levels();
    let [value, loc, attw, grad] = large_problem(DType::F64, (1, 2, 4, 6, 2));
    let value_t = value
        .transpose(2, 3)
        .unwrap()
        .contiguous()
        .unwrap()
        .transpose(2, 3)
        .unwrap();
    assert!(!value_t.is_contiguous());
    let loc_var = Var::from_tensor(&loc).unwrap();
    let out = ms_deform_attn_core(&value_t, &levels, &loc_var, &attw).unwrap();
    let reference = ms_deform_attn_core_composed(&value, &levels, &loc, &attw).unwrap();
    assert!(max_abs_diff(&out, &reference) < 1e-12);
    let grads = (&out * &grad)
        .unwrap()
        .sum_all()
        .unwrap()
        .backward()
        .unwrap();
    assert!(grads.get(&loc_var).is_some());
    assert!(grads.get(&value_t).is_none() && grads.get(&attw).is_none());
}

#[test]
fn non_finite_locations_give_nan_rows() {
    let levels = large_levels();
    let [value, loc, attw, _] = large_problem(DType::F32, (1, 2, 4, 3, 2));
    let mut v = loc.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    v[0] = f32::NAN; // query 0, head 0
    v[loc.elem_count() - 1] = f32::INFINITY; // the last query, last head
    let loc = Tensor::from_vec(v, loc.shape(), &Device::Cpu).unwrap();
    let out = ms_deform_attn_core(&value, &levels, &loc, &attw)
        .unwrap()
        .to_vec3::<f32>()
        .unwrap();
    assert!(
        out[0][0][..4].iter().all(|x| x.is_nan()) && out[0][0][4..].iter().all(|x| x.is_finite())
    );
    assert!(out[0][1].iter().all(|x| x.is_finite()));
    assert!(out[0][2][4..].iter().all(|x| x.is_nan()));
}

#[test]
fn half_precision_falls_back_to_the_composed_path() {
    let levels = large_levels();
    let problem = large_problem(DType::F32, (1, 2, 4, 6, 2));
    let reference = ms_deform_attn_core(&problem[0], &levels, &problem[1], &problem[2]).unwrap();
    let half = problem.each_ref().map(|t| t.to_dtype(DType::BF16).unwrap());
    let out = ms_deform_attn_core(&half[0], &levels, &half[1], &half[2]).unwrap();
    assert_eq!(out.dtype(), DType::BF16);
    let err = max_abs_diff(&out.to_dtype(DType::F32).unwrap(), &reference);
    assert!(err < 0.05, "bf16 against f32: {err}");
}
