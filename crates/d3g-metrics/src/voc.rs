//! PascalVOC mAP@0.5 as the VMRN reference (`datasets/voc_eval.py`) computes it. D3G itself
//! reports no VOC number; this is for comparison with VMRN-era papers.
//!
//! IoU with the +1 pixel convention ([`iou_voc`]); a detection (taken in score order) is a
//! TP when its argmax-IoU GT of the same class has IoU **> 0.5** and is not yet taken,
//! otherwise an FP (no fallback to the next-best GT). `recall = cumTP / npos`,
//! `precision = cumTP / max(cumTP + cumFP, ε)`; per-class AP by [`ap_voc07`] (11-point, the
//! `vmrd` default) or [`ap_all_point`] (VOC2010+); mAP = mean over classes with GT.

use crate::boxes::{iou_voc, Box4};

/// VOC match threshold (strict).
pub const VOC_IOU: f64 = 0.5;

/// The TP flags of one image's detections of `label`, in stable descending score order,
/// with their scores.
pub fn match_image_class(
    gt_boxes: &[Box4],
    gt_labels: &[u32],
    det_boxes: &[Box4],
    det_labels: &[u32],
    det_scores: &[f64],
    label: u32,
) -> Vec<(f64, bool)> {
    let gt: Vec<&Box4> = gt_boxes
        .iter()
        .zip(gt_labels)
        .filter(|(_, l)| **l == label)
        .map(|(b, _)| b)
        .collect();
    let mut dets: Vec<(&Box4, f64)> = det_boxes
        .iter()
        .zip(det_labels)
        .zip(det_scores)
        .filter(|((_, l), _)| **l == label)
        .map(|((b, _), s)| (b, *s))
        .collect();
    match_dets(&gt, &mut dets)
}

/// One label of an image for VOC: the label, its number of GT objects, and (score, TP) of
/// its detections in rank order.
pub(crate) type ImageClass = (u32, usize, Vec<(f64, bool)>);

/// [`match_image_class`] for every label of the image (GT or detection), in ascending
/// order.
pub(crate) fn match_image_classes(
    gt_boxes: &[Box4],
    gt_labels: &[u32],
    det_boxes: &[Box4],
    det_labels: &[u32],
    det_scores: &[f64],
) -> Vec<ImageClass> {
    let mut out = Vec::new();
    let mut gt: Vec<&Box4> = Vec::new();
    let mut dets: Vec<(&Box4, f64)> = Vec::new();
    crate::by_label::for_each_label(gt_labels, det_labels, |label, g_idx, d_idx| {
        gt.clear();
        gt.extend(g_idx.iter().map(|&g| &gt_boxes[g as usize]));
        dets.clear();
        dets.extend(
            d_idx
                .iter()
                .map(|&d| (&det_boxes[d as usize], det_scores[d as usize])),
        );
        out.push((label, gt.len(), match_dets(&gt, &mut dets)));
    });
    out
}

/// The matching of [`match_image_class`] on the GT boxes and detections of one label.
fn match_dets(gt: &[&Box4], dets: &mut [(&Box4, f64)]) -> Vec<(f64, bool)> {
    dets.sort_by(|a, b| b.1.total_cmp(&a.1));
    let mut taken = vec![false; gt.len()];
    dets.iter()
        .map(|(d, s)| {
            let mut best: Option<(usize, f64)> = None;
            for (j, g) in gt.iter().enumerate() {
                let v = iou_voc(d, g);
                if best.is_none_or(|(_, b)| v > b) {
                    best = Some((j, v));
                }
            }
            let tp = match best {
                Some((j, v)) if v > VOC_IOU && !taken[j] => {
                    taken[j] = true;
                    true
                }
                _ => false,
            };
            (*s, tp)
        })
        .collect()
}

/// Recall and precision after each ranked detection: `r_i = cumTP_i / npos`,
/// `p_i = cumTP_i / max(cumTP_i + cumFP_i, ε)`.
pub fn pr_points(tp: impl IntoIterator<Item = bool>, npos: usize) -> (Vec<f64>, Vec<f64>) {
    let tp = tp.into_iter();
    let (mut ctp, mut cfp) = (0.0f64, 0.0f64);
    let mut rec = Vec::with_capacity(tp.size_hint().0);
    let mut prec = Vec::with_capacity(tp.size_hint().0);
    for t in tp {
        if t {
            ctp += 1.0;
        } else {
            cfp += 1.0;
        }
        rec.push(ctp / npos as f64);
        prec.push(ctp / (ctp + cfp).max(f64::EPSILON));
    }
    (rec, prec)
}

