//! The im2col + gemm convolution against candle's built-in `conv2d` and against central
//! finite differences, over a grid of shapes, strides, paddings, dilations and parities.

use candle_core::{DType, Device, Module, Result, Tensor, Var};
use candle_nn::{Init, VarBuilder, VarMap};
use d3g_model::conv::{conv2d, conv2d_with, Conv2d, Conv2dConfig, ConvParallelism};
use d3g_model::isa;
use d3g_testkit::tensor::max_abs_diff;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// One convolution case: input (b, c_in, h, w), kernel (c_out, c_in, kh, kw), config.
#[derive(Clone, Copy, Debug)]
struct Case {
    x: (usize, usize, usize, usize),
    c_out: usize,
    k: (usize, usize),
    stride: usize,
    padding: usize,
    dilation: usize,
}

const fn case(
    x: (usize, usize, usize, usize),
    c_out: usize,
    k: (usize, usize),
    s: usize,
    p: usize,
    d: usize,
) -> Case {
    Case {
        x,
        c_out,
        k,
        stride: s,
        padding: p,
        dilation: d,
    }
}

/// Shapes of a ResNet (stem, 3×3 s1/s2, 1×1 s1/s2) at every H/W parity, plus dilation,
/// non-square kernels, and more than one block of 32 positions (the last one partial) with
/// many channels in the kernel gradient's channels-last copy.
const GRID: &[Case] = &[
    case((2, 3, 8, 8), 4, (1, 1), 1, 0, 1),
    case((2, 3, 7, 8), 4, (1, 1), 2, 0, 1),
    case((2, 3, 8, 7), 5, (3, 3), 1, 1, 1),
    case((2, 3, 7, 8), 4, (3, 3), 2, 1, 1),
    case((2, 3, 8, 7), 4, (3, 3), 2, 1, 1),
    case((2, 3, 7, 7), 4, (3, 3), 2, 1, 1),
    case((2, 3, 8, 8), 4, (3, 3), 2, 1, 1),
    case((1, 3, 13, 12), 4, (7, 7), 2, 3, 1),
    case((2, 2, 9, 8), 3, (3, 3), 1, 2, 2),
    case((2, 2, 9, 10), 3, (3, 3), 3, 0, 1),
    case((1, 2, 6, 9), 3, (3, 1), 2, 1, 1),
    case((1, 2, 5, 5), 2, (5, 5), 1, 0, 1),
    case((2, 40, 7, 9), 3, (3, 3), 1, 1, 1),
    case((1, 37, 9, 5), 2, (1, 1), 1, 0, 1),
    // "Same" 3×3 convolutions on planes with a side of one pixel (a ResNet's last stage on
    // a small input): some taps shift past the whole plane.
    case((2, 3, 1, 1), 4, (3, 3), 1, 1, 1),
    case((1, 2, 1, 4), 3, (3, 3), 1, 1, 1),
    case((1, 2, 3, 1), 3, (3, 3), 1, 1, 1),
    case((1, 2, 2, 2), 3, (5, 5), 1, 2, 1),
];

fn random(shape: &[usize], seed: u64, dtype: DType) -> Result<Tensor> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let n: usize = shape.iter().product();
    let v: Vec<f64> = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
    Tensor::from_vec(v, shape, &Device::Cpu)?.to_dtype(dtype)
}

fn inputs(c: &Case, seed: u64, dtype: DType) -> Result<(Tensor, Tensor)> {
    let (b, ci, h, w) = c.x;
    let x = random(&[b, ci, h, w], seed, dtype)?;
    let k = random(&[c.c_out, ci, c.k.0, c.k.1], seed + 1, dtype)?;
    Ok((x, k))
}

fn cfg(c: &Case) -> Conv2dConfig {
    Conv2dConfig {
        stride: c.stride,
        padding: c.padding,
        dilation: c.dilation,
    }
}

#[test]
fn forward_matches_candle_builtin_f32_and_f64() -> Result<()> {
    isa::for_each_available(|isa| {
        eprintln!("kernels: {isa}");
        for (i, c) in GRID.iter().enumerate() {
            for (dtype, tol) in [(DType::F32, 1e-5), (DType::F64, 1e-12)] {
                let (x, k) = inputs(c, i as u64, dtype)?;
                let builtin = x.conv2d(&k, c.padding, c.stride, c.dilation, 1)?;
                for par in [ConvParallelism::Batch, ConvParallelism::Gemm] {
                    let ours = conv2d_with(&x, &k, cfg(c), par)?;
                    let d = max_abs_diff(&ours, &builtin);
                    assert!(d < tol, "{c:?} {dtype:?} {par:?}: max diff {d}");
                }
            }
        }
        Ok(())
    })
}

