//! Relationship metrics: AP_rel (`w_rel_mAP`), phrase AP (`w_phr_mAP`) and R@K, as the
//! OpenImages-style evaluation of the D3G reference computes them (spec §3), and their
//! clean variants.
//!
//! A triplet is (subject lies on object). Per image: GT triplets ([`gt_triplets`]),
//! predicted triplets ([`pred_triplets`]), ranked and cut ([`rank_candidates`]), matched
//! against the GT ([`match_candidates`]) and counted for recall ([`recall_hits`]). Over the
//! dataset: the candidates are pooled, sorted by score and integrated by [`relation_ap`].

use std::borrow::Cow;
use std::cell::RefCell;
use std::sync::OnceLock;

use rayon::prelude::*;
use std::collections::BinaryHeap;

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
pub fn pred_triplets(
    graph: &[Vec<f64>],
    edge_thresh: f64,
    protocol: Protocol,
) -> Vec<(Triplet, f64)> {
    let n = graph.len();
    let mut out = Vec::new();
    // Column x below the diagonal, gathered once per row.
    let mut column = vec![0.0; n];
    for x in 0..n {
        let below = &graph[x + 1..];
        let column = &mut column[..below.len()];
        for (c, row) in column.iter_mut().zip(below) {
            *c = row[x];
        }
        let right = &graph[x][x + 1..];
        // 64 pairs at a time: a mask of the pairs with an edge either way, then only those.
        for (chunk, (col, row)) in column.chunks(64).zip(right.chunks(64)).enumerate() {
            let mut mask = 0u64;
            for (i, (&x_on_y, &y_on_x)) in col.iter().zip(row).enumerate() {
                let edge = (x_on_y > edge_thresh) | (y_on_x > edge_thresh);
                mask |= u64::from(edge) << i;
            }
            while mask != 0 {
                let i = mask.trailing_zeros() as usize;
                mask &= mask - 1;
                let (x_on_y, y_on_x) = (col[i], row[i]);
                let y = x + 1 + 64 * chunk + i;
                let a = x_on_y > edge_thresh;
                let b = y_on_x > edge_thresh;
                let keep_xy = match protocol {
                    Protocol::D3g => a,
                    Protocol::Clean => a && (!b || x_on_y >= y_on_x),
                };
                // Otherwise y lies on x: the pair has an edge, and not x on y.
                let (subject, object, p) = if keep_xy {
                    (x, y, x_on_y)
                } else {
                    (y, x, y_on_x)
                };
                out.push((Triplet { subject, object }, p));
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
    // Only the first `returned` ranked triplets can be returned.
    let returned = match protocol {
        Protocol::D3g => top_k.unwrap_or(usize::MAX).min(2 * ranked.len()) / 2,
        Protocol::Clean => top_k.unwrap_or(usize::MAX).min(ranked.len()),
    };
    sort_first(&mut ranked, returned);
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

/// The `d3g` candidates of a predicted graph:
/// `rank_candidates(&pred_triplets(graph, edge_thresh, Protocol::D3g), scores,
/// Protocol::D3g, top_k, false)`, without listing every triplet.
///
/// The `d3g` score of a pair is `s_x·s_y` in f32, whatever its direction, and the cut keeps
/// the first `top_k / 2` triplets of the ranking (score descending, then the pair in
/// row-major order), of which those with score ≤ 1e−5 are dropped. So the pairs are
/// visited by descending score, each prediction's pairs with the lower-scored ones making
/// one row whose scores do not increase (f32 products are monotone), the rows merged by a
/// heap; the search stops at the first pair that scores below the worst of the triplets
/// kept so far (or at most 1e−5), which every pair left scores below too. It visits about
/// the pairs that score above the last one kept.
///
/// `order` is the order of the predictions by descending f32 score, ties by slot
/// ([`crate::relation_quality::ScoreOrders::by_f32`]).
pub(crate) fn rank_candidates_d3g(
    graph: &[Vec<f64>],
    edge_thresh: f64,
    scores: &[f64],
    order: &[usize],
    top_k: Option<usize>,
) -> Vec<Candidate> {
    let keep = top_k.unwrap_or(usize::MAX) / 2;
    let n = graph.len();
    if keep == 0 || n < 2 {
        return Vec::new();
    }
    assert!(u32::try_from(n).is_ok(), "2³² predictions or more");
    let s32: Vec<f32> = scores.iter().map(|&s| s as f32).collect();
    let score = |a: usize, b: usize| (s32[a] * s32[b]) as f64;
    // Row i holds the pairs (order[i], order[j]), j > i, by descending score. Each row
    // waits with its next pair in `rows`, the row of the highest-scored pair on top, so
    // that the pairs come out by descending score: (f32 score ascending key, row), and
    // the row's next j in `next`.
    // Row i + 1 scores at most s_{i+1}·s_{i+2} ≤ s_i·s_{i+1}, the first pair of row i: it
    // joins the heap when that pair comes out, not before.
    let ascending = |v: f64| !descending_f32(v as f32);
    let row_key =
        |i: usize, j: usize| u64::from(ascending(score(order[i], order[j]))) << 32 | i as u64;
    let mut next: Vec<u32> = (1..=n as u32).collect();
    let mut rows: BinaryHeap<u64> = BinaryHeap::with_capacity(n - 1);
    rows.push(row_key(0, 1));
    // The triplets kept so far, worst on top: (descending score, x, y) packed, with x < y
    // the pair; and the score of the worst once `keep` are kept.
    let pack = |v: f64, x: usize, y: usize| {
        u128::from(descending(v)) << 64 | (x as u128) << 32 | y as u128
    };
    let unpack = |key: u128| ((key >> 32) as u32 as usize, key as u32 as usize);
    let mut kept: BinaryHeap<u128> = BinaryHeap::with_capacity(keep.min(n.saturating_mul(n) / 2));
    let mut worst = f64::NEG_INFINITY;
    loop {
        let Some(mut top) = rows.peek_mut() else {
            break;
        };
        let i = (*top & u64::from(u32::MAX)) as usize;
        let j = next[i] as usize;
        let (a, b) = (order[i], order[j]);
        let v = score(a, b);
        // Every pair left scores at most v: none can enter once v is ≤ 1e-5 or below the
        // worst of `keep` kept triplets (an equal score can, with a lower pair).
        if !(v > 1e-5 && (kept.len() < keep || v >= worst)) {
            break;
        }
        if j + 1 < n {
            next[i] += 1;
            *top = row_key(i, j + 1);
            drop(top);
        } else {
            std::collections::binary_heap::PeekMut::pop(top);
        }
        if j == i + 1 && i + 2 < n {
            rows.push(row_key(i + 1, i + 2));
        }
        let (x, y) = (a.min(b), a.max(b));
        if !(graph[y][x] > edge_thresh || graph[x][y] > edge_thresh) {
            continue;
        }
        let key = pack(v, x, y);
        if kept.len() < keep {
            kept.push(key);
        } else if kept.peek().is_some_and(|&w| key < w) {
            kept.pop();
            kept.push(key);
        } else {
            continue;
        }
        if kept.len() == keep {
            let (wx, wy) = unpack(*kept.peek().expect("keep > 0 triplets kept"));
            worst = score(wx, wy);
        }
    }
    let mut ranked = kept.into_vec();
    ranked.sort_unstable();
    ranked
        .into_iter()
        .enumerate()
        .map(|(k, key)| {
            let (x, y) = unpack(key);
            let triplet = if graph[y][x] > edge_thresh {
                Triplet {
                    subject: x,
                    object: y,
                }
            } else {
                Triplet {
                    subject: y,
                    object: x,
                }
            };
            Candidate {
                triplet,
                score: score(x, y),
                // entry 2k is the background copy, 2k + 1 the "rel" copy
                position: 2 * k + 1,
            }
        })
        .collect()
}

/// [`descending`] for an f32.
pub(crate) fn descending_f32(score: f32) -> u32 {
    let bits = score.to_bits();
    !(if bits >> 31 == 1 {
        !bits
    } else {
        bits | 1 << 31
    })
}

/// An integer that orders scores as `f64::total_cmp` does, reversed (highest first).
pub(crate) fn descending(score: f64) -> u64 {
    let bits = score.to_bits();
    // Ascending in total_cmp order: negative values reversed, below the positive ones.
    !(if bits >> 63 == 1 {
        !bits
    } else {
        bits | 1 << 63
    })
}

/// Puts the first `k` entries of the stable descending sort by score of `ranked` in its
/// first `k` places (the other places are then meaningless): a full stable sort when `k`
/// covers most of it, else the k-th highest score is selected, the entries above it and
/// the first ones equal to it are picked in their order, and those are sorted (stably).
fn sort_first(ranked: &mut [(Triplet, f64)], k: usize) {
    if 2 * k >= ranked.len() {
        ranked.sort_by(|a, b| b.1.total_cmp(&a.1));
        return;
    }
    if k == 0 {
        return;
    }
    let key = descending;
    let mut keys: Vec<u64> = ranked.iter().map(|r| key(r.1)).collect();
    let (_, &mut kth, _) = keys.select_nth_unstable(k - 1);
    let above = keys[..k].iter().filter(|&&c| c < kth).count();
    let mut ties = k - above;
    let mut first: Vec<(Triplet, f64)> = Vec::with_capacity(k);
    for r in ranked.iter() {
        let c = key(r.1);
        if c < kth {
            first.push(*r);
        } else if c == kth && ties > 0 {
            first.push(*r);
            ties -= 1;
        }
    }
    first.sort_by(|a, b| b.1.total_cmp(&a.1));
    ranked[..k].copy_from_slice(&first);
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
///
/// To match several candidate lists against the same GT, build one [`RelationMatcher`].
pub fn match_candidates(
    cands: &[Candidate],
    pred: Side<'_>,
    gts: &[Triplet],
    gt: Side<'_>,
    mode: MatchMode,
    protocol: Protocol,
) -> Vec<bool> {
    RelationMatcher::new(pred, gts, gt, protocol).match_candidates(cands, mode)
}

/// The GT triplets of one image, indexed once for matching any number of candidate lists
/// against them ([`RelationMatcher::match_candidates`] gives exactly the flags of
/// [`match_candidates`]). The indices are built on first use, per [`MatchMode`].
///
/// Only a GT triplet whose overlap with the candidate is `> 0.5` can decide the outcome:
/// the candidate is a TP iff the first GT triplet of maximal overlap has an overlap above
/// 0.5 and is free. Under `clean` (standard IoU, never NaN) the matcher therefore looks
/// only at the GT triplets that can pass 0.5, and takes among them the one of maximal
/// overlap with the lowest index, which is the first maximum of the full scan:
/// * relationship mode: both boxes must overlap by more than 0.5, so the GT triplets
///   looked at are the pairs (subject GT, object GT) of the GT objects of the same label
///   that overlap the candidate's subject and object by more than 0.5, found in an index
///   of the GT triplets by (subject, object). Where those pairs outnumber the GT triplets
///   of the candidate's labels (many near-identical boxes), the triplets are scanned
///   instead;
/// * phrase mode: the GT union boxes of each label pair with more than a few triplets go
///   into a k-d tree, searched depth first (the higher bound first) by an upper bound of
///   the IoU of a subtree's boxes, skipping every subtree whose bound does not reach the
///   best overlap found (or 0.5, before one is found). The bound is the IoU of the candidate's union box with its
///   coordinates clamped to the subtree's ranges, raised by a relative 1e−9 for rounding;
///   a box outside the range where that covers the rounding (coordinates beyond 1e100, a
///   candidate area under 1e−100) is matched by the scan instead.
///
/// The work per candidate is then about the number of GT triplets it overlaps, instead of
/// the number of GT triplets of its labels. Under `d3g`, whose IoU′ can be NaN or infinite
/// and which keeps at most 50 candidates per image by default, the candidates scan the GT
/// triplets of their labels (or all of them, with degenerate boxes) as the reference does.
pub struct RelationMatcher<'a> {
    pred: Side<'a>,
    gts: &'a [Triplet],
    gt: Side<'a>,
    protocol: Protocol,
    /// The standard IoU of (prediction, GT object) pairs of agreeing labels, row-major by
    /// prediction, when the caller has it already.
    ious: Option<&'a [f64]>,
    groups: LabelGroups,
    relationship: OnceLock<RelationshipIndex<'a>>,
    phrase: OnceLock<PhraseIndex>,
    /// `d3g`: the IoU′ rows of the predictions met so far.
    d3g_rows: RefCell<OverlapRows>,
}

impl std::fmt::Debug for RelationMatcher<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RelationMatcher")
            .field("gt_triplets", &self.gts.len())
            .field("protocol", &self.protocol)
            .finish_non_exhaustive()
    }
}

impl<'a> RelationMatcher<'a> {
    /// The matcher of one image's GT triplets `gts` (indices into `gt`) for candidates
    /// indexing `pred`.
    pub fn new(pred: Side<'a>, gts: &'a [Triplet], gt: Side<'a>, protocol: Protocol) -> Self {
        Self::with_ious(pred, gts, gt, protocol, None)
    }

    /// As [`RelationMatcher::new`], with `ious[p * n_gt + g] = iou(pred p, GT g)` (the
    /// standard [`iou`]) already computed wherever the labels of p and g agree (other
    /// entries are not read).
    pub(crate) fn with_ious(
        pred: Side<'a>,
        gts: &'a [Triplet],
        gt: Side<'a>,
        protocol: Protocol,
        ious: Option<&'a [f64]>,
    ) -> Self {
        let groups = LabelGroups::new(
            gts.iter()
                .map(|g| (gt.labels[g.subject], gt.labels[g.object])),
        );
        Self {
            pred,
            gts,
            gt,
            protocol,
            ious,
            groups,
            relationship: OnceLock::new(),
            phrase: OnceLock::new(),
            d3g_rows: RefCell::default(),
        }
    }

    /// TP flag of each candidate, in rank order: [`match_candidates`] on this matcher's GT.
    ///
    /// Under `clean`, the GT triplet each candidate would take is found for long lists in
    /// parallel (it depends on the candidate alone); whether it is still free is then
    /// decided in rank order.
    pub fn match_candidates(&self, cands: &[Candidate], mode: MatchMode) -> Vec<bool> {
        let best: Vec<Option<usize>> = match self.protocol {
            Protocol::D3g => cands.iter().map(|c| self.best_d3g(c, mode)).collect(),
            Protocol::Clean => {
                let view = self.clean_view(mode);
                let best_of = |chunk: &[Candidate]| {
                    let mut stack = Vec::new();
                    chunk
                        .iter()
                        .map(|c| view.best(c, mode, &mut stack))
                        .collect::<Vec<_>>()
                };
                const CHUNK: usize = 1024;
                if cands.len() > CHUNK && rayon::current_num_threads() > 1 {
                    cands.par_chunks(CHUNK).flat_map_iter(best_of).collect()
                } else {
                    best_of(cands)
                }
            }
        };
        let mut taken = vec![false; self.gts.len()];
        best.into_iter()
            .map(|best| match best {
                Some(j) if !taken[j] => {
                    taken[j] = true;
                    true
                }
                _ => false,
            })
            .collect()
    }

    /// What the `clean` matching of `mode` reads, its index built.
    fn clean_view(&self, mode: MatchMode) -> CleanView<'_, 'a> {
        CleanView {
            pred: self.pred,
            gt: self.gt,
            gts: self.gts,
            groups: &self.groups,
            relationship: (mode == MatchMode::Relationship).then(|| self.relationship()),
            phrase: (mode == MatchMode::Phrase).then(|| self.phrase()),
        }
    }

    fn relationship(&self) -> &RelationshipIndex<'a> {
        self.relationship
            .get_or_init(|| RelationshipIndex::new(self))
    }

    fn phrase(&self) -> &PhraseIndex {
        self.phrase.get_or_init(|| PhraseIndex::new(self))
    }

    /// The reference scan (`d3g`): the GT triplet of the first maximal overlap, if that
    /// overlap is `> 0.5` and no overlap looked at is NaN. An entry whose labels differ
    /// counts as 0·overlap: exactly 0 unless the overlap is ±inf or NaN, which IoU′ gives
    /// only for boxes under 4 px. Without such boxes only the label-matching GT can change
    /// the outcome, so only those are visited.
    fn best_d3g(&self, c: &Candidate, mode: MatchMode) -> Option<usize> {
        let (pred, gt, gts) = (self.pred, self.gt, self.gts);
        let (s, o) = (c.triplet.subject, c.triplet.object);
        let mut rows = None;
        // Where the IoU′ rows of the subject and the object start in `box_ov`.
        let (mut s_row, mut o_row) = (0, 0);
        let (gt_union, exhaustive) = match mode {
            MatchMode::Relationship => {
                let r = self.relationship();
                let mut cache = self.d3g_rows.borrow_mut();
                // Without tiny boxes only the GT objects of the prediction's label are read.
                let only = (!r.exhaustive).then_some((pred.labels, gt.labels));
                s_row = cache.row(s, pred.boxes, gt.boxes, only);
                o_row = cache.row(o, pred.boxes, gt.boxes, only);
                rows = Some(cache);
                (&[][..], r.exhaustive)
            }
            MatchMode::Phrase => {
                let p = self.phrase();
                (p.gt_union.as_slice(), p.exhaustive)
            }
        };
        let box_ov: &[f64] = rows.as_ref().map_or(&[], |r| &r.ov);
        let cand_union = match mode {
            MatchMode::Phrase => union_d3g(&pred.boxes[s], &pred.boxes[o]),
            MatchMode::Relationship => [0.0; 4],
        };
        let mut best: Option<(usize, f64)> = None;
        let mut visit = |j: usize| -> bool {
            let g = &gts[j];
            let valid =
                pred.labels[s] == gt.labels[g.subject] && pred.labels[o] == gt.labels[g.object];
            let v = match mode {
                MatchMode::Relationship => {
                    let a = box_ov[s_row + g.subject];
                    let b = box_ov[o_row + g.object];
                    // np.minimum / torch.min propagate NaN
                    if a.is_nan() || b.is_nan() {
                        f64::NAN
                    } else {
                        a.min(b)
                    }
                }
                MatchMode::Phrase => iou_d3g(&cand_union, &gt_union[j]),
            };
            let v = if valid { v } else { 0.0 * v };
            if v.is_nan() {
                return false;
            }
            if best.is_none_or(|(_, b)| v > b) {
                best = Some((j, v));
            }
            true
        };
        if exhaustive {
            for j in 0..gts.len() {
                if !visit(j) {
                    return None;
                }
            }
        } else if let Some((_, group)) = self.groups.get(pred.labels[s], pred.labels[o]) {
            for &j in group {
                if !visit(j as usize) {
                    return None;
                }
            }
        }
        match best {
            Some((j, v)) if v > 0.5 => Some(j),
            _ => None,
        }
    }
}

/// What the `clean` matching reads, without the `d3g` row cache: shared by the threads
/// that look candidates up.
#[derive(Clone, Copy)]
struct CleanView<'m, 'a> {
    pred: Side<'a>,
    gt: Side<'a>,
    gts: &'a [Triplet],
    groups: &'m LabelGroups,
    relationship: Option<&'m RelationshipIndex<'a>>,
    phrase: Option<&'m PhraseIndex>,
}

impl CleanView<'_, '_> {
    /// The GT triplet a candidate would take in `mode`, if free.
    fn best(&self, c: &Candidate, mode: MatchMode, stack: &mut Vec<Bound>) -> Option<usize> {
        match mode {
            MatchMode::Relationship => self.best_relationship(c),
            MatchMode::Phrase => self.best_phrase(c, stack),
        }
    }

    /// `clean`, relationship mode: the first GT triplet of maximal
    /// `min(IoU(sbj, gt_sbj), IoU(obj, gt_obj))` among those of the candidate's labels, if
    /// that overlap is `> 0.5`.
    fn best_relationship(&self, c: &Candidate) -> Option<usize> {
        let (s, o) = (c.triplet.subject, c.triplet.object);
        let (_, group) = self.groups.get(self.pred.labels[s], self.pred.labels[o])?;
        let r = self
            .relationship
            .expect("the relationship index of the view");
        let n_gt = self.gt.boxes.len();
        let ov = r.ov.as_ref();
        let (near_s, near_o) = (r.near(s), r.near(o));
        let mut best: Option<(usize, f64)> = None;
        if near_s.len() * near_o.len() <= group.len() {
            // Every GT triplet with both overlaps > 0.5 is one of these pairs.
            for &gs in near_s {
                let a = ov[s * n_gt + gs as usize];
                for &go in near_o {
                    if let Some(j) = r.triplets.find(gs, go) {
                        let v = a.min(ov[o * n_gt + go as usize]);
                        if best.is_none_or(|(bj, bv)| v > bv || (v == bv && j < bj)) {
                            best = Some((j, v));
                        }
                    }
                }
            }
            best.map(|(j, _)| j)
        } else {
            for &j in group {
                let g = &self.gts[j as usize];
                let v = ov[s * n_gt + g.subject].min(ov[o * n_gt + g.object]);
                if best.is_none_or(|(_, b)| v > b) {
                    best = Some((j as usize, v));
                }
            }
            match best {
                Some((j, v)) if v > 0.5 => Some(j),
                _ => None,
            }
        }
    }

    /// `clean`, phrase mode: the first GT triplet of maximal `IoU(sbj ∪ obj, gt_sbj ∪
    /// gt_obj)` among those of the candidate's labels, if that overlap is `> 0.5`.
    fn best_phrase(&self, c: &Candidate, stack: &mut Vec<Bound>) -> Option<usize> {
        let (s, o) = (c.triplet.subject, c.triplet.object);
        let (k, group) = self.groups.get(self.pred.labels[s], self.pred.labels[o])?;
        let p = self.phrase.expect("the phrase index of the view");
        let cand_union = union_box(&self.pred.boxes[s], &self.pred.boxes[o]);
        if let Some(tree) = &p.trees[k] {
            if UnionTree::searchable(&cand_union, true) {
                return tree.best(&cand_union, stack).map(|(j, _)| j as usize);
            }
        }
        let mut best: Option<(usize, f64)> = None;
        for &j in group {
            let v = iou(&cand_union, &p.gt_union[j as usize]);
            if best.is_none_or(|(_, b)| v > b) {
                best = Some((j as usize, v));
            }
        }
        match best {
            Some((j, v)) if v > 0.5 => Some(j),
            _ => None,
        }
    }
}

/// IoU′ of the `d3g` protocol on the f32 boxes the reference holds.
fn iou_d3g(a: &Box4, b: &Box4) -> f64 {
    iou_rel_d3g(&to_f32(a), &to_f32(b)) as f64
}

/// The union box of the `d3g` protocol, built on the reference's f32 tensors.
fn union_d3g(a: &Box4, b: &Box4) -> Box4 {
    let u = union_box(&to_f32(a), &to_f32(b));
    [u[0] as f64, u[1] as f64, u[2] as f64, u[3] as f64]
}

/// Box overlaps for relationship matching.
struct RelationshipIndex<'a> {
    /// `clean`: `ov[p * n_gt + g]`, the IoU of prediction p and GT object g.
    ov: Cow<'a, [f64]>,
    /// `d3g`: some box is under 4 px, so every GT triplet is visited (an entry of other
    /// labels can then be NaN).
    exhaustive: bool,
    /// `clean`: for prediction p, `near_gt[near_start[p]..near_start[p + 1]]` are the GT
    /// objects of its label that it overlaps by more than 0.5, ascending.
    near_start: Vec<u32>,
    near_gt: Vec<u32>,
    /// `clean`: the GT triplets by (subject, object).
    triplets: TripletIndex,
}

