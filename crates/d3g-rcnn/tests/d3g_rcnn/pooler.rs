//! detectron2's ROIPooler (ROIAlignV2): the PyTorch fixture (levels, 7×7 and 14×14 outputs,
//! feature gradients), the level rule by hand at its boundaries, and errors.

use candle_core::{DType, Device, Tensor, Var};
use d3g_rcnn::{assign_boxes_to_levels, roi_align, Box4, RoiAlignConfig, RoiPooler};
use safetensors::SafeTensors;

use crate::fixtures::{bytes, flat, get, max_abs_diff};

fn boxes_of(v: &[f64]) -> Vec<Box4> {
    v.chunks_exact(4)
        .map(|b| [b[0] as f32, b[1] as f32, b[2] as f32, b[3] as f32])
        .collect()
}

#[test]
fn matches_the_torch_reference_levels_outputs_and_gradients() {
    let raw = bytes("roi_heads.safetensors");
    let st = SafeTensors::deserialize(&raw).unwrap();
    let dev = Device::Cpu;
    let feats: Vec<Var> = (0..4)
        .map(|l| {
            let (shape, v) = get(&st, &format!("pool.feat.{l}"));
            Var::from_tensor(&Tensor::from_vec(v, shape, &dev).unwrap()).unwrap()
        })
        .collect();
    let tensors: Vec<Tensor> = feats.iter().map(|f| f.as_tensor().clone()).collect();
    let lists = [
        boxes_of(&get(&st, "pool.boxes.0").1),
        boxes_of(&get(&st, "pool.boxes.1").1),
    ];
    let canonical = get(&st, "pool.canonical").1[0];
    for size in [7usize, 14] {
        let pooler = RoiPooler::new(size, &[4, 8, 16, 32], canonical).unwrap();
        let all: Vec<Box4> = lists.concat();
        let levels: Vec<f64> = pooler
            .levels(&all)
            .unwrap()
            .into_iter()
            .map(|l| l as f64)
            .collect();
        assert_eq!(levels, get(&st, "pool.levels").1);
        let out = pooler.forward(&tensors, &lists).unwrap();
        let (shape, want) = get(&st, &format!("pool.out{size}"));
        assert_eq!(out.dims(), &shape[..]);
        let d = max_abs_diff(&flat(&out), &want);
        assert!(d <= 1e-10, "{size}×{size}: forward differs by {d}");
        if size == 7 {
            let go = Tensor::from_vec(get(&st, "pool.grad_out7").1, shape, &dev).unwrap();
            let grads = (out * go).unwrap().sum_all().unwrap().backward().unwrap();
            for (l, f) in feats.iter().enumerate() {
                let g = grads.get(f.as_tensor()).expect("gradient of a level");
                let want = get(&st, &format!("pool.grad_feat7.{l}")).1;
                assert!(
                    want.iter().any(|&v| v != 0.0),
                    "level {l} unused by the case"
                );
                let d = max_abs_diff(&flat(g), &want);
                assert!(d <= 1e-10, "level {l}: gradient differs by {d}");
            }
        }
    }
}

