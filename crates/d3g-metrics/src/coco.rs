//! COCO box mAP exactly as pycocotools `COCOeval` computes it (bbox, area range "all",
//! maxDets 100), which is what torchmetrics' `MeanAveragePrecision` reports as `map`,
//! `map_50` and `map_75`.
//!
//! Per image and category ([`evaluate_image`]): detections sorted by score (stable), cut to
//! 100, each greedily takes the unmatched GT of highest IoU ≥ t (ties: the last GT). Over
//! the dataset ([`interpolated_ap`]): detections pooled and sorted by score (stable, image
//! order), `recall = cumTP / npig`, `precision = cumTP / (cumTP + cumFP + 2.2e−16)`, the
//! precision envelope read at the first index reaching each recall threshold r (0 where
//! recall never reaches r):
//!
//! `AP(t, c) = (1/|R|) Σ_{r ∈ R} envelope(first i: recall_i ≥ r)`,
//! `mAP = mean over t and over categories with GT of AP(t, c)`.
//!
//! The `d3g` protocol uses torchmetrics' float32 thresholds ([`TORCHMETRICS_IOU_THRESHOLDS`],
//! [`TORCHMETRICS_REC_THRESHOLDS`]) and rounds boxes and scores through f32 as its tensors
//! do; `clean` uses pycocotools' own float64 `np.linspace` thresholds and the f64 inputs.

use crate::boxes::{iou_coco, Box4};
use crate::by_label::ByLabel;

/// Largest number of detections per image and category (`maxDets[-1]`).
pub const MAX_DETS: usize = 100;

/// IoU thresholds of torchmetrics 1.9 (`torch.linspace(0.5, 0.95, 10)` in float32, handed to
/// pycocotools as float64). Values from `coco_thresholds.json`.
pub const TORCHMETRICS_IOU_THRESHOLDS: [f64; 10] = [
    0.5,
    0.550000011920929,
    0.6000000238418579,
    0.6499999761581421,
    0.699999988079071,
    0.75,
    0.800000011920929,
    0.8500000238418579,
    0.8999999761581421,
    0.949999988079071,
];

/// Recall thresholds of torchmetrics 1.9 (`torch.linspace(0, 1, 101)` in float32).
pub const TORCHMETRICS_REC_THRESHOLDS: [f64; 101] = [
    0.0,
    0.009999999776482582,
    0.019999999552965164,
    0.029999999329447746,
    0.03999999910593033,
    0.04999999701976776,
    0.05999999865889549,
    0.07000000029802322,
    0.07999999821186066,
    0.08999999612569809,
    0.09999999403953552,
    0.10999999940395355,
    0.11999999731779099,
    0.12999999523162842,
    0.14000000059604645,
    0.14999999105930328,
    0.1599999964237213,
    0.17000000178813934,
    0.17999999225139618,
    0.1899999976158142,
    0.19999998807907104,
    0.20999999344348907,
    0.2199999988079071,
    0.22999998927116394,
    0.23999999463558197,
    0.25,
    0.25999999046325684,
    0.26999998092651367,
    0.2800000011920929,
    0.28999999165534973,
    0.29999998211860657,
    0.3100000023841858,
    0.3199999928474426,
    0.32999998331069946,
    0.3400000035762787,
    0.3499999940395355,
    0.35999998450279236,
    0.3700000047683716,
    0.3799999952316284,
    0.38999998569488525,
    0.3999999761581421,
    0.4099999964237213,
    0.41999998688697815,
    0.429999977350235,
    0.4399999976158142,
    0.44999998807907104,
    0.4599999785423279,
    0.4699999988079071,
    0.47999998927116394,
    0.4899999797344208,
    0.5,
    0.5099999904632568,
    0.5199999809265137,
    0.5300000309944153,
    0.5400000214576721,
    0.550000011920929,
    0.5600000023841858,
    0.5699999928474426,
    0.5799999833106995,
    0.5900000333786011,
    0.6000000238418579,
    0.6100000143051147,
    0.6200000047683716,
    0.6299999952316284,
    0.6399999856948853,
    0.6500000357627869,
    0.6600000262260437,
    0.6700000166893005,
    0.6800000071525574,
    0.6899999976158142,
    0.699999988079071,
    0.7099999785423279,
    0.7200000286102295,
    0.7300000190734863,
    0.7400000095367432,
    0.75,
    0.7599999904632568,
    0.7699999809265137,
    0.7800000309944153,
    0.7900000214576721,
    0.800000011920929,
    0.8100000023841858,
    0.8199999928474426,
    0.8299999833106995,
    0.8400000333786011,
    0.8500000238418579,
    0.8600000143051147,
    0.8700000047683716,
    0.8799999952316284,
    0.8899999856948853,
    0.8999999761581421,
    0.9100000262260437,
    0.9200000166893005,
    0.9300000071525574,
    0.9399999976158142,
    0.949999988079071,
    0.9599999785423279,
    0.9700000286102295,
    0.9800000190734863,
    0.9900000095367432,
    1.0,
];