impl<'a> RelationshipIndex<'a> {
    fn new(m: &RelationMatcher<'a>) -> Self {
        let (pred, gt) = (m.pred, m.gt);
        let n_gt = gt.boxes.len();
        match m.protocol {
            Protocol::D3g => Self {
                ov: Cow::Borrowed(&[]),
                exhaustive: has_tiny_box(pred.boxes) || has_tiny_box(gt.boxes),
                near_start: Vec::new(),
                near_gt: Vec::new(),
                triplets: TripletIndex::default(),
            },
            Protocol::Clean => {
                let ov: Cow<'a, [f64]> = match m.ious {
                    Some(ious) => Cow::Borrowed(ious),
                    None => Cow::Owned(
                        pred.boxes
                            .iter()
                            .flat_map(|p| gt.boxes.iter().map(move |g| iou(p, g)))
                            .collect(),
                    ),
                };
                let mut near_start = Vec::with_capacity(pred.boxes.len() + 1);
                let mut near_gt = Vec::new();
                near_start.push(0);
                for (p, &label) in pred.labels.iter().enumerate() {
                    let row = &ov[p * n_gt..(p + 1) * n_gt];
                    near_gt.extend(
                        (0..n_gt)
                            .filter(|&g| row[g] > 0.5 && gt.labels[g] == label)
                            .map(|g| g as u32),
                    );
                    near_start.push(near_gt.len() as u32);
                }
                Self {
                    ov,
                    exhaustive: false,
                    near_start,
                    near_gt,
                    triplets: TripletIndex::new(m.gts, n_gt),
                }
            }
        }
    }

    fn near(&self, p: usize) -> &[u32] {
        &self.near_gt[self.near_start[p] as usize..self.near_start[p + 1] as usize]
    }
}