#[test]
fn level_rule_at_its_boundaries() {
    // floor(4 + log2(sqrt(area) / 224 + 1e-8)) clamped to [2, 5], index = level - 2.
    let cases: [(Box4, usize); 8] = [
        ([0.0, 0.0, 112.0, 112.0], 1),   // exactly 224 / 2: level 3
        ([0.0, 0.0, 112.0, 111.99], 0),  // just below
        ([10.0, 10.0, 234.0, 234.0], 2), // 224: level 4
        ([0.0, 0.0, 224.0, 223.99], 1),  // just below
        ([0.0, 0.0, 896.0, 224.0], 3),   // 448: level 5
        ([0.0, 0.0, 2000.0, 2000.0], 3), // clamped to 5
        ([5.0, 5.0, 5.0, 40.0], 0),      // zero area: the finest level
        ([0.0, 0.0, 1.0, 1.0], 0),       // clamped to 2
    ];
    let boxes: Vec<Box4> = cases.iter().map(|c| c.0).collect();
    let want: Vec<usize> = cases.iter().map(|c| c.1).collect();
    assert_eq!(
        assign_boxes_to_levels(&boxes, 2, 5, 224.0, 4).unwrap(),
        want
    );
    let pooler = RoiPooler::new(7, &[4, 8, 16, 32], 224.0).unwrap();
    assert_eq!(pooler.levels(&boxes).unwrap(), want);
    // The canonical size scales the boundaries.
    let small = RoiPooler::new(7, &[4, 8, 16, 32], 56.0).unwrap();
    assert_eq!(
        small
            .levels(&[[0.0, 0.0, 28.0, 28.0], [0.0, 0.0, 28.0, 27.9]])
            .unwrap(),
        vec![1, 0]
    );
    // As detectron2, the rule runs in f32: a box whose size quotient is one f32 step below 0.5
    // is lifted to level 3 by the 1e-8 (added in f32), one a little further below is not.
    let near = [
        [0.0f32, 0.0, 112.0, 112.0 * (1.0 - 2e-7)],
        [0.0, 0.0, 112.0, 111.998],
    ];
    assert_eq!(
        assign_boxes_to_levels(&near, 2, 5, 224.0, 4).unwrap(),
        vec![1, 0]
    );
}

#[test]
fn one_level_pools_everything_on_it_like_roi_align() {
    let dev = Device::Cpu;
    let x = Tensor::arange(0f64, 2.0 * 3.0 * 10.0 * 12.0, &dev)
        .unwrap()
        .reshape((2, 3, 10, 12))
        .unwrap();
    let lists = vec![
        vec![[1.0f32, 2.0, 30.0, 20.0]],
        vec![[0.0, 0.0, 400.0, 400.0], [3.0, 3.0, 9.0, 5.0]],
    ];
    let pooler = RoiPooler::new(7, &[4], 224.0).unwrap();
    let out = pooler.forward(std::slice::from_ref(&x), &lists).unwrap();
    let rois = Tensor::from_vec(
        vec![
            0.0, 1.0, 2.0, 30.0, 20.0, 1.0, 0.0, 0.0, 400.0, 400.0, 1.0, 3.0, 3.0, 9.0, 5.0,
        ],
        (3, 5),
        &dev,
    )
    .unwrap();
    let want = roi_align(&x, &rois, &RoiAlignConfig::v2_7x7(0.25)).unwrap();
    assert!(max_abs_diff(&flat(&out), &flat(&want)) < 1e-12);
}

#[test]
fn empty_lists_and_errors() {
    let dev = Device::Cpu;
    let feats: Vec<Tensor> = [16usize, 8, 4, 2]
        .iter()
        .map(|&s| Tensor::ones((2, 3, s, s), DType::F32, &dev).unwrap())
        .collect();
    let pooler = RoiPooler::new(7, &[4, 8, 16, 32], 224.0).unwrap();
    let none: Vec<Vec<Box4>> = vec![vec![], vec![]];
    assert_eq!(pooler.forward(&feats, &none).unwrap().dims(), &[0, 3, 7, 7]);
    let ok = vec![vec![[1.0f32, 1.0, 9.0, 9.0]], vec![]];
    assert!(pooler.forward(&feats[..3], &ok).is_err(), "map count");
    assert!(pooler.forward(&feats, &ok[..1]).is_err(), "list count");
    let nan = vec![vec![[f32::NAN, 1.0, 9.0, 9.0]], vec![]];
    assert!(pooler.forward(&feats, &nan).is_err());
    let inverted = vec![vec![[9.0f32, 1.0, 1.0, 9.0]], vec![]];
    assert!(pooler.forward(&feats, &inverted).is_err());
    let mut bad = feats.clone();
    bad[2] = Tensor::ones((2, 4, 4, 4), DType::F32, &dev).unwrap();
    assert!(pooler.forward(&bad, &ok).is_err(), "channel count");
    assert!(RoiPooler::new(7, &[4, 8, 32], 224.0).is_err());
    assert!(RoiPooler::new(7, &[3, 6], 224.0).is_err());
    assert!(RoiPooler::new(0, &[4], 224.0).is_err());
    assert!(RoiPooler::new(7, &[], 224.0).is_err());
    assert!(RoiPooler::new(7, &[4], 0.0).is_err());
}