/// The IoU and recall thresholds of one COCO evaluation.
#[derive(Clone, Debug, PartialEq)]
pub struct CocoThresholds {
    /// IoU thresholds (10 of them; index 0 is 0.5, index 5 is 0.75).
    pub iou: Vec<f64>,
    /// Recall thresholds (101 of them).
    pub rec: Vec<f64>,
}

impl CocoThresholds {
    /// torchmetrics' float32 thresholds (the `d3g` protocol).
    pub fn torchmetrics() -> Self {
        Self {
            iou: TORCHMETRICS_IOU_THRESHOLDS.to_vec(),
            rec: TORCHMETRICS_REC_THRESHOLDS.to_vec(),
        }
    }

    /// pycocotools' defaults, `np.linspace(.5, 0.95, 10)` and `np.linspace(0, 1, 101)` in
    /// float64 (the `clean` protocol).
    pub fn pycocotools() -> Self {
        Self {
            iou: numpy_linspace(0.5, 0.95, 10),
            rec: numpy_linspace(0.0, 1.0, 101),
        }
    }
}

/// `numpy.linspace(start, stop, num)` in float64, bit for bit: `start + i·((stop − start) /
/// (num − 1))`, the last value set to `stop`.
pub fn numpy_linspace(start: f64, stop: f64, num: usize) -> Vec<f64> {
    let div = num.saturating_sub(1).max(1) as f64;
    let step = (stop - start) / div;
    let mut v: Vec<f64> = (0..num).map(|i| i as f64 * step + start).collect();
    if num > 1 {
        v[num - 1] = stop;
    }
    v
}

/// One detection after per-image matching: its score and, bit t, whether it is a true
/// positive at IoU threshold t.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MatchedDet {
    /// Detection score (as pycocotools sees it).
    pub score: f64,
    /// Bit t set: matched a GT at `iou[t]`.
    pub tp: u16,
}

/// The evaluation of one category in one image.
#[derive(Clone, Debug, PartialEq)]
pub struct CategoryEval {
    /// The category.
    pub label: u32,
    /// Number of GT boxes of this category in the image.
    pub npig: usize,
    /// Its detections in score order (stable), at most [`MAX_DETS`].
    pub dets: Vec<MatchedDet>,
}

/// pycocotools `evaluateImg` for every category of one image (area range "all").
///
/// Boxes come as `[x1, y1, x2, y2]` and are converted to `xywh`; with `f32_inputs` the
/// boxes and scores are first rounded to f32 and `w = x2 − x1` is taken in f32, as
/// torchmetrics' tensors do. Categories are returned in ascending label order. At most 16
/// IoU thresholds.
pub fn evaluate_image(
    gt_boxes: &[Box4],
    gt_labels: &[u32],
    det_boxes: &[Box4],
    det_labels: &[u32],
    det_scores: &[f64],
    iou_thrs: &[f64],
    f32_inputs: bool,
) -> Vec<CategoryEval> {
    let mut by_label = ByLabel::default();
    by_label.fill(gt_labels, det_labels);
    let mut out = ImageCoco::default();
    let image = ImageDets {
        gt_boxes,
        gt_labels,
        det_boxes,
        det_labels,
        det_scores,
    };
    evaluate_image_into(
        &image,
        &by_label,
        iou_thrs,
        f32_inputs,
        &mut CocoScratch::default(),
        &mut out,
    );
    out.categories
        .iter()
        .map(|c| CategoryEval {
            label: c.label,
            npig: c.npig,
            dets: out.dets[c.dets.clone()].to_vec(),
        })
        .collect()
}