/// The IoU′ of predictions and GT objects, one row (prediction) at a time, as the
/// candidates need them (`d3g` keeps few candidates per image, which involve few
/// predictions).
#[derive(Debug, Default)]
struct OverlapRows {
    /// The rows made so far, one after the other.
    ov: Vec<f64>,
    /// Where the row of each prediction starts in `ov` (`u32::MAX`: not made yet).
    start: Vec<u32>,
}

impl OverlapRows {
    /// Where the row of prediction p starts in `ov`, made first if need be. With
    /// `only = Some((pred_labels, gt_labels))`, the row holds the IoU′ of the GT objects
    /// of p's label only (0 elsewhere, for the caller not to read).
    fn row(
        &mut self,
        p: usize,
        pred: &[Box4],
        gt: &[Box4],
        only: Option<(&[u32], &[u32])>,
    ) -> usize {
        if self.start.is_empty() {
            self.start = vec![u32::MAX; pred.len()];
        }
        if self.start[p] == u32::MAX {
            self.start[p] = u32::try_from(self.ov.len()).expect("IoU′ rows under 2³² entries");
            let b = to_f32(&pred[p]);
            match only {
                None => self
                    .ov
                    .extend(gt.iter().map(|g| iou_rel_d3g(&b, &to_f32(g)) as f64)),
                Some((pred_labels, gt_labels)) => {
                    let label = pred_labels[p];
                    self.ov.extend(gt.iter().zip(gt_labels).map(|(g, &l)| {
                        if l == label {
                            iou_rel_d3g(&b, &to_f32(g)) as f64
                        } else {
                            0.0
                        }
                    }))
                }
            }
        }
        self.start[p] as usize
    }
}

