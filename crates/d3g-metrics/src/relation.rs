//! Relationship metrics: AP_rel (`w_rel_mAP`), phrase AP (`w_phr_mAP`) and R@K, as the
//! OpenImages-style evaluation of the D3G reference computes them (spec §3), and their
//! clean variants.
//!
//! A triplet is (subject lies on object). Per image: GT triplets ([`gt_triplets`]),
//! predicted triplets ([`pred_triplets`]), ranked and cut ([`rank_candidates`]), matched
//! against the GT ([`match_candidates`]) and counted for recall ([`recall_hits`]). Over the
//! dataset: the candidates are pooled, sorted by score and integrated by [`relation_ap`].

use std::collections::HashMap;

use crate::boxes::{iou, iou_legacy, iou_rel_d3g, to_f32, union_box, Box4};
use crate::config::Protocol;

/// One relation: `subject` lies on `object` (indices into one image's boxes).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Triplet {
    /// The object on top (pick it first).
    pub subject: usize,
    /// The object underneath.
    pub object: usize,
}

/// GT triplets (spec §3.1): for each pair x < y in row-major upper-triangle order, `(x, y)`
/// if x lies on y (`graph[y][x] = 1`), else `(y, x)` if y lies on x (`graph[x][y] = 1`).
/// A pair set both ways yields only `(x, y)`.
#[allow(clippy::needless_range_loop)] // reads graph[x][y] and graph[y][x]
pub fn gt_triplets(graph: &[Vec<u8>]) -> Vec<Triplet> {
    let n = graph.len();
    let mut out = Vec::new();
    for x in 0..n {
        for y in x + 1..n {
            if graph[y][x] == 1 {
                out.push(Triplet {
                    subject: x,
                    object: y,
                });
            } else if graph[x][y] == 1 {
                out.push(Triplet {
                    subject: y,
                    object: x,
                });
            }
        }
    }
    out
}

/// Predicted triplets with their edge probability (spec §3.2): an edge exists when its
/// probability is `> edge_thresh`. For a pair x < y predicted both ways the `d3g` protocol
/// keeps only `(x, y)` (quirk Q5); `clean` keeps the more probable direction (`(x, y)` on a
/// tie).
#[allow(clippy::needless_range_loop)] // reads graph[x][y] and graph[y][x]
pub fn pred_triplets(
    graph: &[Vec<f64>],
    edge_thresh: f64,
    protocol: Protocol,
) -> Vec<(Triplet, f64)> {
    let n = graph.len();
    let mut out = Vec::new();
    for x in 0..n {
        for y in x + 1..n {
            let x_on_y = graph[y][x];
            let y_on_x = graph[x][y];
            let a = x_on_y > edge_thresh;
            let b = y_on_x > edge_thresh;
            let keep_xy = match protocol {
                Protocol::D3g => a,
                Protocol::Clean => a && (!b || x_on_y >= y_on_x),
            };
            if keep_xy {
                out.push((
                    Triplet {
                        subject: x,
                        object: y,
                    },
                    x_on_y,
                ));
            } else if b {
                out.push((
                    Triplet {
                        subject: y,
                        object: x,
                    },
                    y_on_x,
                ));
            }
        }
    }
    out
}

/// A ranked relation candidate of one image.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Candidate {
    /// The predicted relation.
    pub triplet: Triplet,
    /// Its ranking score.
    pub score: f64,
    /// Its position in the image's ranked entry list (what R@K counts).
    pub position: usize,
}

