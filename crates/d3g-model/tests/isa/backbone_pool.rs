//! The padded max pool (ResNet stem) against a brute-force reference, candle's unpadded pool
//! and finite differences.

use candle_core::{DType, Device, Result, Tensor, Var};
use d3g_model::isa;
use d3g_model::pool::{max_pool2d, max_pool2d_candle, MaxPool2dConfig};
use rand::seq::SliceRandom;
use rand::Rng;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// Distinct values (no ties, so finite differences see a single maximum per window).
fn distinct(shape: &[usize], seed: u64) -> Result<Vec<f64>> {
    let n: usize = shape.iter().product();
    let mut v: Vec<f64> = (0..n).map(|i| i as f64 * 0.37 - 5.0).collect();
    v.shuffle(&mut ChaCha8Rng::seed_from_u64(seed));
    Ok(v)
}

/// Brute force: −∞ outside the image, max over each window.
fn reference(
    x: &[f64],
    (planes, h, w): (usize, usize, usize),
    k: usize,
    s: usize,
    p: usize,
) -> Vec<f64> {
    let (ho, wo) = ((h + 2 * p - k) / s + 1, (w + 2 * p - k) / s + 1);
    let mut out = Vec::new();
    for pl in 0..planes {
        for oy in 0..ho {
            for ox in 0..wo {
                let mut m = f64::NEG_INFINITY;
                for dy in 0..k {
                    for dx in 0..k {
                        let (iy, ix) = (
                            (oy * s + dy) as isize - p as isize,
                            (ox * s + dx) as isize - p as isize,
                        );
                        if iy >= 0 && ix >= 0 && (iy as usize) < h && (ix as usize) < w {
                            m = m.max(x[pl * h * w + iy as usize * w + ix as usize]);
                        }
                    }
                }
                out.push(m);
            }
        }
    }
    out
}

#[test]
fn stem_pool_matches_brute_force_at_every_parity() -> Result<()> {
    isa::for_each_available(|isa| {
        eprintln!("kernels: {isa}");
        for (i, &(h, w)) in [(7, 8), (8, 7), (7, 7), (8, 8), (3, 2)].iter().enumerate() {
            let shape = [2, 3, h, w];
            let xs = distinct(&shape, i as u64)?;
            let x = Tensor::from_vec(xs.clone(), &shape[..], &Device::Cpu)?;
            let y = max_pool2d(&x, MaxPool2dConfig::resnet_stem())?;
            assert_eq!(y.dims(), [2, 3, h.div_ceil(2), w.div_ceil(2)]);
            assert_eq!(
                y.flatten_all()?.to_vec1::<f64>()?,
                reference(&xs, (6, h, w), 3, 2, 1),
                "{h}×{w}"
            );
            let y32 = max_pool2d(&x.to_dtype(DType::F32)?, MaxPool2dConfig::resnet_stem())?;
            let want32 = y.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
            assert_eq!(y32.flatten_all()?.to_vec1::<f32>()?, want32);
        }
        Ok(())
    })
}

#[test]
fn unpadded_pool_matches_candle() -> Result<()> {
    isa::for_each_available(|isa| {
        eprintln!("kernels: {isa}");
        let xs = distinct(&[1, 2, 6, 7], 9)?;
        let x = Tensor::from_vec(xs, (1, 2, 6, 7), &Device::Cpu)?;
        let ours = max_pool2d(
            &x,
            MaxPool2dConfig {
                kernel: 2,
                stride: 2,
                padding: 0,
            },
        )?;
        let theirs = x.max_pool2d_with_stride(2, 2)?;
        assert_eq!(
            ours.flatten_all()?.to_vec1::<f64>()?,
            theirs.flatten_all()?.to_vec1::<f64>()?
        );
        Ok(())
    })
}