/// Whether a box is under 4 px in width or height, where IoU′ can be NaN or infinite.
fn has_tiny_box(boxes: &[Box4]) -> bool {
    boxes.iter().any(|b| b[2] - b[0] < 4.0 || b[3] - b[1] < 4.0)
}

/// GT union boxes for phrase matching.
struct PhraseIndex {
    /// The union box of each GT triplet, as the protocol builds it.
    gt_union: Vec<Box4>,
    /// `d3g`: every GT triplet is visited (see [`RelationshipIndex`]).
    exhaustive: bool,
    /// `clean`: per label group of [`LabelGroups`], a tree of its union boxes when the
    /// group is large enough to pay for it.
    trees: Vec<Option<UnionTree>>,
}

impl PhraseIndex {
    fn new(m: &RelationMatcher<'_>) -> Self {
        let boxes = m.gt.boxes;
        match m.protocol {
            Protocol::D3g => Self {
                gt_union: m
                    .gts
                    .iter()
                    .map(|g| union_d3g(&boxes[g.subject], &boxes[g.object]))
                    .collect(),
                exhaustive: has_tiny_box(m.pred.boxes) || has_tiny_box(boxes),
                trees: Vec::new(),
            },
            Protocol::Clean => {
                let gt_union: Vec<Box4> = m
                    .gts
                    .iter()
                    .map(|g| union_box(&boxes[g.subject], &boxes[g.object]))
                    .collect();
                let trees = (0..m.groups.len())
                    .map(|k| {
                        let group = m.groups.group(k);
                        if group.len() > UnionTree::MIN_ITEMS {
                            UnionTree::new(
                                group.iter().map(|&j| (gt_union[j as usize], j)).collect(),
                            )
                        } else {
                            None
                        }
                    })
                    .collect();
                Self {
                    gt_union,
                    exhaustive: false,
                    trees,
                }
            }
        }
    }
}