/// Gradients of `L = Σ conv(x, k) ⊙ r` with respect to x and k.
fn grads(
    x: &Tensor,
    k: &Tensor,
    r: &Tensor,
    f: impl Fn(&Tensor, &Tensor) -> Result<Tensor>,
) -> Result<(Tensor, Tensor)> {
    let xv = Var::from_tensor(x)?;
    let kv = Var::from_tensor(k)?;
    let loss = (f(xv.as_tensor(), kv.as_tensor())? * r)?.sum_all()?;
    let g = loss.backward()?;
    let gx = g.get(xv.as_tensor()).expect("input gradient").clone();
    let gk = g.get(kv.as_tensor()).expect("kernel gradient").clone();
    Ok((gx, gk))
}

#[test]
fn gradients_match_builtin_where_it_works_and_finite_differences_everywhere() -> Result<()> {
    isa::for_each_available(|isa| {
        eprintln!("kernels: {isa}");
        let mut compared_with_builtin = 0;
        for (i, c) in GRID.iter().enumerate() {
            let (x, k) = inputs(c, 100 + i as u64, DType::F64)?;
            let y = conv2d(&x, &k, cfg(c))?;
            let r = random(y.dims(), 200 + i as u64, DType::F64)?;
            for par in [ConvParallelism::Batch, ConvParallelism::Gemm] {
                let (gx, gk) = grads(&x, &k, &r, |x, k| conv2d_with(x, k, cfg(c), par))?;
                // Built-in backward fails for stride > 1 with mixed parity: compare where it runs.
                if let Ok((bx, bk)) = grads(&x, &k, &r, |x, k| {
                    x.conv2d(k, c.padding, c.stride, c.dilation, 1)
                }) {
                    assert!(
                        max_abs_diff(&gx, &bx) < 1e-11,
                        "{c:?}: input grad vs builtin"
                    );
                    assert!(
                        max_abs_diff(&gk, &bk) < 1e-11,
                        "{c:?}: kernel grad vs builtin"
                    );
                    compared_with_builtin += 1;
                }
                // L is linear in each operand: central differences are exact up to rounding.
                let loss = |x: &Tensor, k: &Tensor| -> Result<f64> {
                    (conv2d(x, k, cfg(c))? * &r)?.sum_all()?.to_scalar::<f64>()
                };
                let eps = 1e-3;
                let xs = x.flatten_all()?.to_vec1::<f64>()?;
                let gxs = gx.flatten_all()?.to_vec1::<f64>()?;
                for j in (0..xs.len()).step_by(xs.len() / 13 + 1) {
                    let mut p = xs.clone();
                    p[j] += eps;
                    let lp = loss(&Tensor::from_vec(p.clone(), x.shape(), &Device::Cpu)?, &k)?;
                    p[j] -= 2.0 * eps;
                    let lm = loss(&Tensor::from_vec(p, x.shape(), &Device::Cpu)?, &k)?;
                    let fd = (lp - lm) / (2.0 * eps);
                    assert!(
                        (fd - gxs[j]).abs() < 1e-8,
                        "{c:?} dx[{j}]: fd {fd} vs {}",
                        gxs[j]
                    );
                }
                let ks = k.flatten_all()?.to_vec1::<f64>()?;
                let gks = gk.flatten_all()?.to_vec1::<f64>()?;
                for j in (0..ks.len()).step_by(ks.len() / 13 + 1) {
                    let mut p = ks.clone();
                    p[j] += eps;
                    let lp = loss(&x, &Tensor::from_vec(p.clone(), k.shape(), &Device::Cpu)?)?;
                    p[j] -= 2.0 * eps;
                    let lm = loss(&x, &Tensor::from_vec(p, k.shape(), &Device::Cpu)?)?;
                    let fd = (lp - lm) / (2.0 * eps);
                    assert!(
                        (fd - gks[j]).abs() < 1e-8,
                        "{c:?} dk[{j}]: fd {fd} vs {}",
                        gks[j]
                    );
                }
            }
        }
        assert!(
            compared_with_builtin >= GRID.len(),
            "only {compared_with_builtin} builtin comparisons ran"
        );
        Ok(())
    })
}

#[test]
fn builtin_backward_fails_on_mixed_parity_where_ours_works() -> Result<()> {
    // The reason this module exists: candle 0.11's conv2d backward on a 7×8 input, stride 2.
    let c = case((1, 2, 7, 8), 3, (3, 3), 2, 1, 1);
    let (x, k) = inputs(&c, 7, DType::F32)?;
    let r = random(&[1, 3, 4, 4], 8, DType::F32)?;
    assert!(grads(&x, &k, &r, |x, k| x.conv2d(k, 1, 2, 1, 1)).is_err());
    let (gx, gk) = grads(&x, &k, &r, |x, k| conv2d(x, k, cfg(&c)))?;
    assert_eq!(gx.dims(), [1, 2, 7, 8]);
    assert_eq!(gk.dims(), [3, 2, 3, 3]);
    Ok(())
}