/// The GT objects and the detections of one image, as the per-class metrics read them.
#[derive(Clone, Copy, Debug)]
pub(crate) struct ImageDets<'a> {
    pub(crate) gt_boxes: &'a [Box4],
    pub(crate) gt_labels: &'a [u32],
    pub(crate) det_boxes: &'a [Box4],
    pub(crate) det_labels: &'a [u32],
    pub(crate) det_scores: &'a [f64],
}

/// One category of [`ImageCoco`]: its label, GT count and detections.
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct CategoryRange {
    pub(crate) label: u32,
    pub(crate) npig: usize,
    /// Its detections in [`ImageCoco::dets`].
    pub(crate) dets: std::ops::Range<usize>,
}

/// [`evaluate_image`]'s result, flat: the categories in ascending label order, and the
/// detections of all of them one category after the other.
#[derive(Clone, Debug, Default)]
pub(crate) struct ImageCoco {
    pub(crate) categories: Vec<CategoryRange>,
    pub(crate) dets: Vec<MatchedDet>,
}

/// Buffers of [`evaluate_image_into`], kept from one image to the next.
#[derive(Debug, Default)]
pub(crate) struct CocoScratch {
    gt: Vec<Box4>,
    dets: Vec<(Box4, f64)>,
    ious: Vec<f64>,
    row_max: Vec<f64>,
    taken: Vec<bool>,
}

/// [`evaluate_image`] into `out` (cleared first), with the image's indices by label.
pub(crate) fn evaluate_image_into(
    image: &ImageDets<'_>,
    by_label: &ByLabel,
    iou_thrs: &[f64],
    f32_inputs: bool,
    scratch: &mut CocoScratch,
    out: &mut ImageCoco,
) {
    let xywh = |b: &Box4| -> Box4 {
        if f32_inputs {
            let f = crate::boxes::to_f32(b);
            [
                f[0] as f64,
                f[1] as f64,
                (f[2] - f[0]) as f64,
                (f[3] - f[1]) as f64,
            ]
        } else {
            [b[0], b[1], b[2] - b[0], b[3] - b[1]]
        }
    };
    let score = |s: f64| if f32_inputs { s as f32 as f64 } else { s };
    out.categories.clear();
    out.dets.clear();
    let CocoScratch {
        gt,
        dets,
        ious,
        row_max,
        taken,
    } = scratch;
    by_label.for_each(image.gt_labels, image.det_labels, |label, g_idx, d_idx| {
        gt.clear();
        gt.extend(g_idx.iter().map(|&g| xywh(&image.gt_boxes[g as usize])));
        dets.clear();
        dets.extend(d_idx.iter().map(|&d| {
            (
                xywh(&image.det_boxes[d as usize]),
                score(image.det_scores[d as usize]),
            )
        }));
        // np.argsort(-score, kind="mergesort"): stable, descending.
        dets.sort_by(|a, b| b.1.total_cmp(&a.1));
        dets.truncate(MAX_DETS);
        let start = out.dets.len();
        match_dets(gt, dets, iou_thrs, ious, row_max, taken, &mut out.dets);
        out.categories.push(CategoryRange {
            label,
            npig: gt.len(),
            dets: start..out.dets.len(),
        });
    });
}