/// GT triplet indices grouped by (subject label, object label); ascending within a group.
#[derive(Debug, Default)]
struct LabelGroups {
    keys: Vec<(u32, u32)>,
    /// Group k is `members[starts[k]..starts[k + 1]]`.
    starts: Vec<usize>,
    members: Vec<u32>,
}

impl LabelGroups {
    fn new(labels: impl Iterator<Item = (u32, u32)>) -> Self {
        // (subject label, object label, index) packed: distinct, so the unstable sort is
        // the stable one.
        let mut all: Vec<u128> = labels
            .zip(0u128..)
            .map(|((s, o), j)| u128::from(s) << 64 | u128::from(o) << 32 | j)
            .collect();
        all.sort_unstable();
        let key_of = |k: u128| ((k >> 64) as u32, (k >> 32) as u32);
        let mut out = Self::default();
        for (i, &k) in all.iter().enumerate() {
            if i == 0 || key_of(all[i - 1]) != key_of(k) {
                out.keys.push(key_of(k));
                out.starts.push(i);
            }
            out.members.push(k as u32);
        }
        out.starts.push(all.len());
        out
    }

    fn len(&self) -> usize {
        self.keys.len()
    }

    fn group(&self, k: usize) -> &[u32] {
        &self.members[self.starts[k]..self.starts[k + 1]]
    }

