//! ROIAlign's CPU kernel ([`pool`] on f32 / f64 CPU tensors) against the composed candle-op
//! path ([`pool_composed`]): values and feature gradients on random cases, thread-count
//! independence, finite differences, empty ROI lists and malformed tables.

use candle_core::{DType, Device, Tensor, Var};
use d3g_rcnn::{
    pool, pool_composed, roi_align, roi_align_rows, RcnnError, RoiAlignConfig, SampleTable,
};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::fixtures::flat;

/// `len` values uniform in (-1, 1).
fn uniform(len: usize, rng: &mut ChaCha8Rng) -> Vec<f64> {
    (0..len).map(|_| rng.random::<f64>() * 2.0 - 1.0).collect()
}

/// `k` ROIs on `n` images of a `h × w` map at `scale`: corners anywhere from a little
/// outside the map to past it, some degenerate (zero or tiny extent).
fn random_rois(
    k: usize,
    n: usize,
    (h, w): (usize, usize),
    scale: f64,
    rng: &mut ChaCha8Rng,
) -> Vec<[f64; 5]> {
    (0..k)
        .map(|i| {
            let (mh, mw) = (h as f64 / scale, w as f64 / scale);
            let x1 = (rng.random::<f64>() * 1.4 - 0.2) * mw;
            let y1 = (rng.random::<f64>() * 1.4 - 0.2) * mh;
            let (bw, bh) = if i % 7 == 3 {
                (0.0, rng.random::<f64>() * 0.1)
            } else {
                (
                    rng.random::<f64>() * mw * 0.8,
                    rng.random::<f64>() * mh * 0.8,
                )
            };
            [rng.random_range(0..n) as f64, x1, y1, x1 + bw, y1 + bh]
        })
        .collect()
}

/// One random case: features, ROIs, configuration.
struct Case {
    shape: (usize, usize, usize, usize),
    x: Vec<f64>,
    rois: Vec<[f64; 5]>,
    cfg: RoiAlignConfig,
}

fn cases() -> Vec<Case> {
    let mut rng = ChaCha8Rng::seed_from_u64(17);
    // (N, C, H, W), K, output size, scale, sampling ratio, aligned
    let specs = [
        ((2, 3, 9, 11), 6, (3, 4), 0.5, 0, true),
        ((1, 70, 13, 8), 9, (7, 7), 0.25, 0, true),
        ((3, 5, 6, 7), 8, (2, 2), 1.0, 2, false),
        ((2, 130, 10, 12), 5, (4, 3), 0.5, -1, false),
        ((1, 1, 1, 1), 3, (2, 3), 1.0, 1, true),
    ];
    specs
        .into_iter()
        .map(|(shape, k, output_size, scale, sr, aligned)| {
            let (n, c, h, w) = shape;
            Case {
                shape,
                x: uniform(n * c * h * w, &mut rng),
                rois: random_rois(k, n, (h, w), scale, &mut rng),
                cfg: RoiAlignConfig {
                    output_size,
                    spatial_scale: scale,
                    sampling_ratio: sr,
                    aligned,
                },
            }
        })
        .collect()
}

/// The table of `case` with its entries reversed (so not in bin order).
fn reversed(table: &SampleTable) -> SampleTable {
    let mut t = table.clone();
    t.index.reverse();
    t.bin.reverse();
    t.weight.reverse();
    t
}

/// [`pool`] or [`pool_composed`].
type PoolFn = fn(&Tensor, &SampleTable, usize, (usize, usize)) -> Result<Tensor, RcnnError>;

/// Pooled values and the feature gradient of `Σ out·go` for a pooling function.
fn run(f: PoolFn, case: &Case, table: &SampleTable, dt: DType, go: &[f64]) -> (Vec<f64>, Vec<f64>) {
    let dev = Device::Cpu;
    let x = Var::from_tensor(
        &Tensor::from_vec(case.x.clone(), case.shape, &dev)
            .unwrap()
            .to_dtype(dt)
            .unwrap(),
    )
    .unwrap();
    let out = f(x.as_tensor(), table, case.rois.len(), case.cfg.output_size).unwrap();
    let go = Tensor::from_vec(go.to_vec(), out.shape(), &dev)
        .unwrap()
        .to_dtype(dt)
        .unwrap();
    let grads = (&out * go).unwrap().sum_all().unwrap().backward().unwrap();
    let g = grads
        .get(x.as_tensor())
        .map(flat)
        .unwrap_or_else(|| vec![0.0; case.x.len()]);
    (flat(&out), g)
}

/// `max |a - b| / max(1, max |b|)`.
fn rel_diff(a: &[f64], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len());
    let scale = b.iter().fold(1.0f64, |m, v| m.max(v.abs()));
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
        / scale
}

#[test]
fn kernel_matches_composed_path() {
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    for (i, case) in cases().iter().enumerate() {
        let (n, _, h, w) = case.shape;
        let table = SampleTable::build(&case.rois, n, h, w, &case.cfg).unwrap();
        assert!(!table.index.is_empty(), "case {i} samples nothing");
        let (ph, pw) = case.cfg.output_size;
        let go = uniform(case.rois.len() * case.shape.1 * ph * pw, &mut rng);
        for (t, tab) in [table.clone(), reversed(&table)].iter().enumerate() {
            for (dt, tol) in [(DType::F64, 1e-12), (DType::F32, 1e-5)] {
                let (ok, gk) = run(pool, case, tab, dt, &go);
                let (oc, gc) = run(pool_composed, case, tab, dt, &go);
                let dv = rel_diff(&ok, &oc);
                let dg = rel_diff(&gk, &gc);
                assert!(
                    dv <= tol,
                    "case {i}, table {t}, {dt:?}: values differ by {dv}"
                );
                assert!(
                    dg <= tol,
                    "case {i}, table {t}, {dt:?}: gradients differ by {dg}"
                );
                assert!(gk.iter().any(|&v| v != 0.0), "case {i}: zero gradient");
            }
        }
    }
}

