//! The VMRN metrics OR, OP and IA (spec §4), per image ([`image_counts`]) and over the
//! dataset ([`VmrnTotals`]).
//!
//! Per image with n_gt ≥ 2: keep predictions with score > thresh; match them greedily to GT
//! (each takes its best *free* GT of the same label with IoU > 0.5); for every pair of kept
//! predictions b1 < b2, TP iff both are matched and the relation code of the pair (0 none,
//! 1 b1 lies on b2, 2 b2 lies on b1) equals that of their GT pair — a correctly absent
//! relation counts as TP. `ngt_rel = n_gt(n_gt − 1)/2`, `all_correct = (FP = 0 ∧ TP = ngt_rel)`.
//!
//! `OR = ΣTP / Σngt_rel`, `OP = ΣTP / Σ(TP + FP)` (0 if no pair), `IA = #all_correct / #images`.
//!
//! [`image_counts_vmrn_reference`] counts one image as VMRN's own evaluation on VMRD does
//! (+1-pixel IoU, predictions in the order given, score ≥ the threshold), for comparison
//! with VMRN-era papers; docs/metrics.md ("VMRN's own conventions") lists the differences.

use crate::boxes::{iou, iou_torchvision, iou_voc, to_f32, Box4};
use crate::config::Protocol;

/// OR/OP/IA counts of one image.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct VmrnCounts {
    /// Pairs of kept predictions whose relation code matches their GT pair.
    pub tp: u64,
    /// All other pairs of kept predictions.
    pub fp: u64,
    /// `n_gt(n_gt − 1)/2`.
    pub ngt_rel: u64,
    /// `fp == 0 && tp == ngt_rel`.
    pub all_correct: bool,
}

/// The inputs of [`image_counts`] for one image.
#[derive(Clone, Copy, Debug)]
pub struct VmrnImage<'a> {
    /// GT boxes.
    pub gt_boxes: &'a [Box4],
    /// GT labels.
    pub gt_labels: &'a [u32],
    /// GT graph, `graph[i][j] = 1`: i blocked by j.
    pub gt_graph: &'a [Vec<u8>],
    /// Predicted boxes.
    pub pred_boxes: &'a [Box4],
    /// Predicted labels.
    pub pred_labels: &'a [u32],
    /// Predicted scores.
    pub pred_scores: &'a [f64],
    /// Predicted edge probabilities, `graph[i][j]`: i blocked by j.
    pub pred_graph: &'a [Vec<f64>],
}

/// Relation code of the GT pair (g1, g2): 1 if g1 lies on g2, 2 if g2 lies on g1, else 0.
/// The pair is read in upper-triangle order, so a doubly-set pair x < y is code 1 for
/// (x, y) and code 2 for (y, x).
fn gt_code(graph: &[Vec<u8>], g1: usize, g2: usize) -> u8 {
    let (x, y, swapped) = if g1 < g2 {
        (g1, g2, false)
    } else {
        (g2, g1, true)
    };
    let code = if graph[y][x] == 1 {
        1
    } else if graph[x][y] == 1 {
        2
    } else {
        0
    };
    match (code, swapped) {
        (1, true) => 2,
        (2, true) => 1,
        (c, _) => c,
    }
}

/// Relation code of the kept prediction pair b1 < b2. `d3g`: 1 if b1 lies on b2, else 2 if
/// b2 lies on b1, else 0 (both ways → 1). `clean`: both ways → the more probable one.
fn pred_code(graph: &[Vec<f64>], b1: usize, b2: usize, edge_thresh: f64, protocol: Protocol) -> u8 {
    let on = graph[b2][b1];
    let under = graph[b1][b2];
    match (on > edge_thresh, under > edge_thresh) {
        (true, true) if protocol == Protocol::Clean && under > on => 2,
        (true, _) => 1,
        (false, true) => 2,
        (false, false) => 0,
    }
}