    /// The group of a label pair and its position, if any GT triplet has these labels.
    fn get(&self, subject: u32, object: u32) -> Option<(usize, &[u32])> {
        let k = self.keys.binary_search(&(subject, object)).ok()?;
        Some((k, self.group(k)))
    }
}

/// The GT triplets by (subject, object): for each pair, the lowest index of a triplet
/// with it (a repeated triplet ties with its first occurrence, which is the one a scan
/// keeps).
#[derive(Debug, Default)]
struct TripletIndex {
    /// The triplets with subject g are `objects[starts[g]..starts[g + 1]]` (ascending)
    /// with indices `index[..]`.
    starts: Vec<u32>,
    objects: Vec<u32>,
    index: Vec<u32>,
}

impl TripletIndex {
    fn new(gts: &[Triplet], n_gt: usize) -> Self {
        let mut all: Vec<(u32, u32, u32)> = gts
            .iter()
            .enumerate()
            .map(|(j, g)| (g.subject as u32, g.object as u32, j as u32))
            .collect();
        all.sort_unstable();
        all.dedup_by(|b, a| (a.0, a.1) == (b.0, b.1));
        let n = n_gt.max(all.last().map_or(0, |t| t.0 as usize + 1));
        let mut starts = vec![0u32; n + 1];
        for t in &all {
            starts[t.0 as usize + 1] += 1;
        }
        for g in 0..n {
            starts[g + 1] += starts[g];
        }
        Self {
            starts,
            objects: all.iter().map(|t| t.1).collect(),
            index: all.iter().map(|t| t.2).collect(),
        }
    }

    fn find(&self, subject: u32, object: u32) -> Option<usize> {
        let (a, b) = (
            self.starts[subject as usize] as usize,
            self.starts[subject as usize + 1] as usize,
        );
        let k = self.objects[a..b].binary_search(&object).ok()?;
        Some(self.index[a + k] as usize)
    }
}

/// A k-d tree over boxes (as points `[x1, y1, x2, y2]`) for the box of highest standard
/// IoU with a query box.
#[derive(Debug)]
struct UnionTree {
    boxes: Vec<Box4>,
    ids: Vec<u32>,
    nodes: Vec<TreeNode>,
}

