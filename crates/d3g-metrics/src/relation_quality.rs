//! Relation quality independent of detection: how well the predicted graph orders the
//! objects the detector did find, and the AP_rel a perfect relation head would reach on
//! these detections.
//!
//! AP_rel mixes two failures: a relation is missed when either box is missed or when the
//! edge is. These metrics separate them.
//! 1. Each image's predictions are matched one-to-one to its GT objects
//!    ([`match_detections`]).
//! 2. Every ordered pair of matched predictions is one sample of the relation head: its
//!    label is the GT edge between the two matched GT objects, its score the predicted edge
//!    probability ([`image_pairs`]). Pooled over a group, the samples give edge AP, ROC AUC,
//!    precision / recall / F1 at the edge threshold ([`edge_summary`]) and the direction
//!    accuracy of the one-way GT relations ([`ImagePairs`]).
//! 3. [`oracle_graph`] replaces the predicted graph by the GT graph between matched
//!    predictions. The evaluator scores it with the protocol's own AP_rel code, which gives
//!    `oracle_ap_rel`, the ceiling of AP_rel on these detections.
//!
//! Graph convention as everywhere in the crate: `graph[i][j]` concerns "i is blocked by j"
//! (j lies on i).

use crate::boxes::{iou, Box4};
use crate::config::Protocol;
use crate::relation::Triplet;

/// A prediction matches a GT object only when their IoU is **above** this (strict).
pub const MATCH_IOU: f64 = 0.5;

/// The GT object each prediction is matched to, by prediction slot (`None`: unmatched).
///
/// Greedy and one-to-one. The predictions are visited by descending score (stable sort, so
/// tied scores keep slot order). Each one takes the still-unmatched GT object of the same
/// label with the highest IoU (the lowest GT index on equal IoUs), provided that IoU is
/// `> 0.5` ([`MATCH_IOU`]). When its best GT object is already taken, it falls back to the
/// best free one, as in COCO. A duplicate prediction of a taken GT object stays unmatched.
/// The IoU is the standard one ([`iou`]: `w = x2 − x1`, no +1 pixel, f64), the convention
/// of the COCO mAP (pycocotools `bbIou`). Every prediction takes part; no score threshold
/// is applied.
pub fn match_detections(
    gt_boxes: &[Box4],
    gt_labels: &[u32],
    pred_boxes: &[Box4],
    pred_labels: &[u32],
    pred_scores: &[f64],
) -> Vec<Option<usize>> {
    let order: Vec<usize> = (0..pred_boxes.len()).collect();
    greedy_match(gt_boxes, pred_boxes, pred_scores, order, |g, p| {
        gt_labels[g] == pred_labels[p]
    })
}

/// The greedy one-to-one matching that [`match_detections`] and
/// [`crate::confusion::match_ignoring_labels`] share: the predictions of `order` by
/// descending score (stable), each taking the free GT object it may take (`allowed(g, p)`)
/// with the highest IoU `> MATCH_IOU`, the lowest index on ties.
pub(crate) fn greedy_match(
    gt_boxes: &[Box4],
    pred_boxes: &[Box4],
    pred_scores: &[f64],
    mut order: Vec<usize>,
    allowed: impl Fn(usize, usize) -> bool,
) -> Vec<Option<usize>> {
    sort_by_score(&mut order, pred_scores);
    let ious = iou_matrix(pred_boxes, gt_boxes);
    greedy_match_ious(
        &ious,
        gt_boxes.len(),
        pred_boxes.len(),
        &order,
        |_| true,
        allowed,
    )
}

/// Sorts prediction indices by descending score, stably (tied scores keep their order).
pub(crate) fn sort_by_score(order: &mut [usize], pred_scores: &[f64]) {
    order.sort_by(|&a, &b| pred_scores[b].total_cmp(&pred_scores[a]));
}

/// `ious[p * n_gt + g] = iou(pred p, GT g)`, the standard [`iou`] of every pair.
pub(crate) fn iou_matrix(pred_boxes: &[Box4], gt_boxes: &[Box4]) -> Vec<f64> {
    let mut out = Vec::with_capacity(pred_boxes.len() * gt_boxes.len());
    for p in pred_boxes {
        out.extend(gt_boxes.iter().map(|g| iou(p, g)));
    }
    out
}