/// Counts of one image, or `None` when it has fewer than 2 GT objects (left out of every
/// OR/OP/IA sum, as the reference loader drops it). Predictions with score > `score_thresh`
/// are matched in slot order (`d3g`, torchvision f32 IoU) or score order (`clean`, stable,
/// f64 IoU); each scans the GT of its label by IoU descending and takes the first free one
/// with IoU > 0.5, stopping at the first IoU < 0.5.
pub fn image_counts(
    img: &VmrnImage<'_>,
    score_thresh: f64,
    edge_thresh: f64,
    protocol: Protocol,
) -> Option<VmrnCounts> {
    image_counts_matched(img, score_thresh, edge_thresh, protocol, None)
}

/// [`image_counts`], optionally with the matching already made: `matched[p]` must be the
/// GT object that [`image_counts`]' matching gives each prediction p with score
/// `> score_thresh` (other entries are not read).
pub(crate) fn image_counts_matched(
    img: &VmrnImage<'_>,
    score_thresh: f64,
    edge_thresh: f64,
    protocol: Protocol,
    matched: Option<&[Option<usize>]>,
) -> Option<VmrnCounts> {
    let n_gt = img.gt_boxes.len();
    if n_gt < 2 {
        return None;
    }
    let kept: Vec<usize> = (0..img.pred_boxes.len())
        .filter(|&i| img.pred_scores[i] > score_thresh)
        .collect();
    if kept.len() < 2 {
        return Some(VmrnCounts {
            tp: 0,
            fp: 0,
            ngt_rel: (n_gt * (n_gt - 1) / 2) as u64,
            all_correct: false,
        });
    }
    if let Some(matched) = matched {
        return Some(pair_counts(img, &kept, matched, edge_thresh, protocol));
    }
    let mut matched = vec![None; img.pred_boxes.len()];
    match protocol {
        Protocol::D3g => {
            let gt_f32: Vec<[f32; 4]> = img.gt_boxes.iter().map(to_f32).collect();
            let pred_f32: Vec<[f32; 4]> = img.pred_boxes.iter().map(to_f32).collect();
            greedy(img, &kept, &mut matched, |p, g| {
                iou_torchvision(&pred_f32[p], &gt_f32[g]) as f64
            });
        }
        Protocol::Clean => {
            let mut order = kept.clone();
            order.sort_by(|a, b| img.pred_scores[*b].total_cmp(&img.pred_scores[*a]));
            greedy(img, &order, &mut matched, |p, g| {
                iou(&img.pred_boxes[p], &img.gt_boxes[g])
            });
        }
    }
    Some(pair_counts(img, &kept, &matched, edge_thresh, protocol))
}

/// The counts of one image as VMRN's `evaluate_relationships` makes them on VMRD:
/// predictions with score **≥** `score_thresh` (its `OBJ_DET_THRESHOLD`, 0.5) are matched
/// in the order given, each to the free GT object of its label with the highest IoU > 0.5
/// under VOC's +1-pixel convention ([`iou_voc`], f64); a pair predicted both ways takes the
/// more probable direction (the argmax of VMRN's three-way relation score). Pairs are then
/// counted as in [`image_counts`]. `None` for fewer than 2 GT objects (VMRD's test images
/// hold 2–5).
pub fn image_counts_vmrn_reference(
    img: &VmrnImage<'_>,
    score_thresh: f64,
    edge_thresh: f64,
) -> Option<VmrnCounts> {
    let n_gt = img.gt_boxes.len();
    if n_gt < 2 {
        return None;
    }
    let kept: Vec<usize> = (0..img.pred_boxes.len())
        .filter(|&i| img.pred_scores[i] >= score_thresh)
        .collect();
    let mut matched = vec![None; img.pred_boxes.len()];
    greedy(img, &kept, &mut matched, |p, g| {
        iou_voc(&img.pred_boxes[p], &img.gt_boxes[g])
    });
    if kept.len() < 2 {
        return Some(VmrnCounts {
            tp: 0,
            fp: 0,
            ngt_rel: (n_gt * (n_gt - 1) / 2) as u64,
            all_correct: false,
        });
    }
    Some(pair_counts(
        img,
        &kept,
        &matched,
        edge_thresh,
        Protocol::Clean,
    ))
}