/// The boxes `start..end` of a [`UnionTree`], with the bounds of each coordinate over
/// them; `left == NO_CHILD` for a leaf.
#[derive(Clone, Copy, Debug)]
struct TreeNode {
    lo: Box4,
    hi: Box4,
    start: u32,
    end: u32,
    left: u32,
    right: u32,
}

const NO_CHILD: u32 = u32::MAX;

impl UnionTree {
    /// Groups of at most this many boxes are scanned instead.
    const MIN_ITEMS: usize = 32;
    /// Boxes per leaf, at most.
    const LEAF: usize = 16;

    /// Whether the coordinates of `b` (a query or an item) lie in the range where
    /// [`iou_bound`] holds: magnitudes at most 1e100 and, for a query, an area of at least
    /// 1e−100.
    fn searchable(b: &Box4, query: bool) -> bool {
        b.iter().all(|v| v.abs() <= 1e100) && (!query || (b[2] - b[0]) * (b[3] - b[1]) >= 1e-100)
    }

    /// The tree of `items` (box, id), or `None` when a box lies outside the range of
    /// [`UnionTree::searchable`].
    fn new(mut items: Vec<(Box4, u32)>) -> Option<Self> {
        if !items.iter().all(|(b, _)| Self::searchable(b, false)) {
            return None;
        }
        let mut nodes = Vec::with_capacity(2 * items.len() / Self::LEAF + 1);
        Self::build(&mut items, 0, &mut nodes);
        Some(Self {
            boxes: items.iter().map(|i| i.0).collect(),
            ids: items.iter().map(|i| i.1).collect(),
            nodes,
        })
    }

    fn build(items: &mut [(Box4, u32)], offset: usize, nodes: &mut Vec<TreeNode>) -> u32 {
        let mut lo = [f64::INFINITY; 4];
        let mut hi = [f64::NEG_INFINITY; 4];
        for (b, _) in items.iter() {
            for k in 0..4 {
                lo[k] = lo[k].min(b[k]);
                hi[k] = hi[k].max(b[k]);
            }
        }
        let id = nodes.len() as u32;
        nodes.push(TreeNode {
            lo,
            hi,
            start: offset as u32,
            end: (offset + items.len()) as u32,
            left: NO_CHILD,
            right: NO_CHILD,
        });
        if items.len() > Self::LEAF {
            let dim = (0..4)
                .max_by(|&a, &b| (hi[a] - lo[a]).total_cmp(&(hi[b] - lo[b])))
                .unwrap_or(0);
            let mid = items.len() / 2;
            items.select_nth_unstable_by(mid, |a, b| a.0[dim].total_cmp(&b.0[dim]));
            let (l, r) = items.split_at_mut(mid);
            let left = Self::build(l, offset, nodes);
            let right = Self::build(r, offset + mid, nodes);
            nodes[id as usize].left = left;
            nodes[id as usize].right = right;
        }
        id
    }

    /// The box of highest `iou(q, box)` above 0.5, the lowest id among equal IoUs, as
    /// `(id, iou)`; `None` when no IoU is above 0.5. Depth first, the child of the higher
    /// bound first, skipping every subtree whose bound does not reach the best IoU found
    /// (or 0.5, before one is found): every box that could be the answer is looked at.
    /// `stack` is scratch space.
    fn best(&self, q: &Box4, stack: &mut Vec<Bound>) -> Option<(u32, f64)> {
        // Whether no box under a bound can be the answer.
        let beaten = |bound: f64, best: Option<(u32, f64)>| match best {
            None => bound <= 0.5,
            Some((_, v)) => bound < v,
        };
        let mut best: Option<(u32, f64)> = None;
        stack.clear();
        stack.push(Bound::new(iou_bound(q, &self.nodes[0]), 0));
        while let Some(Bound(bound, id)) = stack.pop() {
            if beaten(bound, best) {
                continue;
            }
            let node = &self.nodes[id as usize];
            if node.left == NO_CHILD {
                for i in node.start as usize..node.end as usize {
                    let v = iou(q, &self.boxes[i]);
                    let j = self.ids[i];
                    if v > 0.5 && best.is_none_or(|(bj, bv)| v > bv || (v == bv && j < bj)) {
                        best = Some((j, v));
                    }
                }
            } else {
                let [l, r] = [node.left, node.right]
                    .map(|child| Bound::new(iou_bound(q, &self.nodes[child as usize]), child));
                // The higher bound goes on top.
                let (low, high) = if l.0 > r.0 { (r, l) } else { (l, r) };
                for b in [low, high] {
                    if !beaten(b.0, best) {
                        stack.push(b);
                    }
                }
            }
        }
        best
    }
}

/// A subtree of a [`UnionTree`] waiting to be searched, with its IoU bound (a NaN bound,
/// which bounds nothing, counts as +∞).
#[derive(Clone, Copy, Debug)]
struct Bound(f64, u32);

impl Bound {
    fn new(bound: f64, node: u32) -> Self {
        Self(if bound.is_nan() { f64::INFINITY } else { bound }, node)
    }
}