/// Ranks one image's predicted triplets.
///
/// `d3g` (Q1, Q2): score `s_s·s_o` in f32; every triplet becomes two entries of that score
/// (predicate "background" first, then "rel"); the entries are sorted by score (stable,
/// descending), cut to `top_k` entries, and entries with score ≤ 1e−5 dropped. Only the
/// "rel" copies are returned (the others can never match); `position` counts both copies.
///
/// `clean`: score `s_s·s_o` (or `s_s·s_o·p` with `by_edge_prob`) in f64, one entry per
/// triplet, stable descending sort, cut to `top_k` triplets if given.
pub fn rank_candidates(
    triplets: &[(Triplet, f64)],
    scores: &[f64],
    protocol: Protocol,
    top_k: Option<usize>,
    by_edge_prob: bool,
) -> Vec<Candidate> {
    let score = |t: &Triplet, p: f64| match protocol {
        Protocol::D3g => (scores[t.subject] as f32 * scores[t.object] as f32) as f64,
        Protocol::Clean if by_edge_prob => scores[t.subject] * scores[t.object] * p,
        Protocol::Clean => scores[t.subject] * scores[t.object],
    };
    let mut ranked: Vec<(Triplet, f64)> =
        triplets.iter().map(|(t, p)| (*t, score(t, *p))).collect();
    ranked.sort_by(|a, b| b.1.total_cmp(&a.1));
    match protocol {
        Protocol::D3g => {
            let entries = top_k.unwrap_or(usize::MAX).min(2 * ranked.len());
            // entry 2k is the background copy of ranked[k], entry 2k+1 its "rel" copy.
            (1..entries)
                .step_by(2)
                .map(|e| (e, ranked[e / 2]))
                .filter(|(_, (_, s))| *s > 1e-5)
                .map(|(e, (triplet, score))| Candidate {
                    triplet,
                    score,
                    position: e,
                })
                .collect()
        }
        Protocol::Clean => ranked
            .into_iter()
            .take(top_k.unwrap_or(usize::MAX))
            .enumerate()
            .map(|(i, (triplet, score))| Candidate {
                triplet,
                score,
                position: i,
            })
            .collect(),
    }
}

/// Boxes and labels of one side (GT or prediction) of an image.
#[derive(Clone, Copy, Debug)]
pub struct Side<'a> {
    /// `[x1, y1, x2, y2]` boxes.
    pub boxes: &'a [Box4],
    /// Class labels.
    pub labels: &'a [u32],
}

/// Relationship (both boxes) or phrase (union box) matching.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum MatchMode {
    /// `overlap = min(IoU(sbj, gt_sbj), IoU(obj, gt_obj))` (AP_rel).
    Relationship,
    /// `overlap = IoU(sbj ∪ obj, gt_sbj ∪ gt_obj)` (phrase AP).
    Phrase,
}