/// The matching of [`image_counts`]: each prediction of `order` in turn takes the free GT
/// object of its label with the highest IoU `> 0.5` (the lowest index on ties; a NaN IoU
/// never matches). The reference sorts the GT objects by IoU, descending (stable, NaN
/// first), and takes the first free one above 0.5, stopping at the first below: the same
/// object.
fn greedy(
    img: &VmrnImage<'_>,
    order: &[usize],
    matched: &mut [Option<usize>],
    iou_of: impl Fn(usize, usize) -> f64,
) {
    let mut gt_taken = vec![false; img.gt_boxes.len()];
    for &p in order {
        let mut best: Option<(usize, f64)> = None;
        for (g, taken) in gt_taken.iter().enumerate() {
            if *taken || img.pred_labels[p] != img.gt_labels[g] {
                continue;
            }
            let v = iou_of(p, g);
            if v > 0.5 && best.is_none_or(|(_, b)| v > b) {
                best = Some((g, v));
            }
        }
        if let Some((g, _)) = best {
            gt_taken[g] = true;
            matched[p] = Some(g);
        }
    }
}

/// The counts of an image with n_gt ≥ 2 and at least 2 kept predictions (`kept`, in slot
/// order), given the GT object each kept prediction is matched to.
fn pair_counts(
    img: &VmrnImage<'_>,
    kept: &[usize],
    matched: &[Option<usize>],
    edge_thresh: f64,
    protocol: Protocol,
) -> VmrnCounts {
    let n_gt = img.gt_boxes.len();
    let ngt_rel = (n_gt * (n_gt - 1) / 2) as u64;
    let k = kept.len() as u64;
    // Only a pair of matched predictions can be a TP: those, in slot order.
    let pairs: Vec<(usize, usize)> = kept
        .iter()
        .filter_map(|&b| matched[b].map(|g| (b, g)))
        .collect();
    let mut tp = 0u64;
    for (a, &(b1, g1)) in pairs.iter().enumerate() {
        for &(b2, g2) in &pairs[a + 1..] {
            let code = pred_code(img.pred_graph, b1, b2, edge_thresh, protocol);
            if code == gt_code(img.gt_graph, g1, g2) {
                tp += 1;
            }
        }
    }
    let fp = k * (k - 1) / 2 - tp;
    VmrnCounts {
        tp,
        fp,
        ngt_rel,
        all_correct: fp == 0 && tp == ngt_rel,
    }
}

/// Running sums over the images with n_gt ≥ 2.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct VmrnTotals {
    /// ΣTP.
    pub tp: u64,
    /// ΣFP.
    pub fp: u64,
    /// Σngt_rel.
    pub ngt_rel: u64,
    /// Number of images with all_correct.
    pub all_correct: u64,
    /// Number of images with n_gt ≥ 2.
    pub images: u64,
}

impl VmrnTotals {
    /// Adds one image.
    pub fn add(&mut self, c: &VmrnCounts) {
        self.tp += c.tp;
        self.fp += c.fp;
        self.ngt_rel += c.ngt_rel;
        self.all_correct += u64::from(c.all_correct);
        self.images += 1;
    }

    /// Adds another group's sums.
    pub fn merge(&mut self, o: &VmrnTotals) {
        self.tp += o.tp;
        self.fp += o.fp;
        self.ngt_rel += o.ngt_rel;
        self.all_correct += o.all_correct;
        self.images += o.images;
    }

    /// `OR = ΣTP / Σngt_rel`; `None` without any image with n_gt ≥ 2.
    pub fn object_recall(&self) -> Option<f64> {
        (self.images > 0).then(|| self.tp as f64 / self.ngt_rel as f64)
    }

    /// `OP = ΣTP / Σ(TP + FP)`, 0 when no pair was predicted; `None` without any image.
    pub fn object_precision(&self) -> Option<f64> {
        let d = self.tp + self.fp;
        (self.images > 0).then(|| {
            if d == 0 {
                0.0
            } else {
                self.tp as f64 / d as f64
            }
        })
    }