/// Greedy matching of score-sorted detections to GT at each threshold: a detection takes
/// the unmatched GT with the highest IoU ≥ min(t, 1 − 1e−10); equal IoUs go to the later
/// GT. Appends the detections to `out`; `ious`, `row_max` and `taken` are scratch space.
fn match_dets(
    gt: &[Box4],
    dets: &[(Box4, f64)],
    iou_thrs: &[f64],
    ious: &mut Vec<f64>,
    row_max: &mut Vec<f64>,
    taken: &mut Vec<bool>,
    out: &mut Vec<MatchedDet>,
) {
    ious.clear();
    ious.extend(
        dets.iter()
            .flat_map(|(d, _)| gt.iter().map(move |g| iou_coco(d, g))),
    );
    let start = out.len();
    out.extend(dets.iter().map(|(_, s)| MatchedDet { score: *s, tp: 0 }));
    let out = &mut out[start..];
    taken.clear();
    taken.resize(gt.len(), false);
    // The highest IoU of each detection (NaN if any is NaN): a detection whose highest IoU
    // is below a threshold takes no GT there.
    row_max.clear();
    row_max.extend(ious.chunks_exact(gt.len().max(1)).map(|row| {
        row.iter().fold(
            f64::NEG_INFINITY,
            |m, &v| {
                if m.is_nan() || v < m {
                    m
                } else {
                    v
                }
            },
        )
    }));
    // The highest IoU of all (NaN if any is NaN): no detection matches at a threshold
    // above it.
    let top = row_max.iter().fold(
        f64::NEG_INFINITY,
        |m, &v| {
            if m.is_nan() || v < m {
                m
            } else {
                v
            }
        },
    );
    for (t, thr) in iou_thrs.iter().enumerate().take(16) {
        let threshold = thr.min(1.0 - 1e-10);
        if top < threshold {
            continue;
        }
        taken.iter_mut().for_each(|x| *x = false);
        for (d, row) in ious
            .chunks_exact(gt.len().max(1))
            .take(dets.len())
            .enumerate()
        {
            if row_max[d] < threshold {
                continue;
            }
            let mut best = threshold;
            let mut m = None;
            for (g, &v) in row.iter().enumerate() {
                if taken[g] || v < best {
                    continue;
                }
                best = v;
                m = Some(g);
            }
            if let Some(g) = m {
                taken[g] = true;
                out[d].tp |= 1 << t;
            }
        }
    }
}

/// 101-point interpolated AP of one (threshold, category), as pycocotools `accumulate`:
/// `tp` holds the TP flag of every pooled detection in ranked order, `npig` the number of
/// GT. Returns `None` when `npig == 0` (pycocotools' −1). The mean of
/// [`interpolated_precision`].
pub fn interpolated_ap(
    tp: impl IntoIterator<Item = bool>,
    npig: usize,
    rec_thrs: &[f64],
) -> Option<f64> {
    interpolated_precision(tp, npig, rec_thrs).map(|p| mean_precision(&p))
}

/// The interpolated precision of one (threshold, category) at each recall threshold:
/// pycocotools' `precision[t, :, k, 0, -1]`, the precision envelope read at the first
/// index whose recall reaches the threshold, 0 where recall never reaches it. Arguments as
/// [`interpolated_ap`]; `None` when `npig == 0` (pycocotools' −1 row).
///
/// With `recall_i = cumTP_i / npig` and `precision_i = cumTP_i / (cumFP_i + cumTP_i + ε)`
/// after detection i, the envelope at i is `max_{j ≥ i} precision_j`. A false positive
/// lowers the precision and keeps the recall, so that maximum is reached at i or at a
/// true positive after i; recall changes only at true positives. Both are therefore
/// computed at the true positives alone, with the same floating-point operations.
pub fn interpolated_precision(
    tp: impl IntoIterator<Item = bool>,
    npig: usize,
    rec_thrs: &[f64],
) -> Option<Vec<f64>> {
    if npig == 0 {
        return None;
    }
    // Positions of the true positives; the k-th (from 1) has cumTP = k.
    let mut n = 0usize;
    let mut tps: Vec<u32> = Vec::new();
    for (i, is_tp) in tp.into_iter().enumerate() {
        if is_tp {
            tps.push(i as u32);
        }
        n = i + 1;
    }
    Some(precision_at_positions(&tps, n, npig, rec_thrs))
}

