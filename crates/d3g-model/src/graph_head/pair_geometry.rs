//! Pair geometry: hand-made features of every ordered pair of predicted boxes (and, for an
//! RGB-D model, of the depth inside them) that the graph head may add to its initial edge
//! features.
//!
//! The paper's head sees only the decoder's query vectors. Whether object i lies on object
//! j is mostly a matter of where the two boxes are and which one is nearer the camera where
//! they overlap, which a 8×8-token detector encodes weakly. With [`PairFeatures::Boxes`] or
//! [`PairFeatures::BoxesDepth`] the head computes, from each decoder layer's **detached**
//! boxes (so the features steer the relation head, never the detector), for the ordered
//! pair (i, j) with boxes `(cx, cy, w, h)` in normalized image coordinates:
//!
//! | # | feature |
//! |---|---|
//! | 0, 1 | centre offset `(cx_j − cx_i) / w_i`, `(cy_j − cy_i) / h_i` (clamped to ±10) |
//! | 2, 3 | log size ratios `ln(w_j / w_i)`, `ln(h_j / h_i)` |
//! | 4 | IoU |
//! | 5, 6 | intersection over the area of box i, of box j |
//! | 7, 8 | gaps along x and y over the mean extent, `(max(x1) − min(x2)) / ((w_i + w_j) / 2)`: negative where the boxes overlap (clamped to ±10) |
//!
//! and with depth (the normalised plane of [`d3g-data`'s depth module][depth]: 0 at the
//! view's median, one unit per 10 cm, larger is farther), from the mean depth `D_i`, `D_j`
//! inside each box and `D_ij` inside their intersection:
//!
//! | # | feature |
//! |---|---|
//! | 9 | `D_i − D_j` |
//! | 10, 11 | `D_ij − D_i`, `D_ij − D_j` (0 where the boxes do not intersect) |
//!
//! An object on top is nearer the camera and covers the overlap, so `D_ij` is close to its
//! own mean depth and below the other's. Means come from a summed-area table of the plane,
//! one per image, so each region costs four lookups. (Two more features, the intersection's
//! depth against each box's rest outside it, measured no better in a phase-2 comparison
//! on the same detector and were left out.)
//!
//! [depth]: https://docs.rs/d3g-data/latest/d3g_data/depth/index.html

use candle_core::{DType, Device, Tensor};
use serde::{Deserialize, Serialize};

use crate::error::{ModelError, Result};

/// Box features per ordered pair.
pub const BOX_FEATURES: usize = 9;
/// Extra features per ordered pair with depth.
pub const DEPTH_FEATURES: usize = 3;

/// Which pair features the graph head adds to its initial edge features.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PairFeatures {
    /// None: the paper's head (its state dict has no `pair_embed`).
    #[default]
    None,
    /// The [`BOX_FEATURES`] box features.
    Boxes,
    /// Box and depth features (needs an RGB-D model).
    BoxesDepth,
}

impl PairFeatures {
    /// Features per ordered pair (0 for [`PairFeatures::None`]).
    pub fn dim(self) -> usize {
        match self {
            Self::None => 0,
            Self::Boxes => BOX_FEATURES,
            Self::BoxesDepth => BOX_FEATURES + DEPTH_FEATURES,
        }
    }

    /// Whether the features read the depth plane.
    pub fn uses_depth(self) -> bool {
        self == Self::BoxesDepth
    }
}

/// What the pair features are computed from.
#[derive(Debug, Clone, Copy)]
pub struct PairInputs<'a> {
    /// Every decoder layer's boxes `(L, B, N, 4)`, normalized cxcywh (detached here).
    pub boxes: &'a Tensor,
    /// The normalised depth plane of each image `(B, S, S)`; needed by
    /// [`PairFeatures::BoxesDepth`].
    pub depth: Option<&'a Tensor>,
}

/// Summed-area table of one `S × S` plane: mean over any pixel rectangle in O(1).
struct SummedArea {
    side: usize,
    sums: Vec<f64>,
}

impl SummedArea {
    fn new(plane: &[f32], side: usize) -> Self {
        let w = side + 1;
        let mut sums = vec![0.0; w * w];
        for y in 0..side {
            let mut row = 0.0;
            for x in 0..side {
                row += f64::from(plane[y * side + x]);
                sums[(y + 1) * w + x + 1] = sums[y * w + x + 1] + row;
            }
        }
        Self { side, sums }
    }