    /// `IA = #all_correct / #images`; `None` without any image.
    pub fn image_accuracy(&self) -> Option<f64> {
        (self.images > 0).then(|| self.all_correct as f64 / self.images as f64)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn codes() {
        // 0 blocked by 1 (1 on 0); pair (0, 2) set both ways.
        let g = vec![vec![0, 1, 1], vec![0, 0, 0], vec![1, 0, 0]];
        assert_eq!(gt_code(&g, 0, 1), 2);
        assert_eq!(gt_code(&g, 1, 0), 1);
        assert_eq!(gt_code(&g, 0, 2), 1);
        assert_eq!(gt_code(&g, 2, 0), 2);
        assert_eq!(gt_code(&g, 1, 2), 0);
        let p = vec![vec![0.0, 0.6], vec![0.7, 0.0]];
        assert_eq!(pred_code(&p, 0, 1, 0.5, Protocol::D3g), 1);
        assert_eq!(pred_code(&p, 0, 1, 0.5, Protocol::Clean), 1);
        let p = vec![vec![0.0, 0.8], vec![0.7, 0.0]];
        assert_eq!(pred_code(&p, 0, 1, 0.5, Protocol::Clean), 2);
    }

    /// The reference's matching: per kept prediction, the GT objects sorted by IoU
    /// descending (stable, NaN first), the first free one above 0.5 taken, the scan
    /// stopped at the first below 0.5.
    fn sorted_scan_matching(
        img: &VmrnImage<'_>,
        order: &[usize],
        protocol: Protocol,
    ) -> Vec<Option<usize>> {
        let n_gt = img.gt_boxes.len();
        let mut gt_taken = vec![false; n_gt];
        let mut matched = vec![None; img.pred_boxes.len()];
        for &p in order {
            let mut cand: Vec<(usize, f64)> = (0..n_gt)
                .map(|g| {
                    let v = if img.pred_labels[p] != img.gt_labels[g] {
                        0.0
                    } else if protocol == Protocol::D3g {
                        iou_torchvision(&to_f32(&img.pred_boxes[p]), &to_f32(&img.gt_boxes[g]))
                            as f64
                    } else {
                        iou(&img.pred_boxes[p], &img.gt_boxes[g])
                    };
                    (g, v)
                })
                .collect();
            cand.sort_by(|a, b| match (a.1.is_nan(), b.1.is_nan()) {
                (true, true) => std::cmp::Ordering::Equal,
                (true, false) => std::cmp::Ordering::Less,
                (false, true) => std::cmp::Ordering::Greater,
                _ => b.1.total_cmp(&a.1),
            });
            for (g, v) in cand {
                if v < 0.5 {
                    break;
                }
                if v > 0.5 && !gt_taken[g] {
                    gt_taken[g] = true;
                    matched[p] = Some(g);
                    break;
                }
            }
        }
        matched
    }

    #[test]
    fn matching_equals_the_sorted_scan() {
        let mut next = crate::testutil::lcg(0xfeed_beef_1234_4321);
        // Boxes on a coarse grid (equal IoUs, exactly 0.5, zero-area boxes whose
        // torchvision IoU is NaN).
        let mut boxes = |n: usize| -> Vec<Box4> {
            (0..n)
                .map(|_| {
                    let (x, y) = (next(3) as f64 * 10.0, next(3) as f64 * 10.0);
                    let (w, h) = (next(3) as f64 * 10.0, next(3) as f64 * 10.0);
                    [x, y, x + w, y + h]
                })
                .collect()
        };
        for case in 0..1000 {
            let (n_gt, n_pred) = (2 + case % 9, case % 13);
            let (gt_boxes, pred_boxes) = (boxes(n_gt), boxes(n_pred));
            let gt_labels: Vec<u32> = (0..n_gt).map(|g| (g % 2) as u32).collect();
            let pred_labels: Vec<u32> = (0..n_pred).map(|p| (p % 3 % 2) as u32).collect();
            let pred_scores: Vec<f64> = (0..n_pred).map(|p| ((p * 7) % 5) as f64 / 4.0).collect();
            let graph = vec![vec![0; n_gt]; n_gt];
            let pgraph = vec![vec![0.0; n_pred]; n_pred];
            let img = VmrnImage {
                gt_boxes: &gt_boxes,
                gt_labels: &gt_labels,
                gt_graph: &graph,
                pred_boxes: &pred_boxes,
                pred_labels: &pred_labels,
                pred_scores: &pred_scores,
                pred_graph: &pgraph,
            };
            let kept: Vec<usize> = (0..n_pred).filter(|&p| pred_scores[p] > 0.3).collect();
            let mut by_score = kept.clone();
            by_score.sort_by(|a, b| pred_scores[*b].total_cmp(&pred_scores[*a]));
            for (protocol, order) in [(Protocol::D3g, &kept), (Protocol::Clean, &by_score)] {
                let mut got = vec![None; n_pred];
                match protocol {
                    Protocol::D3g => greedy(&img, order, &mut got, |p, g| {
                        iou_torchvision(&to_f32(&pred_boxes[p]), &to_f32(&gt_boxes[g])) as f64
                    }),
                    Protocol::Clean => greedy(&img, order, &mut got, |p, g| {
                        iou(&pred_boxes[p], &gt_boxes[g])
                    }),
                }
                assert_eq!(
                    got,
                    sorted_scan_matching(&img, order, protocol),
                    "case {case}"
                );
            }
        }
    }

    #[test]
    fn the_vmrn_reference_uses_the_plus_one_iou_and_keeps_a_score_at_the_threshold() {
        // GT 1 lies on GT 0. Prediction 0 against GT 0: standard IoU 100 / 200 = 0.5 (no
        // match), +1 IoU 11·11 / (11·21) = 0.524 (match). Prediction 1 is GT 1; its score
        // 0.5 is at the threshold. The predicted graph has 1 on 0, as the GT.
        let gt = [[0.0, 0.0, 10.0, 20.0], [50.0, 0.0, 60.0, 10.0]];
        let pred = [[0.0, 0.0, 10.0, 10.0], [50.0, 0.0, 60.0, 10.0]];
        let img = VmrnImage {
            gt_boxes: &gt,
            gt_labels: &[1, 2],
            gt_graph: &[vec![0, 1], vec![0, 0]],
            pred_boxes: &pred,
            pred_labels: &[1, 2],
            pred_scores: &[0.5, 0.9],
            pred_graph: &[vec![0.0, 0.8], vec![0.1, 0.0]],
        };
        let reference = image_counts_vmrn_reference(&img, 0.5, 0.5).unwrap();
        assert_eq!(
            reference,
            VmrnCounts {
                tp: 1,
                fp: 0,
                ngt_rel: 1,
                all_correct: true
            }
        );
        // The evaluator's rule: score 0.5 is not > 0.5, and the standard IoU is 0.5.
        let clean = image_counts(&img, 0.5, 0.5, Protocol::Clean).unwrap();
        assert_eq!((clean.tp, clean.all_correct), (0, false));
        let clean = image_counts(&img, 0.4, 0.5, Protocol::Clean).unwrap();
        assert_eq!((clean.tp, clean.fp), (0, 1), "IoU 0.5 is no match");
    }

    #[test]
    fn iou_exactly_half_never_matches() {
        let gt = [[0.0, 0.0, 100.0, 100.0], [300.0, 0.0, 400.0, 100.0]];
        // [0,0,100,50] has IoU 0.5 with GT 0
        let pred = [[0.0, 0.0, 100.0, 50.0], [300.0, 0.0, 400.0, 100.0]];
        let img = VmrnImage {
            gt_boxes: &gt,
            gt_labels: &[1, 1],
            gt_graph: &[vec![0, 0], vec![0, 0]],
            pred_boxes: &pred,
            pred_labels: &[1, 1],
            pred_scores: &[0.9, 0.9],
            pred_graph: &[vec![0.0, 0.0], vec![0.0, 0.0]],
        };
        let c = image_counts(&img, 0.5, 0.5, Protocol::D3g).unwrap();
        assert_eq!(
            c,
            VmrnCounts {
                tp: 0,
                fp: 1,
                ngt_rel: 1,
                all_correct: false
            }
        );
        let mut t = VmrnTotals::default();
        t.add(&c);
        assert_eq!(t.object_recall(), Some(0.0));
        assert_eq!(t.object_precision(), Some(0.0));
        assert_eq!(VmrnTotals::default().image_accuracy(), None);
    }
}