/// [`iou_matrix`] on the rows of the predictions with `full_row(p)`, and elsewhere only
/// where the labels agree (0 in the other entries, which nobody reads); with, for each
/// prediction, whether one of its entries exceeds [`MATCH_IOU`]: bit 0 among those of its
/// label, bit 1 among all (in full rows only).
pub(crate) fn iou_matrix_where(
    pred_boxes: &[Box4],
    gt_boxes: &[Box4],
    pred_labels: &[u32],
    gt_labels: &[u32],
    full_row: impl Fn(usize) -> bool,
) -> (Vec<f64>, Vec<u8>) {
    let n_gt = gt_boxes.len();
    let mut out = vec![0.0; pred_boxes.len() * n_gt];
    let mut hits = vec![0u8; pred_boxes.len()];
    for (p, (pb, row)) in pred_boxes
        .iter()
        .zip(out.chunks_exact_mut(n_gt.max(1)))
        .enumerate()
    {
        let label = pred_labels[p];
        let mut hit = 0u8;
        if full_row(p) {
            for ((v, gb), &l) in row.iter_mut().zip(gt_boxes).zip(gt_labels) {
                *v = iou(pb, gb);
                let over = *v > MATCH_IOU;
                hit |= u8::from(over && l == label) | u8::from(over) << 1;
            }
        } else {
            for ((v, gb), &l) in row.iter_mut().zip(gt_boxes).zip(gt_labels) {
                if l == label {
                    *v = iou(pb, gb);
                    hit |= u8::from(*v > MATCH_IOU);
                }
            }
        }
        hits[p] = hit;
    }
    (out, hits)
}

/// [`greedy_match`] on the IoUs of [`iou_matrix`], with `order` already sorted by
/// [`sort_by_score`]; predictions outside `order` stay unmatched, and so do those without
/// `may_match(p)`, which must hold wherever an allowed IoU of p exceeds [`MATCH_IOU`].
pub(crate) fn greedy_match_ious(
    ious: &[f64],
    n_gt: usize,
    n_pred: usize,
    order: &[usize],
    may_match: impl Fn(usize) -> bool,
    allowed: impl Fn(usize, usize) -> bool,
) -> Vec<Option<usize>> {
    let mut taken = vec![false; n_gt];
    let mut matches = vec![None; n_pred];
    for &p in order {
        if !may_match(p) {
            continue;
        }
        let row = &ious[p * n_gt..(p + 1) * n_gt];
        let mut best: Option<(usize, f64)> = None;
        for (g, &v) in row.iter().enumerate() {
            if taken[g] || !allowed(g, p) {
                continue;
            }
            if v > MATCH_IOU && best.is_none_or(|(_, b)| v > b) {
                best = Some((g, v));
            }
        }
        if let Some((g, _)) = best {
            taken[g] = true;
            matches[p] = Some(g);
        }
    }
    matches
}

/// One ordered pair (a, b) of matched predictions: a sample of the relation head.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EdgePair {
    /// The predicted probability `pred.graph[a][b]` (a is blocked by b).
    pub score: f64,
    /// The GT edge `gt.graph[ga][gb] = 1` between the GT objects a and b are matched to.
    pub edge: bool,
}

/// What one image contributes to the relation-quality metrics.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ImagePairs {
    /// Number of matched predictions.
    pub matched: u64,
    /// Every ordered pair (a, b), a ≠ b, of matched predictions.
    pub pairs: Vec<EdgePair>,
    /// Unordered matched pairs {a, b} whose GT relation is one-way: exactly one of
    /// `gt[ga][gb]`, `gt[gb][ga]` is 1.
    pub one_way: u64,
    /// Those of them the prediction orders the GT way: `pred[a][b] > pred[b][a]` when
    /// `gt[ga][gb] = 1` (a tie counts as wrong).
    pub one_way_correct: u64,
}

/// The relation samples of one image, given the matching of [`match_detections`].
/// `gt_graph` is the n_gt × n_gt GT graph, `pred_graph` the n_pred × n_pred predicted one.
pub fn image_pairs(
    matches: &[Option<usize>],
    gt_graph: &[Vec<u8>],
    pred_graph: &[Vec<f64>],
) -> ImagePairs {
    let mut pairs = Vec::new();
    let (matched, one_way, one_way_correct) =
        append_image_pairs(matches, gt_graph, pred_graph, |p| pairs.push(p));
    ImagePairs {
        matched,
        pairs,
        one_way,
        one_way_correct,
    }
}