/// [`interpolated_precision`] of a ranked list of `n` detections whose true positives are
/// at `tps` (ascending), with `npig > 0`.
fn precision_at_positions(tps: &[u32], n: usize, npig: usize, rec_thrs: &[f64]) -> Vec<f64> {
    // envelope[k]: the envelope at the k-th true positive (0-based).
    let mut envelope = vec![0.0f64; tps.len()];
    for k in (0..tps.len()).rev() {
        let ctp = (k + 1) as f64;
        let cfp = (tps[k] as usize - k) as f64;
        let p = ctp / (cfp + ctp + f64::EPSILON);
        envelope[k] = match envelope.get(k + 1) {
            Some(&later) if later > p => later,
            _ => p,
        };
    }
    let recall = |k: usize| k as f64 / npig as f64;
    // The precision read at cumTP level `lo`.
    let read = |lo: usize| match lo {
        // Level 0 (before any true positive) starts at detection 0, whose precision is 0:
        // the envelope there is that of the first true positive, if any.
        _ if n == 0 || lo > tps.len() => 0.0,
        0 => envelope.first().copied().unwrap_or(0.0),
        k => envelope[k - 1],
    };
    // The first cumTP level whose recall is not below r (levels are non-decreasing in
    // recall); its first detection is where r is read.
    let first_level = |r: f64, mut lo: usize| {
        let mut hi = tps.len() + 1;
        while lo < hi {
            let mid = (lo + hi) / 2;
            if recall(mid) < r {
                lo = mid + 1;
            } else {
                hi = mid;
            }
        }
        lo
    };
    if rec_thrs.windows(2).all(|w| w[0] <= w[1]) {
        // Ascending thresholds (as both libraries' are) reach ascending levels: each
        // search starts where the one before ended.
        let mut lo = 0;
        return rec_thrs
            .iter()
            .map(|&r| {
                lo = first_level(r, lo);
                read(lo)
            })
            .collect();
    }
    rec_thrs.iter().map(|&r| read(first_level(r, 0))).collect()
}

/// [`interpolated_precision`] at every IoU threshold at once: `flags` holds the TP mask of
/// every pooled detection in ranked order (bit t: a TP at threshold t, as
/// [`MatchedDet::tp`]); row t of the result is `interpolated_precision` of bit t, for t
/// in `0..thresholds` (at most 16). `None` when `npig == 0`.
pub(crate) fn precision_by_threshold(
    flags: &[u16],
    thresholds: usize,
    npig: usize,
    rec_thrs: &[f64],
) -> Option<Vec<Vec<f64>>> {
    if npig == 0 {
        return None;
    }
    let thresholds = thresholds.min(16);
    let mut tps: Vec<Vec<u32>> = vec![Vec::new(); thresholds];
    for (i, &mask) in flags.iter().enumerate() {
        let mut m = mask & ((1u32 << thresholds) - 1) as u16;
        while m != 0 {
            tps[m.trailing_zeros() as usize].push(i as u32);
            m &= m - 1;
        }
    }
    Some(
        tps.iter()
            .map(|t| precision_at_positions(t, flags.len(), npig, rec_thrs))
            .collect(),
    )
}

/// The AP of one row of [`interpolated_precision`]: its mean (summed in order).
pub fn mean_precision(precision: &[f64]) -> f64 {
    precision.iter().sum::<f64>() / precision.len() as f64
}

