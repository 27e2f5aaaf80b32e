//! PascalVOC mAP@0.5 as the VMRN reference (`datasets/voc_eval.py`) computes it. D3G itself
//! reports no VOC number; this is for comparison with VMRN-era papers.
//!
//! IoU with the +1 pixel convention ([`iou_voc`]); a detection (taken in score order) is a
//! TP when its argmax-IoU GT of the same class has IoU **> 0.5** and is not yet taken,
//! otherwise an FP (no fallback to the next-best GT). `recall = cumTP / npos`,
//! `precision = cumTP / max(cumTP + cumFP, ε)`; per-class AP by [`ap_voc07`] (11-point, the
//! `vmrd` default) or [`ap_all_point`] (VOC2010+); mAP = mean over classes with GT.
//!
//! The evaluator's `voc07_map_50` counts every GT object. VMRN's own number on VMRD also
//! ignores the objects marked `difficult` ([`match_image_class_difficult`], [`voc_map`]):
//! they are not in `npos`, and a detection whose argmax-IoU GT is difficult (IoU > 0.5) is
//! neither a TP nor an FP.

use std::collections::BTreeMap;

use crate::boxes::{iou_voc, Box4};
use crate::by_label::ByLabel;
use crate::coco::ImageDets;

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
    let gt: Vec<Box4> = gt_boxes
        .iter()
        .zip(gt_labels)
        .filter(|(_, l)| **l == label)
        .map(|(b, _)| *b)
        .collect();
    let mut dets: Vec<(Box4, f64)> = det_boxes
        .iter()
        .zip(det_labels)
        .zip(det_scores)
        .filter(|((_, l), _)| **l == label)
        .map(|((b, _), s)| (*b, *s))
        .collect();
    let mut out = Vec::with_capacity(dets.len());
    match_dets(&gt, &mut dets, &mut Vec::new(), &mut out);
    out
}

/// [`match_image_class`] with `voc_eval.py`'s difficult flags (`gt_difficult[g]`; an
/// empty slice means none is difficult): the detections of `label` in stable descending
/// score order, each matched to its argmax-IoU GT of the label, difficult ones included.
/// IoU > 0.5 with a difficult GT drops the detection (neither TP nor FP); otherwise it is a
/// TP when that GT is free, else an FP. Returns the (score, TP) of the detections that
/// count and `npos`, the number of GT objects of the label that are not difficult.
pub fn match_image_class_difficult(image: &VocImage<'_>, label: u32) -> (Vec<(f64, bool)>, usize) {
    let difficult = |g: usize| image.gt_difficult.get(g).copied().unwrap_or(false);
    let gt: Vec<(Box4, bool)> = (0..image.gt_boxes.len())
        .filter(|&g| image.gt_labels[g] == label)
        .map(|g| (image.gt_boxes[g], difficult(g)))
        .collect();
    let npos = gt.iter().filter(|(_, d)| !d).count();
    let mut dets: Vec<(Box4, f64)> = (0..image.det_boxes.len())
        .filter(|&d| image.det_labels[d] == label)
        .map(|d| (image.det_boxes[d], image.det_scores[d]))
        .collect();
    dets.sort_by(|a, b| b.1.total_cmp(&a.1));
    let mut taken = vec![false; gt.len()];
    let mut out = Vec::with_capacity(dets.len());
    for (d, score) in dets {
        let mut best: Option<(usize, f64)> = None;
        for (j, (g, _)) in gt.iter().enumerate() {
            let v = iou_voc(&d, g);
            if best.is_none_or(|(_, b)| v > b) {
                best = Some((j, v));
            }
        }
        match best {
            Some((j, v)) if v > VOC_IOU => {
                if gt[j].1 {
                    continue;
                }
                out.push((score, !taken[j]));
                taken[j] = true;
            }
            _ => out.push((score, false)),
        }
    }
    (out, npos)
}