/// [`image_pairs`], handing each sample to `push`; returns the other fields of
/// [`ImagePairs`] as `(matched, one_way, one_way_correct)`.
pub(crate) fn append_image_pairs(
    matches: &[Option<usize>],
    gt_graph: &[Vec<u8>],
    pred_graph: &[Vec<f64>],
    mut push: impl FnMut(EdgePair),
) -> (u64, u64, u64) {
    let matched: Vec<(usize, usize)> = matches
        .iter()
        .enumerate()
        .filter_map(|(p, g)| g.map(|g| (p, g)))
        .collect();
    let (mut one_way, mut one_way_correct) = (0u64, 0u64);
    for (i, &(a, ga)) in matched.iter().enumerate() {
        let (gt_a, pred_a) = (&gt_graph[ga], &pred_graph[a]);
        for &(b, gb) in &matched[i + 1..] {
            let ab = gt_a[gb] == 1;
            let ba = gt_graph[gb][ga] == 1;
            let (pab, pba) = (pred_a[b], pred_graph[b][a]);
            push(EdgePair {
                score: pab,
                edge: ab,
            });
            push(EdgePair {
                score: pba,
                edge: ba,
            });
            if ab != ba {
                one_way += 1;
                if (ab && pab > pba) || (ba && pba > pab) {
                    one_way_correct += 1;
                }
            }
        }
    }
    (matched.len() as u64, one_way, one_way_correct)
}

/// The predicted graph a perfect relation head would output on these detections:
/// `graph[a][b] = 1.0` when a and b are both matched and `gt[ga][gb] = 1`, else 0.0 (every
/// pair involving an unmatched prediction, and the diagonal). n_pred × n_pred.
pub fn oracle_graph(matches: &[Option<usize>], gt_graph: &[Vec<u8>]) -> Vec<Vec<f64>> {
    matches
        .iter()
        .map(|ga| {
            matches
                .iter()
                .map(|gb| match (ga, gb) {
                    (Some(ga), Some(gb)) if ga != gb && gt_graph[*ga][*gb] == 1 => 1.0,
                    _ => 0.0,
                })
                .collect()
        })
        .collect()
}

/// The predicted triplets of [`oracle_graph`], as
/// [`pred_triplets`](crate::relation::pred_triplets)`(&oracle_graph(matches, gt_graph),
/// edge_thresh, protocol)` gives them, without building the n_pred × n_pred graph: with
/// `edge_thresh` in [0, 1) (as [`EvalConfig`](crate::EvalConfig) requires), an oracle
/// edge exists exactly where the graph holds 1.0, which needs two matched predictions,
/// and a pair holding 1.0 both ways keeps "lower slot on higher slot" under both
/// protocols (both directions are equally probable).
pub fn oracle_triplets(
    matches: &[Option<usize>],
    gt_graph: &[Vec<u8>],
    edge_thresh: f64,
    protocol: Protocol,
) -> Vec<(Triplet, f64)> {
    if !(0.0..1.0).contains(&edge_thresh) {
        return crate::relation::pred_triplets(
            &oracle_graph(matches, gt_graph),
            edge_thresh,
            protocol,
        );
    }
    let matched: Vec<(usize, usize)> = matches
        .iter()
        .enumerate()
        .filter_map(|(p, g)| g.map(|g| (p, g)))
        .collect();
    let mut out = Vec::new();
    for (i, &(x, gx)) in matched.iter().enumerate() {
        for &(y, gy) in &matched[i + 1..] {
            if gx == gy {
                continue;
            }
            // graph[y][x] = 1: x lies on y; graph[x][y] = 1: y lies on x.
            if gt_graph[gy][gx] == 1 {
                out.push((
                    Triplet {
                        subject: x,
                        object: y,
                    },
                    1.0,
                ));
            } else if gt_graph[gx][gy] == 1 {
                out.push((
                    Triplet {
                        subject: y,
                        object: x,
                    },
                    1.0,
                ));
            }
        }
    }
    out
}

/// The pooled relation samples of a group, summarised.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EdgeSummary {
    /// Number of samples (ordered matched pairs).
    pub pairs: u64,
    /// Number of positive samples (GT edges among them).
    pub edges: u64,
    /// Non-interpolated average precision of the scores against the GT edges; `None`
    /// without a positive sample. See [`edge_summary`].
    pub ap: Option<f64>,
    /// ROC AUC; `None` without a positive or without a negative sample.
    pub auc: Option<f64>,
    /// `TP / (TP + FP)` at the edge threshold; `None` when no edge is predicted.
    pub precision: Option<f64>,
    /// `TP / (TP + FN)` at the edge threshold; `None` without a positive sample.
    pub recall: Option<f64>,
    /// `2·TP / (2·TP + FP + FN)`; `None` when that is 0/0 (no positive, no predicted edge).
    pub f1: Option<f64>,
}