/// The mean over categories of their [`interpolated_precision`] rows at one threshold,
/// threshold by threshold: the points `(rec_thrs[k], mean_c precision[c][k])` of the
/// dataset's interpolated precision–recall curve, whose mean precision is the mean AP over
/// the categories (up to rounding). Rows of categories without GT are left out before the
/// call; no rows give an empty curve.
pub fn mean_curve(rows: &[&[f64]], rec_thrs: &[f64]) -> Vec<(f64, f64)> {
    if rows.is_empty() {
        return Vec::new();
    }
    rec_thrs
        .iter()
        .enumerate()
        .map(|(k, &r)| {
            let sum: f64 = rows.iter().map(|row| row[k]).sum();
            (r, sum / rows.len() as f64)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hard_coded_thresholds_are_float32_linspace() {
        // torch.linspace in float32 computes start + i·step in f32 for the first half and
        // stop − (n−1−i)·step for the second; the rounding to f32 of the decimal values
        // gives the same numbers, which is what we check here.
        for (i, t) in TORCHMETRICS_IOU_THRESHOLDS.iter().enumerate() {
            assert_eq!(*t, (0.5 + 0.05 * i as f64) as f32 as f64, "iou {i}");
        }
        for (i, r) in TORCHMETRICS_REC_THRESHOLDS.iter().enumerate() {
            assert!((r - i as f64 / 100.0).abs() < 1e-7, "rec {i}");
        }
        let above = TORCHMETRICS_IOU_THRESHOLDS
            .iter()
            .filter(|t| **t > 0.05 * ((**t * 20.0).round()))
            .count();
        assert_eq!(above, 4, "0.55, 0.60, 0.80 and 0.85 lie above the decimal");
        assert_eq!(numpy_linspace(0.5, 0.95, 10)[9], 0.95);
        assert_eq!(numpy_linspace(0.0, 1.0, 101)[1], 0.01);
    }

    #[test]
    fn interpolated_ap_by_hand() {
        let rec = numpy_linspace(0.0, 1.0, 101);
        // TP, FP, TP with 2 GT: points (0.5, 1), (0.5, 0.5), (1, 2/3); envelope 1 up to
        // recall 0.5 (51 thresholds), 2/3 above (50 thresholds).
        let ap = interpolated_ap([true, false, true], 2, &rec).unwrap();
        let want = (51.0 + 50.0 * (2.0 / (3.0 + f64::EPSILON))) / 101.0;
        assert!((ap - want).abs() < 1e-15, "{ap} vs {want}");
        assert_eq!(interpolated_ap([false], 1, &rec), Some(0.0));
        assert_eq!(interpolated_ap([], 1, &rec), Some(0.0));
        assert_eq!(interpolated_ap([true], 0, &rec), None);
    }

    /// pycocotools' `accumulate` written out: recall and precision after every
    /// detection, the envelope from the right, a search per recall threshold.
    fn interpolated_precision_reference(tp: &[bool], npig: usize, rec_thrs: &[f64]) -> Vec<f64> {
        let (mut ctp, mut cfp) = (0.0f64, 0.0f64);
        let mut rc = Vec::new();
        let mut pr = Vec::new();
        for &is_tp in tp {
            if is_tp {
                ctp += 1.0;
            } else {
                cfp += 1.0;
            }
            rc.push(ctp / npig as f64);
            pr.push(ctp / (cfp + ctp + f64::EPSILON));
        }
        for i in (1..pr.len()).rev() {
            if pr[i] > pr[i - 1] {
                pr[i - 1] = pr[i];
            }
        }
        rec_thrs
            .iter()
            .map(|&r| {
                let i = rc.partition_point(|&x| x < r);
                pr.get(i).copied().unwrap_or(0.0)
            })
            .collect()
    }

    #[test]
    fn interpolated_precision_equals_the_reference_loop() {
        // A small LCG: seeded, no dependency.
        let mut next = crate::testutil::lcg(0x2545_f491_4f6c_dd1d);
        let mut thresholds = numpy_linspace(0.0, 1.0, 101);
        thresholds.extend(TORCHMETRICS_REC_THRESHOLDS);
        thresholds.extend([-0.5, 1.5, f64::NAN, f64::INFINITY, -0.0]);
        let mut sorted: Vec<f64> = thresholds.iter().copied().filter(|t| !t.is_nan()).collect();
        sorted.sort_by(f64::total_cmp);
        for case in 0..2000 {
            let n = next(60) as usize;
            let density = next(5);
            let tp: Vec<bool> = (0..n).map(|_| next(4) < density).collect();
            let npig = 1 + next(if case % 2 == 0 { 10 } else { 80 }) as usize;
            let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            // Unsorted thresholds, and sorted ones (read by one sweep).
            for thresholds in [&thresholds[..], &thresholds[..101], &sorted] {
                let got = interpolated_precision(tp.iter().copied(), npig, thresholds).unwrap();
                let want = interpolated_precision_reference(&tp, npig, thresholds);
                assert_eq!(bits(&got), bits(&want), "case {case}: {tp:?}, npig {npig}");
            }
        }
    }

    #[test]
    fn precision_by_threshold_is_interpolated_precision_of_each_bit() {
        let mut next = crate::testutil::lcg(0x51ce_d00d_0000_0001);
        let rec = numpy_linspace(0.0, 1.0, 101);
        for case in 0..500 {
            // Masks as matching makes them: a TP at threshold t is one at every lower t.
            let flags: Vec<u16> = (0..next(60))
                .map(|_| match next(3) {
                    0 => 0,
                    _ => ((1u32 << next(11)) - 1) as u16,
                })
                .collect();
            let npig = next(12) as usize;
            let thresholds = 1 + next(10) as usize;
            let got = precision_by_threshold(&flags, thresholds, npig, &rec);
            let want: Option<Vec<Vec<f64>>> = (0..thresholds)
                .map(|t| interpolated_precision(flags.iter().map(|m| m >> t & 1 == 1), npig, &rec))
                .collect();
            assert_eq!(format!("{got:?}"), format!("{want:?}"), "case {case}");
        }
    }

    #[test]
    fn interpolated_precision_by_hand() {
        let rec = numpy_linspace(0.0, 1.0, 101);
        // TP, FP, TP, FP with 2 GT: precision 1 up to recall 0.5, then 2/3 (the envelope of
        // 2/3 and 1/2) up to recall 1.
        let p = interpolated_precision([true, false, true, false], 2, &rec).unwrap();
        assert_eq!(p.len(), 101);
        assert!(p[..51].iter().all(|&v| v == 1.0 / (1.0 + f64::EPSILON)));
        assert!(p[51..].iter().all(|&v| v == 2.0 / (3.0 + f64::EPSILON)));
        let ap = interpolated_ap([true, false, true, false], 2, &rec).unwrap();
        assert_eq!(ap, mean_precision(&p));
        // Recall that stops at 0.5: 0 above it.
        let p = interpolated_precision([true, false], 2, &rec).unwrap();
        assert!(p[51..].iter().all(|&v| v == 0.0));
        assert_eq!(interpolated_precision([true], 0, &rec), None);
        let curve = mean_curve(&[&[1.0, 0.5], &[0.0, 0.5]], &[0.0, 1.0]);
        assert_eq!(curve, vec![(0.0, 0.5), (1.0, 0.5)]);
        assert!(mean_curve(&[], &rec).is_empty());
    }

    #[test]
    fn matching_prefers_the_last_of_equal_ious_and_caps_at_100() {
        let gt = [[0.0, 0.0, 10.0, 10.0], [0.0, 0.0, 10.0, 10.0]];
        let dets = vec![[0.0, 0.0, 10.0, 10.0]; 150];
        let labels = vec![7; 150];
        let scores: Vec<f64> = (0..150).map(|i| 1.0 - i as f64 / 1000.0).collect();
        let thr = CocoThresholds::torchmetrics();
        let ev = evaluate_image(&gt, &[7, 7], &dets, &labels, &scores, &thr.iou, false);
        assert_eq!(ev.len(), 1);
        assert_eq!(ev[0].dets.len(), MAX_DETS);
        assert_eq!(ev[0].dets[0].tp, 0x3ff);
        assert_eq!(ev[0].dets[1].tp, 0x3ff);
        assert_eq!(ev[0].dets[2].tp, 0);
    }

    #[test]
    fn float32_threshold_at_iou_060() {
        // Spec 7.7: IoU exactly 0.60 passes t = 0.5 and 0.55000001 only.
        let thr = CocoThresholds::torchmetrics();
        let ev = evaluate_image(
            &[[0.0, 0.0, 100.0, 100.0]],
            &[0],
            &[[0.0, 0.0, 100.0, 60.0]],
            &[0],
            &[0.9],
            &thr.iou,
            true,
        );
        assert_eq!(ev[0].dets[0].tp, 0b11);
        let thr = CocoThresholds::pycocotools();
        let ev = evaluate_image(
            &[[0.0, 0.0, 100.0, 100.0]],
            &[0],
            &[[0.0, 0.0, 100.0, 60.0]],
            &[0],
            &[0.9],
            &thr.iou,
            false,
        );
        assert_eq!(ev[0].dets[0].tp, 0b111);
    }
}