#[test]
fn gradient_matches_finite_differences() -> Result<()> {
    isa::for_each_available(|isa| {
        eprintln!("kernels: {isa}");
        let shape = [1, 2, 7, 8];
        let xs = distinct(&shape, 3)?;
        let r: Vec<f64> = (0..2 * 4 * 4)
            .map(|i| ((i * 7919) % 13) as f64 / 13.0 - 0.4)
            .collect();
        let rt = Tensor::from_vec(r, (1, 2, 4, 4), &Device::Cpu)?;
        let loss = |v: &[f64]| -> Result<f64> {
            let x = Tensor::from_vec(v.to_vec(), &shape[..], &Device::Cpu)?;
            (max_pool2d(&x, MaxPool2dConfig::resnet_stem())? * &rt)?
                .sum_all()?
                .to_scalar::<f64>()
        };
        let x = Var::from_vec(xs.clone(), &shape[..], &Device::Cpu)?;
        let g = (max_pool2d(x.as_tensor(), MaxPool2dConfig::resnet_stem())? * &rt)?
            .sum_all()?
            .backward()?;
        let gx = g
            .get(x.as_tensor())
            .expect("gradient")
            .flatten_all()?
            .to_vec1::<f64>()?;
        let eps = 1e-4; // values are ≥ 0.37 apart: the argmax never changes
        for j in 0..xs.len() {
            let mut p = xs.clone();
            p[j] += eps;
            let lp = loss(&p)?;
            p[j] -= 2.0 * eps;
            let fd = (lp - loss(&p)?) / (2.0 * eps);
            assert!((fd - gx[j]).abs() < 1e-9, "dx[{j}]: fd {fd} vs {}", gx[j]);
        }
        assert!(gx.iter().filter(|&&v| v != 0.0).count() > 10);
        Ok(())
    })
}

#[test]
fn ties_send_the_gradient_to_the_first_maximum() -> Result<()> {
    isa::for_each_available(|isa| {
        eprintln!("kernels: {isa}");
        // A constant 4×4 image: every window's first (top-left-most) element takes its gradient.
        let x = Var::from_vec(vec![1.0f64; 16], (1, 1, 4, 4), &Device::Cpu)?;
        let g = max_pool2d(x.as_tensor(), MaxPool2dConfig::resnet_stem())?
            .sum_all()?
            .backward()?;
        let gx = g
            .get(x.as_tensor())
            .expect("gradient")
            .flatten_all()?
            .to_vec1::<f64>()?;
        // Windows start at rows/cols −1, 1 (clipped to 0, 1): first maxima at (0,0), (0,1), (1,0), (1,1).
        let want = [
            1.0, 1.0, 0.0, 0.0, 1.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
        ];
        assert_eq!(gx, want);
        Ok(())
    })
}

#[test]
fn bad_configs_are_errors() -> Result<()> {
    let x = Tensor::zeros((1, 1, 4, 4), DType::F32, &Device::Cpu)?;
    assert!(max_pool2d(
        &x,
        MaxPool2dConfig {
            kernel: 3,
            stride: 0,
            padding: 1
        }
    )
    .is_err());
    assert!(max_pool2d(
        &x,
        MaxPool2dConfig {
            kernel: 3,
            stride: 2,
            padding: 2
        }
    )
    .is_err());
    assert!(max_pool2d(
        &x,
        MaxPool2dConfig {
            kernel: 7,
            stride: 1,
            padding: 0
        }
    )
    .is_err());
    assert!(max_pool2d(&x.flatten_all()?, MaxPool2dConfig::resnet_stem()).is_err());
    Ok(())
}

#[test]
fn nan_wins_its_window() -> Result<()> {
    isa::for_each_available(|isa| {
        eprintln!("kernels: {isa}");
        let mut v = vec![0.0f32; 16];
        v[5] = f32::NAN;
        let x = Tensor::from_vec(v, (1, 1, 4, 4), &Device::Cpu)?;
        let y = max_pool2d(&x, MaxPool2dConfig::resnet_stem())?
            .flatten_all()?
            .to_vec1::<f32>()?;
        // (1,1) lies in all four windows (rows/cols −1..1 and 1..3).
        assert!(y.iter().all(|v| v.is_nan()), "{y:?}");
        Ok(())
    })
}