/// TP flag of each candidate, in rank order (spec §3.4). A candidate is compared with every
/// GT triplet of its image whose subject and object labels equal its own (others count as
/// overlap 0·IoU, so an infinite IoU′ turns into NaN, as in the reference);
/// `ovmax = max overlap`, `jmax` its first index. TP iff `ovmax > 0.5` and GT `jmax` is not
/// yet taken; otherwise FP (no fallback). NaN anywhere → FP. `d3g` uses IoU′
/// ([`iou_rel_d3g`], f32), `clean` the standard IoU.
pub fn match_candidates(
    cands: &[Candidate],
    pred: Side<'_>,
    gts: &[Triplet],
    gt: Side<'_>,
    mode: MatchMode,
    protocol: Protocol,
) -> Vec<bool> {
    let ov = |a: &Box4, b: &Box4| -> f64 {
        match protocol {
            Protocol::D3g => iou_rel_d3g(&to_f32(a), &to_f32(b)) as f64,
            Protocol::Clean => iou(a, b),
        }
    };
    let union = |a: &Box4, b: &Box4| -> Box4 {
        match protocol {
            // the reference builds the union box on its f32 tensors
            Protocol::D3g => {
                let u = union_box(&to_f32(a), &to_f32(b));
                [u[0] as f64, u[1] as f64, u[2] as f64, u[3] as f64]
            }
            Protocol::Clean => union_box(a, b),
        }
    };
    // Box overlaps pred × GT (relationship mode) and the GT union boxes (phrase mode).
    let n_gt = gt.boxes.len();
    let box_ov: Vec<f64> = match mode {
        MatchMode::Relationship => pred
            .boxes
            .iter()
            .flat_map(|p| gt.boxes.iter().map(move |g| (p, g)))
            .map(|(p, g)| ov(p, g))
            .collect(),
        MatchMode::Phrase => Vec::new(),
    };
    let gt_union: Vec<Box4> = match mode {
        MatchMode::Phrase => gts
            .iter()
            .map(|g| union(&gt.boxes[g.subject], &gt.boxes[g.object]))
            .collect(),
        MatchMode::Relationship => Vec::new(),
    };
    // An entry whose labels differ counts as 0·overlap: exactly 0 unless the overlap is
    // ±inf or NaN, which IoU′ gives only for boxes under 4 px. Without such boxes only the
    // label-matching GT can change the outcome, so only those are visited.
    let tiny = |b: &Box4| b[2] - b[0] < 4.0 || b[3] - b[1] < 4.0;
    let exhaustive =
        protocol == Protocol::D3g && (pred.boxes.iter().any(tiny) || gt.boxes.iter().any(tiny));
    let mut by_labels: HashMap<(u32, u32), Vec<usize>> = HashMap::new();
    for (j, g) in gts.iter().enumerate() {
        by_labels
            .entry((gt.labels[g.subject], gt.labels[g.object]))
            .or_default()
            .push(j);
    }
    let all: Vec<usize> = (0..gts.len()).collect();
    let mut taken = vec![false; gts.len()];
    cands
        .iter()
        .map(|c| {
            let (s, o) = (c.triplet.subject, c.triplet.object);
            let cand_union = match mode {
                MatchMode::Phrase => union(&pred.boxes[s], &pred.boxes[o]),
                MatchMode::Relationship => [0.0; 4],
            };
            let visit: &[usize] = if exhaustive {
                &all
            } else {
                by_labels
                    .get(&(pred.labels[s], pred.labels[o]))
                    .map_or(&[], Vec::as_slice)
            };
            let mut best: Option<(usize, f64)> = None;
            for &j in visit {
                let g = &gts[j];
                let valid =
                    pred.labels[s] == gt.labels[g.subject] && pred.labels[o] == gt.labels[g.object];
                // clean overlaps are finite, so an invalid entry is exactly 0
                let v = if !valid && protocol == Protocol::Clean {
                    0.0
                } else {
                    let v = match mode {
                        MatchMode::Relationship => {
                            let a = box_ov[s * n_gt + g.subject];
                            let b = box_ov[o * n_gt + g.object];
                            // np.minimum / torch.min propagate NaN
                            if a.is_nan() || b.is_nan() {
                                f64::NAN
                            } else {
                                a.min(b)
                            }
                        }
                        MatchMode::Phrase => ov(&cand_union, &gt_union[j]),
                    };
                    if valid {
                        v
                    } else {
                        0.0 * v
                    }
                };
                if v.is_nan() {
                    return false;
                }
                if best.is_none_or(|(_, b)| v > b) {
                    best = Some((j, v));
                }
            }
            match best {
                Some((j, v)) if v > 0.5 && !taken[j] => {
                    taken[j] = true;
                    true
                }
                _ => false,
            }
        })
        .collect()
}

/// Number of GT triplets hit by the candidates at positions `< k` (spec §3.7): labels
/// equal and IoU ≥ 0.5 for both subject and object, not one-to-one. `d3g` uses the legacy
/// IoU″ ([`iou_legacy`]) and positions count both copies of each triplet (so K = 50 means
/// ≈ 25 relations, Q8); `clean` the standard IoU over the first K triplets.
pub fn recall_hits(
    cands: &[Candidate],
    k: usize,
    pred: Side<'_>,
    gts: &[Triplet],
    gt: Side<'_>,
    protocol: Protocol,
) -> usize {
    let hit = |a: &Box4, b: &Box4| match protocol {
        Protocol::D3g => iou_legacy(&to_f32(a), &to_f32(b)) >= 0.5,
        Protocol::Clean => iou(a, b) >= 0.5,
    };
    gts.iter()
        .filter(|g| {
            cands.iter().take_while(|c| c.position < k).any(|c| {
                let (s, o) = (c.triplet.subject, c.triplet.object);
                pred.labels[s] == gt.labels[g.subject]
                    && pred.labels[o] == gt.labels[g.object]
                    && hit(&pred.boxes[s], &gt.boxes[g.subject])
                    && hit(&pred.boxes[o], &gt.boxes[g.object])
            })
        })
        .count()
}

