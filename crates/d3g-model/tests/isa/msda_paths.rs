//! The multi-scale deformable attention kernel on every instruction-set path: its loops
//! are plain Rust without reassociation or FMA contraction, so output and gradients must
//! be the same bits as the baseline's, in f32 and f64.

use candle_core::{DType, Device, Tensor, Var};
use d3g_model::deformable::msda::{ms_deform_attn_core, Levels};
use d3g_model::isa::{self, Isa};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

#[test]
fn msda_kernel_paths_agree_bit_for_bit() {
    let levels = Levels::new(vec![(8, 9), (4, 5), (2, 3), (1, 1)]).unwrap();
    let (b, m, dh, lq, l, p) = (2, 4, 8, 30, 4, 4);
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let mut rand = |shape: &[usize], lo: f64, hi: f64| {
        let n = shape.iter().product();
        let v: Vec<f64> = (0..n).map(|_| rng.random_range(lo..hi)).collect();
        Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
    };
    let inputs = [
        rand(&[b, levels.total(), m, dh], -1.0, 1.0),
        rand(&[b, lq, m, l, p, 2], -0.2, 1.2),
        rand(&[b, lq, m, l, p], 0.0, 0.2),
    ];
    let grad = rand(&[b, lq, m * dh], -1.0, 1.0);
    for dtype in [DType::F32, DType::F64] {
        let run = || -> Vec<Vec<u64>> {
            let vars = inputs
                .each_ref()
                .map(|t| Var::from_tensor(&t.to_dtype(dtype).unwrap()).unwrap());
            let out = ms_deform_attn_core(&vars[0], &levels, &vars[1], &vars[2]).unwrap();
            let g = grad.to_dtype(dtype).unwrap();
            let grads = (&out * &g).unwrap().sum_all().unwrap().backward().unwrap();
            let bits = |t: &Tensor| -> Vec<u64> {
                let t = t.flatten_all().unwrap();
                match dtype {
                    DType::F32 => t
                        .to_vec1::<f32>()
                        .unwrap()
                        .iter()
                        .map(|x| x.to_bits() as u64)
                        .collect(),
                    _ => t
                        .to_vec1::<f64>()
                        .unwrap()
                        .iter()
                        .map(|x| x.to_bits())
                        .collect(),
                }
            };
            let mut all = vec![bits(&out)];
            all.extend(vars.iter().map(|v| bits(grads.get(v).unwrap())));
            all
        };
        let mut baseline = None;
        isa::for_each_available(|path| -> candle_core::Result<()> {
            let got = run();
            match &baseline {
                None => {
                    assert_eq!(path, Isa::Baseline);
                    baseline = Some(got);
                }
                Some(want) => {
                    for (what, (g, w)) in ["out", "value", "loc", "attw"]
                        .iter()
                        .zip(got.iter().zip(want))
                    {
                        assert!(g == w, "{dtype:?} {what}: {path} differs from the baseline");
                    }
                }
            }
            Ok(())
        })
        .unwrap();
    }
}