/// One image for [`voc_map`] and [`match_image_class_difficult`].
#[derive(Clone, Copy, Debug)]
pub struct VocImage<'a> {
    /// GT boxes, `[x1, y1, x2, y2]` with x2/y2 the last pixel (the +1 convention).
    pub gt_boxes: &'a [Box4],
    /// GT labels.
    pub gt_labels: &'a [u32],
    /// GT difficult flags, one per GT object, or empty for none.
    pub gt_difficult: &'a [bool],
    /// Detected boxes.
    pub det_boxes: &'a [Box4],
    /// Detected labels.
    pub det_labels: &'a [u32],
    /// Detection scores.
    pub det_scores: &'a [f64],
}

/// Per-class APs and their mean, from [`voc_map`].
#[derive(Clone, Debug, PartialEq)]
pub struct VocMap {
    /// AP of each label with at least one GT object that is not difficult.
    pub per_class: BTreeMap<u32, f64>,
    /// The mean of `per_class`; `None` when it is empty.
    pub map: Option<f64>,
}

/// PascalVOC mAP@0.5 as `voc_eval.py` computes it over a dataset, difficult GT ignored
/// ([`match_image_class_difficult`]): per label, the counted detections of all images
/// ranked by score (stable, image order on ties), `recall = cumTP/npos`, AP by [`ap_voc07`]
/// (`use_07_metric`, VMRN's VMRD setting) or [`ap_all_point`]. Labels whose every GT
/// object is difficult, or that have no GT object, have no AP (the reference divides by
/// zero there) and stay out of the mean.
pub fn voc_map(images: &[VocImage<'_>], use_07_metric: bool) -> VocMap {
    let mut labels: Vec<u32> = images
        .iter()
        .flat_map(|i| i.gt_labels.iter().chain(i.det_labels))
        .copied()
        .collect();
    labels.sort_unstable();
    labels.dedup();
    let mut per_class = BTreeMap::new();
    for label in labels {
        let mut ranked: Vec<(f64, bool)> = Vec::new();
        let mut npos = 0;
        for image in images {
            let (dets, n) = match_image_class_difficult(image, label);
            ranked.extend(dets);
            npos += n;
        }
        if npos == 0 {
            continue;
        }
        ranked.sort_by(|a, b| b.0.total_cmp(&a.0));
        let (rec, prec) = pr_points(ranked.iter().map(|(_, tp)| *tp), npos);
        let ap = if use_07_metric {
            ap_voc07(&rec, &prec)
        } else {
            ap_all_point(&rec, &prec)
        };
        per_class.insert(label, ap);
    }
    let map =
        (!per_class.is_empty()).then(|| per_class.values().sum::<f64>() / per_class.len() as f64);
    VocMap { per_class, map }
}

/// One label of an image for VOC: its label, its number of GT objects, and its detections
/// in [`ImageVoc::dets`].
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct ImageClass {
    pub(crate) label: u32,
    pub(crate) npos: usize,
    pub(crate) dets: std::ops::Range<usize>,
}

/// [`match_image_class`] for every label of an image (GT or detection), in ascending
/// order: the labels, and (score, TP) of the detections of all of them, one label after
/// the other, each in rank order.
#[derive(Clone, Debug, Default)]
pub(crate) struct ImageVoc {
    pub(crate) classes: Vec<ImageClass>,
    pub(crate) dets: Vec<(f64, bool)>,
}

/// Buffers of [`match_image_classes`], kept from one image to the next.
#[derive(Debug, Default)]
pub(crate) struct VocScratch {
    gt: Vec<Box4>,
    dets: Vec<(Box4, f64)>,
    taken: Vec<bool>,
}

/// Fills `out` with the [`ImageVoc`] of one image, given its indices by label.
pub(crate) fn match_image_classes(
    image: &ImageDets<'_>,
    by_label: &ByLabel,
    scratch: &mut VocScratch,
    out: &mut ImageVoc,
) {
    out.classes.clear();
    out.dets.clear();
    let VocScratch { gt, dets, taken } = scratch;
    by_label.for_each(image.gt_labels, image.det_labels, |label, g_idx, d_idx| {
        gt.clear();
        gt.extend(g_idx.iter().map(|&g| image.gt_boxes[g as usize]));
        dets.clear();
        dets.extend(
            d_idx
                .iter()
                .map(|&d| (image.det_boxes[d as usize], image.det_scores[d as usize])),
        );
        let start = out.dets.len();
        match_dets(gt, dets, taken, &mut out.dets);
        out.classes.push(ImageClass {
            label,
            npos: gt.len(),
            dets: start..out.dets.len(),
        });
    });
}

/// The matching of [`match_image_class`] on the GT boxes and detections of one label:
/// appends (score, TP) of each detection, in rank order, to `out`; `taken` is scratch
/// space.
fn match_dets(
    gt: &[Box4],
    dets: &mut [(Box4, f64)],
    taken: &mut Vec<bool>,
    out: &mut Vec<(f64, bool)>,
) {
    dets.sort_by(|a, b| b.1.total_cmp(&a.1));
    taken.clear();
    taken.resize(gt.len(), false);
    out.extend(dets.iter().map(|(d, s)| {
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
    }));
}

/// Recall and precision after each ranked detection: `r_i = cumTP_i / npos`,
/// `p_i = cumTP_i / max(cumTP_i + cumFP_i, ε)`.
pub fn pr_points(tp: impl IntoIterator<Item = bool>, npos: usize) -> (Vec<f64>, Vec<f64>) {
    cumulative_pr(tp, npos as f64)
}

/// The cumulative precision–recall loop of VOC and AP_rel: after each ranked entry,
/// `r_i = cumTP_i / recall_denominator` and `p_i = cumTP_i / max(cumTP_i + cumFP_i, ε)`.
pub(crate) fn cumulative_pr(
    tp: impl IntoIterator<Item = bool>,
    recall_denominator: f64,
) -> (Vec<f64>, Vec<f64>) {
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
        rec.push(ctp / recall_denominator);
        prec.push(ctp / (ctp + cfp).max(f64::EPSILON));
    }
    (rec, prec)
}

