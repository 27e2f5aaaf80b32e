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
    let (mut ctp, mut cfp) = (0.0f64, 0.0f64);
    let mut rec = Vec::new();
    let mut prec = Vec::new();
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