/// VOC2007 11-point AP: `(1/11) Σ_{t ∈ {0, 0.1, …, 1}} max{p_i : r_i ≥ t}` (0 for an empty
/// set). `t` is `np.arange(0, 1.1, 0.1)`, i.e. `i·0.1`.
pub fn ap_voc07(rec: &[f64], prec: &[f64]) -> f64 {
    let n = rec.len().min(prec.len());
    let (rec, prec) = (&rec[..n], &prec[..n]);
    let monotone = rec.windows(2).all(|w| w[0] <= w[1]);
    if monotone && prec.iter().all(|p| p.to_bits() >> 63 == 0 && !p.is_nan()) {
        // Recall non-decreasing (as `pr_points` gives it) and precisions ≥ +0: the
        // precisions with r ≥ t are a suffix, so each maximum is a suffix maximum.
        let mut suffix_max = vec![0.0f64; n + 1];
        for i in (0..n).rev() {
            suffix_max[i] = if prec[i] > suffix_max[i + 1] {
                prec[i]
            } else {
                suffix_max[i + 1]
            };
        }
        return (0..11)
            .map(|i| {
                let t = i as f64 * 0.1;
                suffix_max[rec.partition_point(|&r| r < t)] / 11.0
            })
            .sum();
    }
    (0..11)
        .map(|i| {
            let t = i as f64 * 0.1;
            rec.iter()
                .zip(prec)
                .filter(|(r, _)| **r >= t)
                .map(|(_, p)| *p)
                .fold(0.0, f64::max)
                / 11.0
        })
        .sum()
}

/// All-point AP (VOC2010+, also D3G's `get_ap`): sentinels (0, 0) and (1, 0), precision made
/// non-increasing from the right, `AP = Σ (r_{i+1} − r_i)·p_{i+1}` over the points where
/// recall changes.
pub fn ap_all_point(rec: &[f64], prec: &[f64]) -> f64 {
    let mut mrec = Vec::with_capacity(rec.len() + 2);
    mrec.push(0.0);
    mrec.extend_from_slice(rec);
    mrec.push(1.0);
    let mut mpre = Vec::with_capacity(prec.len() + 2);
    mpre.push(0.0);
    mpre.extend_from_slice(prec);
    mpre.push(0.0);
    for i in (1..mpre.len()).rev() {
        mpre[i - 1] = mpre[i - 1].max(mpre[i]);
    }
    (0..mrec.len() - 1)
        .filter(|&i| mrec[i + 1] != mrec[i])
        .map(|i| (mrec[i + 1] - mrec[i]) * mpre[i + 1])
        .sum()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ap_by_hand() {
        // TP, FP, TP with npos 2: (0.5, 1), (0.5, 0.5), (1, 2/3).
        let (r, p) = pr_points([true, false, true], 2);
        assert_eq!(r, vec![0.5, 0.5, 1.0]);
        assert_eq!(ap_all_point(&r, &p), 0.5 * 1.0 + 0.5 * (2.0 / 3.0));
        // thresholds 0 … 0.5 (6 of them) see max precision 1; 0.6 … 1.0 (5) see 2/3.
        let want = (6.0 * 1.0 + 5.0 * (2.0 / 3.0)) / 11.0;
        assert!((ap_voc07(&r, &p) - want).abs() < 1e-15);
        assert_eq!(ap_all_point(&[], &[]), 0.0);
    }

    #[test]
    fn voc07_suffix_maxima_equal_the_eleven_scans() {
        let reference = |rec: &[f64], prec: &[f64]| -> f64 {
            (0..11)
                .map(|i| {
                    let t = i as f64 * 0.1;
                    rec.iter()
                        .zip(prec)
                        .filter(|(r, _)| **r >= t)
                        .map(|(_, p)| *p)
                        .fold(0.0, f64::max)
                        / 11.0
                })
                .sum()
        };
        let mut state = 0x1234_5678_9abc_def1u64;
        let mut next = |m: u64| {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (state >> 33) % m
        };
        for case in 0..2000 {
            let tp: Vec<bool> = (0..next(50)).map(|_| next(3) == 0).collect();
            let npos = 1 + next(if case % 2 == 0 { 5 } else { 40 }) as usize;
            let (rec, prec) = pr_points(tp.iter().copied(), npos);
            let (got, want) = (ap_voc07(&rec, &prec), reference(&rec, &prec));
            assert_eq!(
                got.to_bits(),
                want.to_bits(),
                "case {case}: {tp:?} / {npos}"
            );
        }
        // Not from pr_points: the scans.
        let (rec, prec) = ([0.5, 0.2, 0.9], [0.3, -0.0, f64::NAN]);
        assert_eq!(ap_voc07(&rec, &prec), reference(&rec, &prec));
    }

    #[test]
    fn argmax_gt_taken_means_false_positive_and_iou_is_strict() {
        let gt = [[0.0, 0.0, 99.0, 99.0], [0.0, 0.0, 99.0, 200.0]];
        // both detections prefer GT 0; the second gets no fallback to GT 1.
        let dets = [[0.0, 0.0, 99.0, 99.0], [0.0, 0.0, 99.0, 110.0]];
        let m = match_image_class(&gt, &[1, 1], &dets, &[1, 1], &[0.9, 0.8], 1);
        assert_eq!(m, vec![(0.9, true), (0.8, false)]);
        // +1 IoU exactly 0.5: [0,0,99,99] (100×100) vs [0,0,99,199] (100×200) → not a match.
        let m = match_image_class(
            &[[0.0, 0.0, 99.0, 199.0]],
            &[1],
            &dets[..1],
            &[1],
            &[0.9],
            1,
        );
        assert_eq!(m, vec![(0.9, false)]);
    }
}