/// An upper bound of `iou(a, b)` over the boxes b whose coordinates lie within the bounds
/// of `node`.
///
/// Moving one coordinate of b towards the same coordinate of a never lowers their IoU (a
/// left edge outside a only adds area, one inside adds more intersection than union), so
/// over a product of coordinate ranges the IoU is highest at c, the coordinates of a
/// clamped to the ranges; c is a valid box, since the ranges come from valid boxes. The
/// computed IoU is within 30 units of 2⁻⁵³ of the exact one, relatively, for the boxes
/// [`UnionTree::searchable`] admits, whenever the exact IoU exceeds 0.49 (no intermediate
/// result then underflows), so `iou(a, c)` plus a relative 1e−9 bounds the computed IoU
/// of every box of the node that could match.
fn iou_bound(a: &Box4, node: &TreeNode) -> f64 {
    // Finite coordinates and lo ≤ hi (UnionTree::searchable): clamp is max then min.
    let c: Box4 = std::array::from_fn(|k| a[k].clamp(node.lo[k], node.hi[k]));
    iou(a, &c) * (1.0 + 1e-9)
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
    let (rec, prec) = crate::voc::cumulative_pr(tp, npos as f64 + recall_eps);
    Some((crate::voc::ap_all_point(&rec, &prec), rec, prec))
}

/// The AP of [`relation_ap`] from the positions of the true positives in the ranked list
/// (ascending), without the curve.
pub(crate) fn relation_ap_of_positions(
    positions: &[u32],
    npos: usize,
    recall_eps: f64,
) -> Option<f64> {
    if npos == 0 {
        return None;
    }
    let (rec, prec) = crate::voc::tp_points(positions, npos as f64 + recall_eps);
    Some(crate::voc::ap_all_point(&rec, &prec))
}

/// The prediction indices in two orders: by descending score (`by_f64`, the order of
/// [`crate::relation_quality::sort_by_score`]), and by descending score rounded to f32 (`by_f32`, the order of the
/// `d3g` relation ranking); ties by index in both.
#[derive(Debug)]
pub(crate) struct ScoreOrders {
    pub(crate) by_f64: Vec<usize>,
    pub(crate) by_f32: Vec<usize>,
}

/// Both [`ScoreOrders`] of `pred_scores` (no NaN), from one sort: the f32 order sorts
/// (f32 key, index) packed in a u64; rounding to f32 keeps the order (`total_cmp`'s, -0.0
/// below +0.0), so in the f64 order the scores of one f32 value come one after the other,
/// and each such run is put in f64 order.
pub(crate) fn score_orders(pred_scores: &[f64]) -> ScoreOrders {
    let n = pred_scores.len();
    assert!(u32::try_from(n).is_ok(), "2³² predictions or more");
    // (descending f32 key, index): distinct, so the unstable sort is the stable one.
    let mut keys: Vec<u64> = pred_scores
        .iter()
        .zip(0u64..)
        .map(|(&s, i)| u64::from(descending_f32(s as f32)) << 32 | i)
        .collect();
    keys.sort_unstable();
    let by_f32: Vec<usize> = keys.iter().map(|&k| k as u32 as usize).collect();
    let mut by_f64 = by_f32.clone();
    let mut start = 0;
    while start < n {
        let f32_key = keys[start] >> 32;
        let end = start
            + keys[start..]
                .iter()
                .position(|&k| k >> 32 != f32_key)
                .unwrap_or(n - start);
        if end - start > 1 {
            by_f64[start..end].sort_unstable_by_key(|&i| (descending(pred_scores[i]), i));
        }
        start = end;
    }
    ScoreOrders { by_f64, by_f32 }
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
    fn d3g_ranking_without_the_triplet_list_equals_the_full_ranking() {
        let mut next = crate::testutil::lcg(0x9e37_79b9_7f4a_7c15);
        for case in 0..3000 {
            let n = next(30) as usize;
            // Few distinct scores and probabilities: many ties, zeros and -0.0.
            let levels = 1 + next(12);
            let scores: Vec<f64> = (0..n)
                .map(|_| match next(levels + 2) {
                    0 => -0.0,
                    v => (v - 1) as f64 / levels as f64,
                })
                .collect();
            let density = next(10);
            let graph: Vec<Vec<f64>> = (0..n)
                .map(|_| {
                    (0..n)
                        .map(|_| if next(10) < density { 0.75 } else { 0.5 })
                        .collect()
                })
                .collect();
            let top_k = match case % 5 {
                0 => None,
                1 => Some(1 + next(3) as usize),
                _ => Some(1 + next(120) as usize),
            };
            let want = rank_candidates(
                &pred_triplets(&graph, 0.5, Protocol::D3g),
                &scores,
                Protocol::D3g,
                top_k,
                false,
            );
            let orders = score_orders(&scores);
            let got = rank_candidates_d3g(&graph, 0.5, &scores, &orders.by_f32, top_k);
            assert_eq!(got, want, "case {case}: scores {scores:?}, top_k {top_k:?}");
        }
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

    #[test]
    fn relation_ap_of_positions_is_relation_ap() {
        let mut next = crate::testutil::lcg(0x7a11_0fc0_ffee);
        for case in 0..2000 {
            let density = next(5);
            let tp: Vec<bool> = (0..next(70)).map(|_| next(4) < density).collect();
            let npos = tp.iter().filter(|&&t| t).count() + next(4) as usize;
            let positions: Vec<u32> = (0..tp.len() as u32).filter(|&i| tp[i as usize]).collect();
            for eps in [0.0, 1e-12] {
                let want = relation_ap(tp.iter().copied(), npos, eps).map(|a| a.0.to_bits());
                let got = relation_ap_of_positions(&positions, npos, eps).map(f64::to_bits);
                assert_eq!(got, want, "case {case}: {tp:?}, npos {npos}, eps {eps}");
            }
        }
    }
}