    /// Sum and pixel count over the pixels a normalized `[x1, y1, x2, y2]` rectangle touches
    /// (at least one).
    fn sum(&self, r: [f64; 4]) -> (f64, f64) {
        let s = self.side as f64;
        let lo = |v: f64| ((v * s).floor().max(0.0) as usize).min(self.side - 1);
        let (x0, y0) = (lo(r[0]), lo(r[1]));
        let hi = |v: f64, l: usize| ((v * s).ceil().min(s) as usize).max(l + 1);
        let (x1, y1) = (hi(r[2], x0), hi(r[3], y0));
        let w = self.side + 1;
        let sum = self.sums[y1 * w + x1] - self.sums[y0 * w + x1] - self.sums[y1 * w + x0]
            + self.sums[y0 * w + x0];
        (sum, ((x1 - x0) * (y1 - y0)) as f64)
    }
}

/// Smallest box side used in ratios, in normalized units (a tenth of a pixel at 1024²).
const MIN_SIDE: f64 = 1e-4;
const CLAMP: f64 = 10.0;

fn xyxy(b: &[f32]) -> [f64; 4] {
    let (cx, cy) = (f64::from(b[0]), f64::from(b[1]));
    let (w, h) = (f64::from(b[2]).max(MIN_SIDE), f64::from(b[3]).max(MIN_SIDE));
    [cx - w / 2.0, cy - h / 2.0, cx + w / 2.0, cy + h / 2.0]
}

/// Depth sums of one ordered pair: `(sum, pixels)` of box i, box j and their intersection
/// (`None` when they do not intersect).
type PairDepth = ((f64, f64), (f64, f64), Option<(f64, f64)>);

/// The features of one ordered pair (i, j), written into `out` (`kind.dim()` values).
fn pair(bi: [f64; 4], bj: [f64; 4], depth: Option<PairDepth>, out: &mut [f32]) {
    let (wi, hi) = (bi[2] - bi[0], bi[3] - bi[1]);
    let (wj, hj) = (bj[2] - bj[0], bj[3] - bj[1]);
    let (cxi, cyi) = ((bi[0] + bi[2]) / 2.0, (bi[1] + bi[3]) / 2.0);
    let (cxj, cyj) = ((bj[0] + bj[2]) / 2.0, (bj[1] + bj[3]) / 2.0);
    let ix = (bi[2].min(bj[2]) - bi[0].max(bj[0])).max(0.0);
    let iy = (bi[3].min(bj[3]) - bi[1].max(bj[1])).max(0.0);
    let inter = ix * iy;
    let (ai, aj) = (wi * hi, wj * hj);
    let clamp = |v: f64| v.clamp(-CLAMP, CLAMP);
    let values = [
        clamp((cxj - cxi) / wi),
        clamp((cyj - cyi) / hi),
        (wj / wi).ln(),
        (hj / hi).ln(),
        inter / (ai + aj - inter),
        inter / ai,
        inter / aj,
        clamp((bi[0].max(bj[0]) - bi[2].min(bj[2])) / ((wi + wj) / 2.0)),
        clamp((bi[1].max(bj[1]) - bi[3].min(bj[3])) / ((hi + hj) / 2.0)),
    ];
    for (o, v) in out.iter_mut().zip(values) {
        *o = v as f32;
    }
    if let Some(((si, ni), (sj, nj), overlap)) = depth {
        let (di, dj) = (si / ni, sj / nj);
        out[BOX_FEATURES] = (di - dj) as f32;
        if let Some((so, no)) = overlap {
            let dij = so / no;
            out[BOX_FEATURES + 1] = (dij - di) as f32;
            out[BOX_FEATURES + 2] = (dij - dj) as f32;
        }
    }
}

fn input_error(what: &str, reason: String) -> ModelError {
    ModelError::Input {
        what: what.into(),
        reason,
    }
}