/// Ranking and threshold metrics of the pooled samples.
///
/// * Samples are ranked by descending score. Tied scores form one block, taken together:
///   the precision of every positive in a block is read after the whole block.
/// * `ap = (1/P) Σ_blocks pos_b · cumTP_b / cumN_b`, where `cumTP_b` and `cumN_b` count the
///   positives and samples up to and including block b and P is the number of positives.
///   Without ties this is the area under the step precision–recall curve, the mean over the
///   positives of the precision at their rank.
/// * `auc = (#(pos, neg) pairs with s_pos > s_neg + ½ #ties) / (P·N)` (Mann–Whitney).
/// * A predicted edge is `score > edge_thresh` (strict, as everywhere in the crate). TP: a
///   positive predicted, FP: a negative predicted, FN: a positive not predicted.
pub fn edge_summary(pairs: &[EdgePair], edge_thresh: f64) -> EdgeSummary {
    let mut sorted: Vec<EdgePair> = pairs.to_vec();
    sorted.sort_by(|a, b| b.score.total_cmp(&a.score));
    edge_summary_sorted(&sorted, edge_thresh)
}

/// [`edge_summary`] of samples already sorted by descending score (`f64::total_cmp`;
/// the order within equal scores does not matter).
fn edge_summary_sorted(sorted: &[EdgePair], edge_thresh: f64) -> EdgeSummary {
    // Blocks of equal score, from the highest.
    let mut i = 0;
    let blocks = std::iter::from_fn(|| {
        let s = sorted.get(i)?.score;
        let (mut pos_b, mut neg_b) = (0u64, 0u64);
        while i < sorted.len() && sorted[i].score == s {
            if sorted[i].edge {
                pos_b += 1;
            } else {
                neg_b += 1;
            }
            i += 1;
        }
        Some(ScoreBlock {
            score: s,
            positives: pos_b,
            negatives: neg_b,
        })
    });
    edge_summary_of_blocks(blocks, edge_thresh)
}

/// The samples of one score: how many are positive and how many negative.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct ScoreBlock {
    pub(crate) score: f64,
    pub(crate) positives: u64,
    pub(crate) negatives: u64,
}

