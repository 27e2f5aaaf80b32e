//! The anchor generator: cell anchors and the grid order by hand, caching and checks.

use std::sync::Arc;

use d3g_rcnn::anchors::{cell_anchors, grid_anchors};
use d3g_rcnn::{AnchorConfig, AnchorGenerator};

fn close(a: &[f32; 4], b: &[f64; 4], tol: f64) -> bool {
    a.iter()
        .zip(b)
        .all(|(&x, &y)| (f64::from(x) - y).abs() <= tol)
}

#[test]
fn cell_anchors_by_hand() {
    // Size 32: area 1024. Ratio 0.5: w = √2048, h = w / 2; ratio 1: 32 × 32; ratio 2:
    // w = √512, h = 2w. Not rounded (torchvision would round to integers).
    let c = cell_anchors(&[32.0], &[0.5, 1.0, 2.0]);
    let w0 = 2048f64.sqrt();
    let w2 = 512f64.sqrt();
    let want = [
        [-w0 / 2.0, -w0 / 4.0, w0 / 2.0, w0 / 4.0],
        [-16.0, -16.0, 16.0, 16.0],
        [-w2 / 2.0, -w2, w2 / 2.0, w2],
    ];
    assert_eq!(c.len(), 3);
    for (g, w) in c.iter().zip(&want) {
        assert!(close(g, w, 1e-5), "{g:?} vs {w:?}");
    }
    assert!(
        (c[0][2] - 22.627417).abs() < 1e-5,
        "not rounded: {:?}",
        c[0]
    );
    // Size-major, then ratio: sizes 2 and 4 with ratios 1 and 4.
    let c = cell_anchors(&[2.0, 4.0], &[1.0, 4.0]);
    let want = [
        [-1.0, -1.0, 1.0, 1.0],
        [-0.5, -2.0, 0.5, 2.0],
        [-2.0, -2.0, 2.0, 2.0],
        [-1.0, -4.0, 1.0, 4.0],
    ];
    for (g, w) in c.iter().zip(&want) {
        assert!(close(g, w, 1e-6), "{c:?}");
    }
}

#[test]
fn grid_order_is_row_major_then_cell_anchor() {
    let cell = [[-1.0, -2.0, 1.0, 2.0], [-3.0, -3.0, 3.0, 3.0]];
    // 2 rows × 3 columns at stride 8.
    let g = grid_anchors(&cell, 8, 0.0, (2, 3));
    assert_eq!(g.len(), 2 * 3 * 2);
    for j in 0..2 {
        for i in 0..3 {
            for (a, c) in cell.iter().enumerate() {
                let (x, y) = ((8 * i) as f32, (8 * j) as f32);
                assert_eq!(
                    g[(j * 3 + i) * 2 + a],
                    [c[0] + x, c[1] + y, c[2] + x, c[3] + y]
                );
            }
        }
    }
    // Entry 3 is location (row 0, column 1), cell anchor 1: shifted by x = 8 only.
    assert_eq!(g[3], [5.0, -3.0, 11.0, 3.0]);
    // Offset 0.5: every centre moves by half a stride.
    let h = grid_anchors(&cell, 8, 0.5, (2, 3));
    for (p, q) in g.iter().zip(&h) {
        assert_eq!([p[0] + 4.0, p[1] + 4.0, p[2] + 4.0, p[3] + 4.0], *q);
    }
}

#[test]
fn generator_levels_and_cache() {
    let gen = AnchorGenerator::new(AnchorConfig::paper()).unwrap();
    assert_eq!(gen.num_cell_anchors(), 3);
    let sizes = [(4, 5), (2, 3), (1, 2), (1, 1), (1, 1)];
    let a = gen.anchors(&sizes).unwrap();
    let counts: Vec<usize> = a.levels.iter().map(|r| r.len()).collect();
    assert_eq!(counts, vec![60, 18, 6, 3, 3]);
    assert_eq!(a.boxes.len(), 90);
    // Level 1 (stride 8, size 64): its location (row 1, column 2), ratio 1, is the 64 × 64
    // square centred at (16, 8).
    let l1 = a.level(1);
    assert_eq!(l1[(3 + 2) * 3 + 1], [-16.0, -24.0, 48.0, 40.0]);
    // p6 (stride 64, size 512), location 0, ratio 1.
    assert_eq!(a.level(4)[1], [-256.0, -256.0, 256.0, 256.0]);
    assert_eq!(gen.cell_anchors(2).unwrap()[1], [-64.0, -64.0, 64.0, 64.0]);
    // Same sizes: the same anchors, not rebuilt; other sizes: new ones.
    assert!(Arc::ptr_eq(&a, &gen.anchors(&sizes).unwrap()));
    let b = gen
        .anchors(&[(4, 4), (2, 3), (1, 2), (1, 1), (1, 1)])
        .unwrap();
    assert!(!Arc::ptr_eq(&a, &b));
    assert_eq!(b.levels[0].len(), 48);
    assert!(gen.anchors(&sizes[..4]).is_err());
}

#[test]
fn config_is_checked() {
    let small = AnchorConfig::fpn_with_sizes(&[8.0, 16.0]);
    assert_eq!(small.strides, vec![4, 8]);
    assert_eq!(small.sizes, vec![vec![8.0], vec![16.0]]);
    assert!(small.validate().is_ok());
    let mut bad = small.clone();
    bad.strides.pop();
    assert!(AnchorGenerator::new(bad).is_err());
    let mut bad = small.clone();
    bad.sizes[1].push(20.0);
    assert!(bad.validate().is_err());
    let mut bad = small.clone();
    bad.aspect_ratios[0] = 0.0;
    assert!(bad.validate().is_err());
    let mut bad = small.clone();
    bad.offset = 1.0;
    assert!(bad.validate().is_err());
    let mut bad = small;
    bad.sizes[0][0] = f32::NAN;
    assert!(bad.validate().is_err());
}
