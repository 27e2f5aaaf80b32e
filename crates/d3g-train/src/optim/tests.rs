use super::*;
use candle_nn::Init;

/// Scalar f64 AdamW, written from the PyTorch documentation's pseudo-code.
fn reference(p0: f64, grads: &[f64], lr: f64, cfg: AdamWConfig) -> f64 {
    let (mut p, mut m, mut v) = (p0, 0.0, 0.0);
    for (t, &g) in grads.iter().enumerate() {
        let t = (t + 1) as i32;
        p *= 1.0 - lr * cfg.weight_decay;
        m = cfg.beta1 * m + (1.0 - cfg.beta1) * g;
        v = cfg.beta2 * v + (1.0 - cfg.beta2) * g * g;
        let mhat = m / (1.0 - cfg.beta1.powi(t));
        let vhat = v / (1.0 - cfg.beta2.powi(t));
        p -= lr * mhat / (vhat.sqrt() + cfg.eps);
    }
    p
}

/// The one-pass f32 update equals the tensor-op update bit for bit (clipped or not,
/// first step or later, with weight decay), on values of every sign and magnitude.
#[test]
fn fused_update_is_bit_identical_to_tensor_ops() {
    let dev = Device::Cpu;
    let n = 1000;
    let wave = |seed: f32, scale: f32| -> Tensor {
        let v: Vec<f32> = (0..n)
            .map(|i| ((i as f32 * 0.37 + seed).sin() * scale) * (1.0 + (i % 7) as f32))
            .collect();
        Tensor::from_vec(v, n, &dev).unwrap()
    };
    let param = wave(0.1, 1.0);
    let grad = wave(0.7, 0.03);
    for (clip, step) in [(1.0, 1), (0.25, 1), (1.0, 40), (0.5, 300)] {
        let m = Moments {
            exp_avg: wave(1.3, 0.01),
            exp_avg_sq: wave(2.1, 1e-4).abs().unwrap(),
            step,
        };
        let (beta1, beta2, lr, wd) = (0.9f64, 0.999f64, 5e-4, 1e-4);
        let k = Coeffs {
            clip,
            beta1,
            beta2,
            eps: 1e-8,
            lr_bc1: lr / (1.0 - beta1.powi(step as i32 + 1)),
            inv_bc2: 1.0 / (1.0 - beta2.powi(step as i32 + 1)),
            decay: 1.0 - lr * wd,
        };
        let fused = update(&param, &grad, &m, &k).unwrap();
        let ops = update_ops(&param, &grad, &m, &k).unwrap();
        for (a, b) in fused.iter().zip(&ops) {
            let (a, b) = (a.to_vec1::<f32>().unwrap(), b.to_vec1::<f32>().unwrap());
            let same = a.iter().zip(&b).all(|(x, y)| x.to_bits() == y.to_bits());
            assert!(
                same,
                "clip {clip}, step {step}: fused and tensor-op updates differ"
            );
        }
    }
}

fn quadratic_varmap() -> (VarMap, Tensor) {
    let varmap = VarMap::new();
    let w = varmap
        .get((3,), "w", Init::Const(1.0), DType::F32, &Device::Cpu)
        .unwrap();
    varmap
        .get(
            (2,),
            "bn.running_mean",
            Init::Const(0.0),
            DType::F32,
            &Device::Cpu,
        )
        .unwrap();
    (varmap, w)
}

#[test]
fn matches_scalar_reference_on_a_quadratic() {
    let (varmap, w) = quadratic_varmap();
    let cfg = AdamWConfig {
        weight_decay: 0.1,
        ..AdamWConfig::detr()
    };
    let mut opt = AdamW::new(&varmap, cfg);
    assert_eq!(opt.params().len(), 1, "running stats are not parameters");
    let coef = Tensor::new(&[1f32, -2.0, 3.0], &Device::Cpu).unwrap();
    let mut seen: Vec<Vec<f64>> = vec![vec![]; 3];
    for _ in 0..5 {
        // loss = sum(coef * w^2) => grad = 2 coef w
        let loss = (w.sqr().unwrap() * &coef).unwrap().sum_all().unwrap();
        let grads = loss.backward().unwrap();
        let g = grads.get(&w).unwrap().to_vec1::<f32>().unwrap();
        for (i, gi) in g.iter().enumerate() {
            seen[i].push(*gi as f64);
        }
        opt.step(&grads, |_| 0.05, None).unwrap();
    }
    let got = w.to_vec1::<f32>().unwrap();
    for i in 0..3 {
        let want = reference(1.0, &seen[i], 0.05, cfg);
        assert!(
            (got[i] as f64 - want).abs() < 1e-5,
            "param {i}: {} vs {want}",
            got[i]
        );
    }
    assert_eq!(opt.step_counts()["w"], 5);
}