#[test]
fn kernel_results_do_not_depend_on_the_thread_count() {
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let (n, c, h, w) = (2, 150, 20, 24);
    let case = Case {
        shape: (n, c, h, w),
        x: uniform(n * c * h * w, &mut rng),
        rois: random_rois(40, n, (h, w), 0.5, &mut rng),
        cfg: RoiAlignConfig::v2_7x7(0.5),
    };
    let table = SampleTable::build(&case.rois, n, h, w, &case.cfg).unwrap();
    let go = uniform(case.rois.len() * c * 49, &mut rng);
    for dt in [DType::F32, DType::F64] {
        let results: Vec<_> = [1, 3]
            .iter()
            .map(|&threads| {
                rayon::ThreadPoolBuilder::new()
                    .num_threads(threads)
                    .build()
                    .unwrap()
                    .install(|| run(pool, &case, &table, dt, &go))
            })
            .collect();
        // Bit for bit: f32 results are exact in f64.
        assert!(results[0].0 == results[1].0, "{dt:?}: values differ");
        assert!(results[0].1 == results[1].1, "{dt:?}: gradients differ");
    }
}

#[test]
fn kernel_gradient_matches_finite_differences() {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let (n, c, h, w) = (2, 67, 4, 5);
    let x0 = uniform(n * c * h * w, &mut rng);
    let rois = [
        [1.0, 0.3, 0.2, 4.1, 3.7],
        [0.0, -1.5, 1.0, 7.0, 6.5],
        [1.0, 2.2, 2.9, 2.3, 3.0],
    ];
    let cfg = RoiAlignConfig {
        output_size: (2, 3),
        spatial_scale: 0.9,
        sampling_ratio: 0,
        aligned: true,
    };
    let dev = Device::Cpu;
    let go = uniform(rois.len() * c * 6, &mut rng);
    let go_t = Tensor::from_vec(go.clone(), (rois.len(), c, 2, 3), &dev).unwrap();
    let table = reversed(&SampleTable::build(&rois, n, h, w, &cfg).unwrap());
    let loss = |x: &[f64]| -> f64 {
        let t = Tensor::from_vec(x.to_vec(), (n, c, h, w), &dev).unwrap();
        let o = pool(&t, &table, rois.len(), cfg.output_size).unwrap();
        flat(&o).iter().zip(&go).map(|(a, b)| a * b).sum()
    };
    let x = Var::from_tensor(&Tensor::from_vec(x0.clone(), (n, c, h, w), &dev).unwrap()).unwrap();
    let o = pool(x.as_tensor(), &table, rois.len(), cfg.output_size).unwrap();
    let grads = (o * &go_t).unwrap().sum_all().unwrap().backward().unwrap();
    let g = flat(grads.get(x.as_tensor()).unwrap());
    let eps = 1e-6;
    for i in (0..x0.len()).step_by(3) {
        let mut p = x0.clone();
        p[i] += eps;
        let mut m = x0.clone();
        m[i] -= eps;
        let fd = (loss(&p) - loss(&m)) / (2.0 * eps);
        assert!((fd - g[i]).abs() <= 1e-8, "element {i}: {fd} vs {}", g[i]);
    }
}

#[test]
fn empty_roi_lists_and_samples_off_the_map() {
    let dev = Device::Cpu;
    let cfg = RoiAlignConfig::v2_7x7(1.0);
    for dt in [DType::F32, DType::F64] {
        let x = Var::from_tensor(&Tensor::ones((2, 3, 5, 6), dt, &dev).unwrap()).unwrap();
        let o = roi_align_rows(x.as_tensor(), &[], &cfg).unwrap();
        assert_eq!(o.dims(), &[0, 3, 7, 7]);
        assert_eq!(o.dtype(), dt);
        let rois = Tensor::zeros((0, 5), dt, &dev).unwrap();
        let o = roi_align(x.as_tensor(), &rois, &cfg).unwrap();
        assert_eq!(o.dims(), &[0, 3, 7, 7]);
        // Every sample far off the map: zeros, and a zero (or absent) gradient.
        let far = [
            [1.0, 100.0, 100.0, 120.0, 130.0],
            [0.0, -50.0, -40.0, -20.0, -10.0],
        ];
        let o = roi_align_rows(x.as_tensor(), &far, &cfg).unwrap();
        assert_eq!(o.dims(), &[2, 3, 7, 7]);
        assert!(flat(&o).iter().all(|&v| v == 0.0));
        let grads = o.sum_all().unwrap().backward().unwrap();
        if let Some(g) = grads.get(x.as_tensor()) {
            assert!(flat(g).iter().all(|&v| v == 0.0));
        }
    }
}

#[test]
fn malformed_tables_are_errors() {
    let dev = Device::Cpu;
    let x = Tensor::ones((1, 2, 3, 3), DType::F32, &dev).unwrap();
    let out_of_map = SampleTable {
        index: vec![9],
        bin: vec![0],
        weight: vec![1.0],
    };
    assert!(pool(&x, &out_of_map, 1, (1, 1)).is_err());
    let out_of_bins = SampleTable {
        index: vec![0],
        bin: vec![1],
        weight: vec![1.0],
    };
    assert!(pool(&x, &out_of_bins, 1, (1, 1)).is_err());
    let ragged = SampleTable {
        index: vec![0, 1],
        bin: vec![0],
        weight: vec![1.0],
    };
    assert!(pool(&x, &ragged, 1, (1, 1)).is_err());
}