#[test]
fn f32_gradients_match_f64() -> Result<()> {
    isa::for_each_available(|isa| {
        eprintln!("kernels: {isa}");
        let c = case((2, 3, 9, 8), 4, (3, 3), 2, 1, 1);
        let (x, k) = inputs(&c, 3, DType::F64)?;
        let r = random(&[2, 4, 5, 4], 4, DType::F64)?;
        let (gx64, gk64) = grads(&x, &k, &r, |x, k| conv2d(x, k, cfg(&c)))?;
        let f32s = |t: &Tensor| t.to_dtype(DType::F32);
        let (gx32, gk32) = grads(&f32s(&x)?, &f32s(&k)?, &f32s(&r)?, |x, k| {
            conv2d(x, k, cfg(&c))
        })?;
        assert!(max_abs_diff(&gx32.to_dtype(DType::F64)?, &gx64) < 1e-5);
        assert!(max_abs_diff(&gk32.to_dtype(DType::F64)?, &gk64) < 1e-5);
        Ok(())
    })
}

#[test]
fn only_operands_in_autograd_get_gradients() -> Result<()> {
    let c = case((2, 3, 6, 6), 4, (3, 3), 1, 1, 1);
    let (x, k) = inputs(&c, 11, DType::F32)?;
    let kv = Var::from_tensor(&k)?;
    let g = conv2d(&x, kv.as_tensor(), cfg(&c))?.sum_all()?.backward()?;
    assert!(g.get(&x).is_none());
    assert!(g.get(kv.as_tensor()).is_some());
    let xv = Var::from_tensor(&x)?;
    let g = conv2d(xv.as_tensor(), &k, cfg(&c))?.sum_all()?.backward()?;
    assert!(g.get(xv.as_tensor()).is_some());
    assert!(g.get(&k).is_none());
    Ok(())
}

#[test]
fn layer_has_torch_names_and_adds_its_bias() -> Result<()> {
    let map = VarMap::new();
    let vb = VarBuilder::from_varmap(&map, DType::F32, &Device::Cpu);
    let cfg = Conv2dConfig {
        stride: 2,
        padding: 1,
        dilation: 1,
    };
    let conv = Conv2d::new(
        3,
        5,
        3,
        cfg,
        true,
        Init::Randn {
            mean: 0.0,
            stdev: 0.1,
        },
        vb.pp("proj"),
    )?;
    let mut names: Vec<String> = map.data().lock().unwrap().keys().cloned().collect();
    names.sort();
    assert_eq!(names, ["proj.bias", "proj.weight"]);
    let bias = conv.bias().expect("bias").clone();
    assert!(bias.abs()?.max(0)?.to_scalar::<f32>()? <= 1.0 / 27f32.sqrt());
    let x = random(&[2, 3, 7, 8], 5, DType::F32)?;
    let want = x
        .conv2d(conv.weight(), 1, 2, 1, 1)?
        .broadcast_add(&bias.reshape((1, 5, 1, 1))?)?;
    assert!(max_abs_diff(&conv.forward(&x)?, &want) < 1e-5);
    Ok(())
}

#[test]
fn bad_shapes_are_errors_not_panics() -> Result<()> {
    let x = random(&[1, 3, 4, 4], 1, DType::F32)?;
    let small = Conv2dConfig::default();
    assert!(
        conv2d(&x, &random(&[2, 3, 5, 5], 2, DType::F32)?, small).is_err(),
        "kernel larger than input"
    );
    assert!(
        conv2d(&x, &random(&[2, 4, 3, 3], 2, DType::F32)?, small).is_err(),
        "channel mismatch"
    );
    let zero_stride = Conv2dConfig { stride: 0, ..small };
    assert!(
        conv2d(&x, &random(&[2, 3, 3, 3], 2, DType::F32)?, zero_stride).is_err(),
        "stride 0"
    );
    assert!(
        conv2d(&x, &random(&[2, 3, 3, 3], 2, DType::F64)?, small).is_err(),
        "dtype mismatch"
    );
    assert!(
        conv2d(
            &x.flatten_all()?,
            &random(&[2, 3, 3, 3], 2, DType::F32)?,
            small
        )
        .is_err(),
        "rank"
    );
    Ok(())
}

#[test]
fn non_contiguous_input_is_handled() -> Result<()> {
    isa::for_each_available(|isa| {
        eprintln!("kernels: {isa}");
        let x = random(&[1, 3, 6, 5], 9, DType::F32)?.transpose(2, 3)?;
        assert!(!x.is_contiguous());
        let k = random(&[2, 3, 3, 3], 10, DType::F32)?;
        let cfg = Conv2dConfig {
            stride: 2,
            padding: 1,
            dilation: 1,
        };
        let want = x.contiguous()?.conv2d(&k, 1, 2, 1, 1)?;
        assert!(max_abs_diff(&conv2d(&x, &k, cfg)?, &want) < 1e-5);
        Ok(())
    })
}