/// AP of the pooled, ranked candidates (spec §3.5, `get_ap`): `r_i = cumTP_i / (npos + ε_r)`,
/// `p_i = cumTP_i / max(cumTP_i + cumFP_i, f64::EPSILON)`, then all-point interpolation
/// ([`crate::voc::ap_all_point`]). `ε_r` is 1e−12 in `d3g` (Q6) and 0 in `clean`.
/// Returns the AP and the (recall, precision) point of every candidate; `None` when
/// `npos == 0` (the reference divides by zero there).
pub fn relation_ap(
    tp: impl IntoIterator<Item = bool>,
    npos: usize,
    recall_eps: f64,
) -> Option<(f64, Vec<f64>, Vec<f64>)> {
    if npos == 0 {
        return None;
    }
    let (mut ctp, mut cfp) = (0.0f64, 0.0f64);
    let mut rec = Vec::new();
    let mut prec = Vec::new();
    for t in tp {
        if t {
            ctp += 1.0;
        } else {
            cfp += 1.0;
        }
        rec.push(ctp / (npos as f64 + recall_eps));
        prec.push(ctp / (ctp + cfp).max(f64::EPSILON));
    }
    Some((crate::voc::ap_all_point(&rec, &prec), rec, prec))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn t(subject: usize, object: usize) -> Triplet {
        Triplet { subject, object }
    }

    #[test]
    fn gt_triplets_follow_the_reference_orientation() {
        // 0 blocked by 1 (1 lies on 0), 1 blocked by 2; pair (0, 2) set both ways.
        let g = vec![vec![0, 1, 1], vec![0, 0, 1], vec![1, 0, 0]];
        assert_eq!(gt_triplets(&g), vec![t(1, 0), t(0, 2), t(2, 1)]);
        assert!(gt_triplets(&[vec![0]]).is_empty());
    }

    #[test]
    fn both_ways_predictions() {
        // 1 lies on 0 with 0.95, 0 lies on 1 with 0.9
        let g = vec![vec![0.0, 0.95], vec![0.9, 0.0]];
        assert_eq!(pred_triplets(&g, 0.5, Protocol::D3g), vec![(t(0, 1), 0.9)]);
        assert_eq!(
            pred_triplets(&g, 0.5, Protocol::Clean),
            vec![(t(1, 0), 0.95)]
        );
        let g = vec![vec![0.0, 0.5], vec![0.3, 0.0]];
        assert!(pred_triplets(&g, 0.5, Protocol::D3g).is_empty());
    }

    #[test]
    fn d3g_duplication_keeps_half_of_top_k() {
        let triplets: Vec<(Triplet, f64)> = (0..5).map(|i| (t(i, 5), 1.0)).collect();
        let scores = [0.5, 0.9, 0.7, 0.8, 0.6, 1.0];
        let c = rank_candidates(&triplets, &scores, Protocol::D3g, Some(6), false);
        let order: Vec<usize> = c.iter().map(|c| c.triplet.subject).collect();
        assert_eq!(order, vec![1, 3, 2]);
        assert_eq!(
            c.iter().map(|c| c.position).collect::<Vec<_>>(),
            vec![1, 3, 5]
        );
        assert_eq!(c[0].score, (0.9f32 * 1.0f32) as f64);
        let c = rank_candidates(&triplets, &scores, Protocol::Clean, None, false);
        assert_eq!(c.len(), 5);
        assert_eq!(c[4].triplet.subject, 0);
        // tiny scores are dropped by d3g only
        let c = rank_candidates(&triplets, &[0.001; 6], Protocol::D3g, None, false);
        assert!(c.is_empty());
    }

    #[test]
    fn relation_ap_by_hand() {
        let (ap, r, p) = relation_ap([true, false, true, false], 2, 0.0).unwrap();
        assert_eq!(r, vec![0.5, 0.5, 1.0, 1.0]);
        assert_eq!(p, vec![1.0, 0.5, 2.0 / 3.0, 0.5]);
        assert_eq!(ap, 0.5 + 0.5 * (2.0 / 3.0));
        assert!(relation_ap([true], 0, 1e-12).is_none());
        let (ap, ..) = relation_ap([true], 1, 1e-12).unwrap();
        assert!(ap < 1.0 && ap > 1.0 - 1e-11);
    }
}