/// Rows wide enough for the f32 kernel's full 16-output blocks (and a masked tail), with
/// ties (values on a coarse grid) and NaNs: output values and gradients equal the f64 path,
/// which runs the scalar loop.
#[test]
fn f32_rows_of_many_outputs_match_the_f64_path() -> Result<()> {
    isa::for_each_available(|isa| {
        eprintln!("kernels: {isa}");
        let configs = [
            MaxPool2dConfig::resnet_stem(),
            MaxPool2dConfig {
                kernel: 3,
                stride: 1,
                padding: 1,
            },
            MaxPool2dConfig {
                kernel: 2,
                stride: 2,
                padding: 0,
            },
        ];
        let shape = [2, 2, 37, 71];
        let n: usize = shape.iter().product();
        let mut xs: Vec<f64> = (0..n).map(|i| ((i * 7919) % 23) as f64 - 11.0).collect();
        for i in [5, 400, 2701, 9000] {
            xs[i] = f64::NAN;
        }
        for cfg in configs {
            let x64 = Var::from_vec(xs.clone(), &shape[..], &Device::Cpu)?;
            let x32 = Var::from_tensor(&x64.as_tensor().to_dtype(DType::F32)?)?;
            let y64 = max_pool2d(x64.as_tensor(), cfg)?;
            let y32 = max_pool2d(x32.as_tensor(), cfg)?;
            let values = |t: &Tensor| t.to_dtype(DType::F64)?.flatten_all()?.to_vec1::<f64>();
            let (v32, v64) = (values(&y32)?, values(&y64)?);
            let mismatch = v32
                .iter()
                .zip(&v64)
                .position(|(a, b)| !(a == b || (a.is_nan() && b.is_nan())));
            assert_eq!(mismatch, None, "{cfg:?}: first differing output");
            let r = Tensor::rand(0.5f32, 1.0, y32.dims(), &Device::Cpu)?;
            let g32 = (&y32 * &r)?.sum_all()?.backward()?;
            let g64 = (&y64 * r.to_dtype(DType::F64)?)?.sum_all()?.backward()?;
            let (g32, g64) = (
                values(g32.get(x32.as_tensor()).expect("gradient"))?,
                values(g64.get(x64.as_tensor()).expect("gradient"))?,
            );
            // Overlapping windows sum several output gradients into one input: in f32 and f64
            // the sums round differently; a gradient sent to another tap would be off by ≥ 0.5.
            let mismatch = g32.iter().zip(&g64).position(|(a, b)| (a - b).abs() > 1e-5);
            assert_eq!(mismatch, None, "{cfg:?}: first differing input gradient");
        }
        Ok(())
    })
}

/// The candle-op pool (what other devices run) equals the CPU kernel, values and gradients, on
/// random inputs with and without ties, at both parities and several window shapes.
#[test]
fn candle_op_pool_matches_the_cpu_kernel() -> Result<()> {
    let cfg = |kernel, stride, padding| MaxPool2dConfig {
        kernel,
        stride,
        padding,
    };
    let configs = [
        MaxPool2dConfig::resnet_stem(),
        cfg(3, 1, 1),
        cfg(2, 2, 0),
        cfg(5, 2, 2),
        cfg(3, 3, 1),
    ];
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    for (i, cfg) in configs.into_iter().enumerate() {
        for &(h, w) in &[(9, 10), (10, 9), (5, 5)] {
            let shape = [2, 3, h, w];
            let n: usize = shape.iter().product();
            let random: Vec<f64> = (0..n).map(|_| rng.random_range(-3.0..3.0)).collect();
            let ties: Vec<f64> = random.iter().map(|v| v.round()).collect();
            for xs in [random, ties] {
                let x = Var::from_vec(xs, &shape[..], &Device::Cpu)?;
                let (y, y_candle) = (
                    max_pool2d(x.as_tensor(), cfg)?,
                    max_pool2d_candle(x.as_tensor(), cfg)?,
                );
                let values = |t: &Tensor| t.flatten_all()?.to_vec1::<f64>();
                assert_eq!(values(&y)?, values(&y_candle)?, "{cfg:?} {h}×{w}");
                let r = Tensor::rand(0.5f64, 1.0, y.dims(), &Device::Cpu)?;
                let grad = |y: &Tensor| -> Result<Vec<f64>> {
                    let g = (y * &r)?.sum_all()?.backward()?;
                    values(g.get(x.as_tensor()).expect("gradient"))
                };
                let (g, g_candle) = (grad(&y)?, grad(&y_candle)?);
                let off = g
                    .iter()
                    .zip(&g_candle)
                    .position(|(a, b)| (a - b).abs() > 1e-12);
                assert_eq!(
                    off, None,
                    "config {i} {h}×{w}: first differing input gradient"
                );
            }
        }
    }
    // f32, and a NaN poisons its windows as in the kernel.
    let mut v = vec![0.5f32; 36];
    v[14] = f32::NAN;
    let x = Tensor::from_vec(v, (1, 1, 6, 6), &Device::Cpu)?;
    let stem = MaxPool2dConfig::resnet_stem();
    let nan_mask = |t: Tensor| -> Result<Vec<bool>> {
        Ok(t.flatten_all()?
            .to_vec1::<f32>()?
            .iter()
            .map(|v| v.is_nan())
            .collect())
    };
    assert_eq!(
        nan_mask(max_pool2d(&x, stem)?)?,
        nan_mask(max_pool2d_candle(&x, stem)?)?
    );
    Ok(())
}