/// The pair features `(L·B, N, N, kind.dim())` of `inputs` (row i, column j: the ordered
/// pair "query i, query j", the head's orientation). The diagonal holds the features of a
/// box with itself; the head's loss ignores it.
pub fn pair_features(kind: PairFeatures, inputs: &PairInputs, device: &Device) -> Result<Tensor> {
    let dims = inputs.boxes.dims();
    let [l, b, n, 4] = *dims else {
        return Err(input_error(
            "pair boxes",
            format!("expected (L, B, N, 4), got shape {dims:?}"),
        ));
    };
    let p = kind.dim();
    let boxes = inputs
        .boxes
        .detach()
        .to_dtype(DType::F32)?
        .flatten_all()?
        .to_vec1::<f32>()?;
    let tables = match (kind.uses_depth(), inputs.depth) {
        (false, _) => None,
        (true, None) => {
            return Err(input_error(
                "pair depth",
                "the boxes_depth pair features need the depth plane of each image".into(),
            ))
        }
        (true, Some(depth)) => {
            let dd = depth.dims();
            let [db, s, s2] = *dd else {
                return Err(input_error(
                    "pair depth",
                    format!("expected (B, S, S), got shape {dd:?}"),
                ));
            };
            if db != b || s != s2 || s == 0 {
                return Err(input_error(
                    "pair depth",
                    format!("expected ({b}, S, S) with S > 0, got shape {dd:?}"),
                ));
            }
            let values = depth
                .detach()
                .to_dtype(DType::F32)?
                .flatten_all()?
                .to_vec1::<f32>()?;
            Some(
                values
                    .chunks_exact(s * s)
                    .map(|plane| SummedArea::new(plane, s))
                    .collect::<Vec<_>>(),
            )
        }
    };
    let mut out = vec![0f32; l * b * n * n * p];
    for lb in 0..l * b {
        let table = tables.as_ref().map(|t| &t[lb % b]);
        let rects: Vec<[f64; 4]> = (0..n)
            .map(|q| xyxy(&boxes[(lb * n + q) * 4..(lb * n + q + 1) * 4]))
            .collect();
        let sums: Vec<(f64, f64)> = match table {
            Some(t) => rects.iter().map(|&r| t.sum(r)).collect(),
            None => Vec::new(),
        };
        for i in 0..n {
            for j in 0..n {
                let depth = table.map(|t| {
                    let (ri, rj) = (rects[i], rects[j]);
                    let inter = [
                        ri[0].max(rj[0]),
                        ri[1].max(rj[1]),
                        ri[2].min(rj[2]),
                        ri[3].min(rj[3]),
                    ];
                    let overlap =
                        (inter[2] > inter[0] && inter[3] > inter[1]).then(|| t.sum(inter));
                    (sums[i], sums[j], overlap)
                });
                let at = ((lb * n + i) * n + j) * p;
                pair(rects[i], rects[j], depth, &mut out[at..at + p]);
            }
        }
    }
    Ok(Tensor::from_vec(out, (l * b, n, n, p), device)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f32, b: f64) -> bool {
        (f64::from(a) - b).abs() < 1e-5
    }

    #[test]
    fn hand_computed_pair() {
        // Box i: centre (0.3, 0.5), 0.2 × 0.4 → [0.2, 0.3, 0.4, 0.7], area 0.08.
        // Box j: centre (0.4, 0.5), 0.2 × 0.2 → [0.3, 0.4, 0.5, 0.6], area 0.04.
        // Intersection [0.3, 0.4, 0.4, 0.6]: 0.1 × 0.2 = 0.02; union 0.10.
        let boxes = Tensor::new(
            &[[[[0.3f32, 0.5, 0.2, 0.4], [0.4, 0.5, 0.2, 0.2]]]],
            &Device::Cpu,
        )
        .unwrap();
        let f = pair_features(
            PairFeatures::Boxes,
            &PairInputs {
                boxes: &boxes,
                depth: None,
            },
            &Device::Cpu,
        )
        .unwrap();
        assert_eq!(f.dims(), &[1, 2, 2, BOX_FEATURES]);
        let ij = f.get(0).unwrap().get(0).unwrap().get(1).unwrap();
        let ij = ij.to_vec1::<f32>().unwrap();
        let want = [
            0.1 / 0.2,
            0.0,
            (0.2f64 / 0.2).ln(),
            (0.2f64 / 0.4).ln(),
            0.02 / 0.10,
            0.02 / 0.08,
            0.02 / 0.04,
            (0.3 - 0.4) / 0.2,
            (0.4 - 0.6) / 0.3,
        ];
        for (k, (&a, b)) in ij.iter().zip(want).enumerate() {
            assert!(close(a, b), "feature {k}: {a} vs {b}");
        }
        // The reversed pair swaps the roles.
        let ji = f.get(0).unwrap().get(1).unwrap().get(0).unwrap();
        let ji = ji.to_vec1::<f32>().unwrap();
        assert!(close(ji[0], -0.1 / 0.2));
        assert!(close(ji[3], (0.4f64 / 0.2).ln()));
        assert!(close(ji[5], 0.5) && close(ji[6], 0.25));
    }

    #[test]
    fn depth_means_over_boxes_and_their_overlap() {
        // A 4 × 4 plane: the left half at 0, the right half at 1, the top-right pixel 5.
        let mut plane = [0f32; 16];
        for y in 0..4 {
            plane[y * 4 + 2] = 1.0;
            plane[y * 4 + 3] = 1.0;
        }
        plane[3] = 5.0;
        let depth = Tensor::from_slice(&plane, (1, 4, 4), &Device::Cpu).unwrap();
        // Box i covers the whole image: mean (8·0 + 7·1 + 5) / 16 = 0.75.
        // Box j covers the right half: mean (7 + 5) / 8 = 1.5; overlap = box j.
        // Box k covers the left column only: no overlap with j.
        let boxes = Tensor::new(
            &[[[
                [0.5f32, 0.5, 1.0, 1.0],
                [0.75, 0.5, 0.5, 1.0],
                [0.125, 0.5, 0.25, 1.0],
            ]]],
            &Device::Cpu,
        )
        .unwrap();
        let f = pair_features(
            PairFeatures::BoxesDepth,
            &PairInputs {
                boxes: &boxes,
                depth: Some(&depth),
            },
            &Device::Cpu,
        )
        .unwrap();
        assert_eq!(f.dims(), &[1, 3, 3, BOX_FEATURES + DEPTH_FEATURES]);
        let at = |i: usize, j: usize| {
            f.get(0)
                .unwrap()
                .get(i)
                .unwrap()
                .get(j)
                .unwrap()
                .to_vec1::<f32>()
                .unwrap()[BOX_FEATURES..]
                .to_vec()
        };
        let ij = at(0, 1);
        let want = [0.75 - 1.5, 1.5 - 0.75, 0.0];
        for (k, (&a, b)) in ij.iter().zip(want).enumerate() {
            assert!(close(a, b), "depth feature {k}: {a} vs {b} ({ij:?})");
        }
        let jk = at(1, 2);
        assert!(
            close(jk[0], 1.5) && jk[1..].iter().all(|&v| v == 0.0),
            "{jk:?}"
        );
    }

    #[test]
    fn bad_inputs_are_named() {
        let boxes = Tensor::zeros((1, 1, 2, 4), DType::F32, &Device::Cpu).unwrap();
        let no_depth = PairInputs {
            boxes: &boxes,
            depth: None,
        };
        let err = pair_features(PairFeatures::BoxesDepth, &no_depth, &Device::Cpu).unwrap_err();
        assert!(err.to_string().contains("depth"), "{err}");
        let flat = Tensor::zeros((2, 4), DType::F32, &Device::Cpu).unwrap();
        let err = pair_features(
            PairFeatures::Boxes,
            &PairInputs {
                boxes: &flat,
                depth: None,
            },
            &Device::Cpu,
        )
        .unwrap_err();
        assert!(err.to_string().contains("pair boxes"), "{err}");
        let wrong = Tensor::zeros((3, 4, 4), DType::F32, &Device::Cpu).unwrap();
        let err = pair_features(
            PairFeatures::BoxesDepth,
            &PairInputs {
                boxes: &boxes,
                depth: Some(&wrong),
            },
            &Device::Cpu,
        )
        .unwrap_err();
        assert!(err.to_string().contains("(1, S, S)"), "{err}");
        // Degenerate boxes give finite features.
        let f = pair_features(PairFeatures::Boxes, &no_depth, &Device::Cpu).unwrap();
        let v = f.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert!(v.iter().all(|x| x.is_finite()), "{v:?}");
    }
}