/// [`edge_summary`] of the samples given as blocks of equal score, from the highest score
/// (every sample of a score in its one block).
pub(crate) fn edge_summary_of_blocks(
    blocks: impl IntoIterator<Item = ScoreBlock>,
    edge_thresh: f64,
) -> EdgeSummary {
    // AP reads precision after each block; AUC counts, for each negative of a block, the
    // positives above it (1) and beside it (½).
    let (mut cum_pos, mut cum_all) = (0u64, 0u64);
    let mut ap_sum = 0.0f64;
    let mut auc_twice: u128 = 0;
    // The samples predicted as edges (`score > edge_thresh`, strict, as everywhere in the
    // crate): positives (TP) and negatives (FP).
    let (mut tp, mut fp) = (0u64, 0u64);
    for b in blocks {
        let (pos_b, neg_b) = (b.positives, b.negatives);
        auc_twice += u128::from(neg_b) * u128::from(2 * cum_pos + pos_b);
        cum_pos += pos_b;
        cum_all += pos_b + neg_b;
        if pos_b > 0 {
            ap_sum += pos_b as f64 * (cum_pos as f64 / cum_all as f64);
        }
        if b.score > edge_thresh {
            tp += pos_b;
            fp += neg_b;
        }
    }
    let positives = cum_pos;
    let negatives = cum_all - cum_pos;
    let ap = (positives > 0).then(|| ap_sum / positives as f64);
    let auc = (positives > 0 && negatives > 0)
        .then(|| auc_twice as f64 / (2.0 * positives as f64 * negatives as f64));
    let fneg = positives - tp;
    let ratio = |num: u64, den: u64| (den > 0).then(|| num as f64 / den as f64);
    EdgeSummary {
        pairs: cum_all,
        edges: positives,
        ap,
        auc,
        precision: ratio(tp, tp + fp),
        recall: ratio(tp, positives),
        f1: ratio(2 * tp, 2 * tp + fp + fneg),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::relation::score_orders;

    fn pairs(v: &[(f64, bool)]) -> Vec<EdgePair> {
        v.iter()
            .map(|&(score, edge)| EdgePair { score, edge })
            .collect()
    }

    #[test]
    fn ap_and_auc_by_hand() {
        // P N P N: precisions 1/1 and 2/3; AUC: 0.9 beats both, 0.5 beats 0.2 → 3/4.
        let s = edge_summary(
            &pairs(&[(0.9, true), (0.7, false), (0.5, true), (0.2, false)]),
            0.5,
        );
        assert!((s.ap.unwrap() - (1.0 + 2.0 / 3.0) / 2.0).abs() < 1e-15);
        assert_eq!(s.auc, Some(0.75));
        // 0.5 is not > 0.5: TP 1 (0.9), FP 1 (0.7), FN 1 (0.5)
        assert_eq!(
            (s.precision, s.recall, s.f1),
            (Some(0.5), Some(0.5), Some(0.5))
        );
        // all tied: one block, precision 1/2 for both positives; AUC ½
        let s = edge_summary(
            &pairs(&[(0.3, true), (0.3, false), (0.3, true), (0.3, false)]),
            0.5,
        );
        assert_eq!((s.ap, s.auc), (Some(0.5), Some(0.5)));
        assert_eq!((s.precision, s.recall, s.f1), (None, Some(0.0), Some(0.0)));
        let s = edge_summary(&[], 0.5);
        assert_eq!(
            (s.ap, s.auc, s.precision, s.recall, s.f1),
            (None, None, None, None, None)
        );
    }

    #[test]
    fn oracle_triplets_are_those_of_the_oracle_graph() {
        let mut next = crate::testutil::lcg(0x5eed_5eed_5eed_5eed);
        for case in 0..500 {
            let (n_gt, n_pred) = (next(12) as usize + 1, next(15) as usize);
            let gt: Vec<Vec<u8>> = (0..n_gt)
                .map(|_| (0..n_gt).map(|_| u8::from(next(3) == 0)).collect())
                .collect();
            // One-to-one, as match_detections gives it.
            let mut free: Vec<usize> = (0..n_gt).collect();
            let matches: Vec<Option<usize>> = (0..n_pred)
                .map(|_| {
                    (next(4) != 0 && !free.is_empty())
                        .then(|| free.swap_remove(next(free.len() as u64) as usize))
                })
                .collect();
            for protocol in [Protocol::D3g, Protocol::Clean] {
                for thresh in [0.0, 0.5, 0.999, 1.0, -0.5] {
                    assert_eq!(
                        oracle_triplets(&matches, &gt, thresh, protocol),
                        crate::relation::pred_triplets(
                            &oracle_graph(&matches, &gt),
                            thresh,
                            protocol
                        ),
                        "case {case}, {protocol}, {thresh}"
                    );
                }
            }
        }
    }

    #[test]
    fn score_orders_are_the_stable_sorts() {
        let mut next = crate::testutil::lcg(0x5c0e_0bde_0000_0009);
        for n in [0, 1, 7, 100, 1000] {
            for levels in [5, 1 << 30] {
                // Few levels: ties; many: f64 scores that tie in f32 only (1e-9 apart).
                let scores: Vec<f64> = (0..n)
                    .map(|_| match next(levels + 1) {
                        0 => -0.0,
                        1 => f64::MIN_POSITIVE,
                        v if levels == 5 => v as f64 / 5.0,
                        v => 0.5 + (v % 1000) as f64 * 1e-9,
                    })
                    .collect();
                let orders = score_orders(&scores);
                let mut want: Vec<usize> = (0..n).collect();
                sort_by_score(&mut want, &scores);
                assert_eq!(orders.by_f64, want, "n {n}, levels {levels}");
                let mut want: Vec<usize> = (0..n).collect();
                want.sort_by(|&a, &b| (scores[b] as f32).total_cmp(&(scores[a] as f32)));
                assert_eq!(orders.by_f32, want, "n {n}, levels {levels}");
            }
        }
    }

    #[test]
    fn matching_prefers_score_then_iou_and_falls_back() {
        let gt = [[0.0, 0.0, 100.0, 100.0], [0.0, 0.0, 100.0, 90.0]];
        // slot 0 (score 0.8) is closest to GT 0 but comes second: GT 0 is taken by slot 1,
        // so slot 0 falls back to GT 1 (IoU 9000/9600).
        let preds = [[0.0, 0.0, 100.0, 96.0], [0.0, 0.0, 100.0, 100.0]];
        let m = match_detections(&gt, &[1, 1], &preds, &[1, 1], &[0.8, 0.9]);
        assert_eq!(m, vec![Some(1), Some(0)]);
        // IoU exactly 0.5 does not match; another label does not match
        let m = match_detections(&gt[..1], &[1], &[[0.0, 0.0, 100.0, 200.0]], &[1], &[0.9]);
        assert_eq!(m, vec![None]);
        let m = match_detections(&gt[..1], &[1], &gt[..1], &[2], &[0.9]);
        assert_eq!(m, vec![None]);
    }
}