/// The points of [`cumulative_pr`] at the true positives alone, given their positions in
/// the ranked list (ascending): the k-th (from 0) at position `pos` has
/// `r = (k + 1) / recall_denominator` and `p = (k + 1) / max(pos + 1, ε)`, the very numbers
/// the loop computes there (its counts are whole numbers, exact in f64).
///
/// [`ap_all_point`] and [`ap_voc07`] give on these points exactly what they give on every
/// point: a false positive keeps the recall of the entry before it (0 before the first
/// true positive, the left sentinel's) and has a precision below that entry's, so it adds
/// no term to the all-point sum and changes no suffix maximum.
pub(crate) fn tp_points(positions: &[u32], recall_denominator: f64) -> (Vec<f64>, Vec<f64>) {
    positions
        .iter()
        .enumerate()
        .map(|(k, &pos)| {
            let ctp = (k + 1) as f64;
            (
                ctp / recall_denominator,
                ctp / ((pos as f64) + 1.0).max(f64::EPSILON),
            )
        })
        .unzip()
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
    ap_voc07_scans(rec, prec)
}

/// [`ap_voc07`] as written: one scan of the points per recall threshold.
fn ap_voc07_scans(rec: &[f64], prec: &[f64]) -> f64 {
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
        let reference = ap_voc07_scans;
        let mut next = crate::testutil::lcg(0x1234_5678_9abc_def1);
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
    fn the_true_positives_alone_give_the_same_aps() {
        let mut next = crate::testutil::lcg(0x0ddb_a11c_afef_00d1);
        for case in 0..3000 {
            let density = next(6);
            let tp: Vec<bool> = (0..next(80)).map(|_| next(5) < density).collect();
            let hits = tp.iter().filter(|&&t| t).count();
            // As many GT as hits or more; with a tiny epsilon, as AP_rel's d3g protocol.
            let npos = (hits + next(if case % 2 == 0 { 3 } else { 30 }) as usize).max(1);
            let denominator = npos as f64 + [0.0, 1e-12][case % 2];
            let positions: Vec<u32> = (0..tp.len() as u32).filter(|&i| tp[i as usize]).collect();
            let (rec, prec) = cumulative_pr(tp.iter().copied(), denominator);
            let (rec_tp, prec_tp) = tp_points(&positions, denominator);
            let bits = |v: f64| v.to_bits();
            assert_eq!(
                bits(ap_all_point(&rec_tp, &prec_tp)),
                bits(ap_all_point(&rec, &prec)),
                "case {case}: {tp:?} / {denominator}"
            );
            assert_eq!(
                bits(ap_voc07(&rec_tp, &prec_tp)),
                bits(ap_voc07(&rec, &prec)),
                "case {case}: {tp:?} / {denominator}"
            );
            let at_tps: Vec<(f64, f64)> = (0..tp.len())
                .filter(|&i| tp[i])
                .map(|i| (rec[i], prec[i]))
                .collect();
            let (r2, p2): (Vec<f64>, Vec<f64>) = at_tps.into_iter().unzip();
            assert_eq!((rec_tp, prec_tp), (r2, p2), "case {case}");
        }
    }

    #[test]
    fn difficult_gt_are_ignored_as_voc_eval_ignores_them() {
        // GT 0 (class 1) is difficult, GT 1 (class 1) and GT 2 (class 2) are not.
        let gt = [
            [0.0, 0.0, 9.0, 9.0],
            [20.0, 0.0, 29.0, 9.0],
            [40.0, 0.0, 49.0, 9.0],
        ];
        // Scores: on the difficult GT (dropped), on GT 1 (TP), a duplicate on GT 1 (FP),
        // nowhere (FP); class 2: one TP.
        let dets = [
            [0.0, 0.0, 9.0, 9.0],
            [20.0, 0.0, 29.0, 9.0],
            [21.0, 0.0, 29.0, 9.0],
            [60.0, 60.0, 70.0, 70.0],
            [40.0, 0.0, 49.0, 9.0],
        ];
        let image = VocImage {
            gt_boxes: &gt,
            gt_labels: &[1, 1, 2],
            gt_difficult: &[true, false, false],
            det_boxes: &dets,
            det_labels: &[1, 1, 1, 1, 2],
            det_scores: &[0.95, 0.9, 0.8, 0.7, 0.6],
        };
        let (m, npos) = match_image_class_difficult(&image, 1);
        assert_eq!(npos, 1);
        assert_eq!(m, vec![(0.9, true), (0.8, false), (0.7, false)]);
        let result = voc_map(&[image], true);
        // Class 1: recall 1 from the first counted detection at precision 1 → AP 1.
        // (eleven terms of 1/11 each: 1 up to rounding).
        let near = |v: f64| (v - 1.0).abs() < 1e-15;
        assert_eq!(result.per_class.keys().collect::<Vec<_>>(), [&1, &2]);
        assert!(result.per_class.values().all(|&ap| near(ap)), "{result:?}");
        assert!(near(result.map.unwrap()));
        assert_eq!(voc_map(&[image], false).map, Some(1.0));
        // Without the flags the 0.95 detection is a TP on GT 0: class 1 has TP, TP, FP, FP
        // with npos 2, as match_image_class gives it.
        let plain = VocImage {
            gt_difficult: &[],
            ..image
        };
        let (m, npos) = match_image_class_difficult(&plain, 1);
        assert_eq!(npos, 2);
        assert_eq!(m.iter().filter(|(_, tp)| *tp).count(), 2);
        assert_eq!(
            m,
            match_image_class(
                &gt,
                &[1, 1, 2],
                &dets,
                &[1, 1, 1, 1, 2],
                plain.det_scores,
                1
            )
        );
        // A class whose only GT is difficult has no AP; one with none either.
        let only_difficult = VocImage {
            gt_difficult: &[true, true, true],
            ..image
        };
        assert_eq!(voc_map(&[only_difficult], true).map, None);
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