#[test]
fn clipping_scales_to_max_norm_and_frozen_groups_stay() {
    let (varmap, w) = quadratic_varmap();
    let cfg = AdamWConfig {
        weight_decay: 0.0,
        ..AdamWConfig::detr()
    };
    let mut opt = AdamW::new(&varmap, cfg);
    let loss = (w.clone() * 100.0).unwrap().sum_all().unwrap();
    let grads = loss.backward().unwrap();
    let frozen = ParamGroups {
        groups: vec![("w".into(), 0.0)],
        default_mult: 1.0,
    };
    let stats = opt
        .step(&grads, |n| 0.1 * frozen.mult(n), Some(0.1))
        .unwrap();
    assert!((stats.grad_norm - (3f64 * 100.0 * 100.0).sqrt()).abs() < 1e-3);
    assert_eq!(stats.updated, 0);
    assert_eq!(w.to_vec1::<f32>().unwrap(), vec![1.0; 3]);
    // Adam's first step moves each coordinate by ~lr whatever the clipping scale.
    opt.step(&grads, |_| 0.1, Some(0.1)).unwrap();
    for x in w.to_vec1::<f32>().unwrap() {
        assert!((x - 0.9).abs() < 1e-4, "{x}");
    }
}

#[test]
fn state_round_trips_through_files() {
    let dir = tempfile::tempdir().unwrap();
    let (varmap, w) = quadratic_varmap();
    let mut opt = AdamW::new(&varmap, AdamWConfig::detr());
    for _ in 0..3 {
        let grads = w.sqr().unwrap().sum_all().unwrap().backward().unwrap();
        opt.step(&grads, |_| 0.01, None).unwrap();
    }
    let path = dir.path().join("optim.safetensors");
    opt.save_moments(&path).unwrap();
    let steps = opt.step_counts();
    let mut other = AdamW::new(&varmap, AdamWConfig::detr());
    other.load_state(&path, &steps).unwrap();
    let before = w.to_vec1::<f32>().unwrap();
    let grads = w.sqr().unwrap().sum_all().unwrap().backward().unwrap();
    opt.step(&grads, |_| 0.01, None).unwrap();
    let a = w.to_vec1::<f32>().unwrap();
    w.as_ref();
    varmap.data().lock().unwrap()["w"]
        .set(&Tensor::new(before.as_slice(), &Device::Cpu).unwrap())
        .unwrap();
    let grads = w.sqr().unwrap().sum_all().unwrap().backward().unwrap();
    other.step(&grads, |_| 0.01, None).unwrap();
    assert_eq!(
        a,
        w.to_vec1::<f32>().unwrap(),
        "restored optimizer steps identically"
    );
    let bad = BTreeMap::from([("nope".to_string(), 1u64)]);
    let err = other.load_state(&path, &bad).unwrap_err().to_string();
    assert!(err.contains("unknown parameter nope"), "{err}");
}

#[test]
fn gradient_norm_sums_squares_in_f64_on_every_path() {
    // Lengths around the lane count, values whose squares need f64 to add exactly.
    for n in [0usize, 1, 7, 8, 9, 17, 1000] {
        let x: Vec<f32> = (0..n).map(|i| (i as f32 - 3.5) * 1.0e3 + 0.25).collect();
        let want: f64 = x.iter().map(|&v| f64::from(v) * f64::from(v)).sum();
        let got = super::sum_of_squares(&x);
        assert!(
            (got - want).abs() <= 1e-12 * want.max(1.0),
            "n = {n}: {got} vs {want}"
        );
    }
    // The optimizer's norm, on a contiguous gradient and on a transposed (strided) one.
    let (varmap, w) = quadratic_varmap();
    let opt = AdamW::new(&varmap, AdamWConfig::detr());
    let loss = (w.clone() * 3.0).unwrap().sum_all().unwrap();
    let grads = loss.backward().unwrap();
    assert_eq!(opt.grad_norm(&grads).unwrap(), (3.0f64 * 9.0).sqrt());
    let m = Tensor::new(&[[1f32, 2.0], [3.0, 4.0]], &Device::Cpu).unwrap();
    assert_eq!(super::squares_of(&m.t().unwrap()).unwrap(), 30.0);
    assert_eq!(super::squares_of(&m).unwrap(), 30.0);
}
