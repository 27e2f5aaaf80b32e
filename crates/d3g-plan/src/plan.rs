//! Grasp planning on a predicted dependency graph: which objects are free now, and the
//! shortest removal sequence that frees a target.
//!
//! Convention (the project's, everywhere): `prob[i][j]` is the probability that object i is **blocked
//! by** object j (j lies on i, pick j first). An object is free when no kept edge leaves its
//! row. To free a target, every object it is transitively blocked by must go first — that
//! set is the shortest possible sequence — and it is emitted in a topological order (each
//! blocker before what it blocks; among the objects ready at a step, the smallest id first).
//!
//! # Cycle breaking
//!
//! A predicted graph may be cyclic (a lies on b and b lies on a), and a pick order needs an
//! acyclic one, so some edges are dropped and reported. The rule is greedy: the edges are
//! ranked from strongest to weakest — higher probability first; among equal probabilities
//! the larger (blocked, blocker) pair first, so the smallest pair counts as the weakest —
//! and taken in that order; each is kept unless it would close a cycle with the edges kept
//! before it, in which case it is dropped. Therefore
//! - the kept edges are acyclic, and an acyclic graph loses nothing;
//! - every dropped edge is the weakest edge of a cycle whose other edges are all kept, so
//!   the dropped set is minimal: restoring any one dropped edge makes a cycle again (and
//!   of the two edges between objects lying on each other, exactly one stays);
//! - a single simple cycle loses exactly its weakest edge.
//!
//! It is a heuristic: the dropped set is not necessarily a minimum feedback arc set, of
//! either size or total probability (finding one is NP-hard). Dropped edges are reported
//! in the order the rule meets them, strongest first.
//!
//! Cost: edges between strongly connected components lie on no cycle and are kept without
//! a look (Tarjan's algorithm, O(V + E)). Inside a component of k objects and m edges,
//! "would this edge close a cycle" is answered, whichever bound is smaller, either by a
//! depth-first search of the kept edges (O(k + m) per edge, O(m (k + m)) in all) or from
//! a transitive closure kept in bitsets (O(1) per edge; each update adds pairs to the
//! closure, which has at most k² of them, so O(m + k³ / 64) word operations and k² / 4
//! bytes in all); ranking costs O(m log m). 1,000 objects that all block each other (one
//! component of 999,000 edges) are planned in well under a tenth of a second
//! (`benches/plan.rs`).
//!
//! A prediction file's `edges` and `free` lists are derived data: planning always recomputes
//! them from `edge_probs`, and [`stored_list_disagreements`] says where the stored lists
//! contradict it (`d3g plan` prints that as a warning naming the file). Every probability and
//! score in the file, its thresholds included, must be finite and in [0, 1] (an edge
//! threshold in (0, 1]); anything else is an error naming the entry.

use std::cmp::Reverse;
use std::collections::{BTreeSet, BinaryHeap};

use pathfinding::prelude::bfs_reach;
use serde::{Deserialize, Serialize};

use crate::error::PlanError;
use crate::prediction::{Edge, PredictionFile};

fn check_thresholds(score_thresh: f64, edge_thresh: f64) -> Result<(), PlanError> {
    if !(score_thresh.is_finite() && (0.0..=1.0).contains(&score_thresh)) {
        return Err(PlanError::BadThreshold {
            name: "score_thresh",
            value: score_thresh,
            range: "[0, 1]",
        });
    }
    if !(edge_thresh.is_finite() && edge_thresh > 0.0 && edge_thresh <= 1.0) {
        return Err(PlanError::BadThreshold {
            name: "edge_thresh",
            value: edge_thresh,
            range: "(0, 1]",
        });
    }
    Ok(())
}

/// The plan for one target.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TargetPlan {
    /// The target object id.
    pub target: usize,
    /// Objects to remove first, in order (every blocker before what it blocks).
    pub removals: Vec<usize>,
}

/// Result of `d3g plan`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Plan {
    /// Objects that pass the score threshold.
    pub objects: Vec<usize>,
    /// Kept edges after cycle breaking.
    pub edges: Vec<Edge>,
    /// Objects with nothing on them: pick any of these now.
    pub free_now: Vec<usize>,
    /// Edges dropped to break cycles, in the order they were dropped: strongest first
    /// (see the module docs).
    pub dropped_edges: Vec<Edge>,
    /// The removal sequence for `--target`, when asked.
    pub target: Option<TargetPlan>,
}

/// Thresholds of planning.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlanConfig {
    /// Objects below this score are ignored.
    pub score_thresh: f64,
    /// Edges below this probability are ignored.
    pub edge_thresh: f64,
}

/// Plans on a prediction file (objects indexed as in `pred.objects`). The plan comes from
/// `edge_probs` alone; the file's own thresholds, its scores and the probabilities of its
/// `edges` list must be valid too.
pub fn plan_prediction(
    pred: &PredictionFile,
    cfg: &PlanConfig,
    target: Option<usize>,
) -> Result<Plan, PlanError> {
    check_thresholds(pred.score_thresh, pred.edge_thresh)?;
    if let Some((index, e)) = pred
        .edges
        .iter()
        .enumerate()
        .find(|(_, e)| !(0.0..=1.0).contains(&e.prob))
    {
        return Err(PlanError::BadEdgeProbability {
            index,
            value: e.prob,
        });
    }
    let scores: Vec<f64> = pred.objects.iter().map(|o| o.score).collect();
    plan(&scores, &pred.edge_probs, cfg, target)
}

/// Where the `edges` and `free` lists stored in `pred` contradict its `edge_probs` at its
/// own `edge_thresh` (from which `d3g predict` derives them), one sentence each; empty when
/// they agree. Both lists are compared as sets.
pub fn stored_list_disagreements(pred: &PredictionFile) -> Vec<String> {
    let n = pred.edge_probs.len();
    let t = pred.edge_thresh;
    let p = |i: usize, j: usize| pred.edge_probs.get(i).and_then(|r| r.get(j)).copied();
    let derived: BTreeSet<(usize, usize)> = (0..n)
        .flat_map(|i| (0..n).map(move |j| (i, j)))
        .filter(|&(i, j)| i != j && p(i, j).is_some_and(|v| v >= t))
        .collect();
    let mut out = Vec::new();
    let mut stored = BTreeSet::new();
    for e in &pred.edges {
        let key = (e.blocked, e.blocker);
        if !stored.insert(key) {
            continue;
        }
        match p(e.blocked, e.blocker) {
            Some(v) if !derived.contains(&key) => out.push(format!(
                "edges lists {} blocked by {}, but edge_probs[{}][{}] = {v} is below edge_thresh {t}",
                e.blocked, e.blocker, e.blocked, e.blocker
            )),
            Some(v) if v != e.prob => out.push(format!(
                "edges gives {} blocked by {} p = {}, but edge_probs[{}][{}] = {v}",
                e.blocked, e.blocker, e.prob, e.blocked, e.blocker
            )),
            Some(_) => {}
            None => out.push(format!(
                "edges lists {} blocked by {}, which edge_probs does not have",
                e.blocked, e.blocker
            )),
        }
    }
    for &(i, j) in derived.difference(&stored) {
        out.push(format!(
            "edges lacks {i} blocked by {j}, though edge_probs[{i}][{j}] = {} reaches edge_thresh {t}",
            pred.edge_probs[i][j]
        ));
    }
    let free: BTreeSet<usize> = (0..n)
        .filter(|&i| !derived.iter().any(|&(b, _)| b == i))
        .collect();
    let listed: BTreeSet<usize> = pred.free.iter().copied().collect();
    for i in listed.difference(&free) {
        out.push(format!("free lists {i}, which edge_probs says is blocked"));
    }
    for i in free.difference(&listed) {
        out.push(format!(
            "free lacks {i}, which nothing blocks in edge_probs"
        ));
    }
    out
}

/// Plans on raw scores and an edge-probability matrix (`prob[i][j]`: i blocked by j).
/// Thresholds, scores and probabilities must be finite and in range (a NaN threshold would
/// make every object look free).
pub fn plan(
    scores: &[f64],
    prob: &[Vec<f64>],
    cfg: &PlanConfig,
    target: Option<usize>,
) -> Result<Plan, PlanError> {
    check_thresholds(cfg.score_thresh, cfg.edge_thresh)?;
    let n = scores.len();
    if prob.len() != n || prob.iter().any(|r| r.len() != n) {
        return Err(PlanError::RaggedGraph {
            rows: prob.len(),
            cols: prob.iter().map(Vec::len).collect(),
            objects: n,
        });
    }
    if let Some((object, &value)) = scores
        .iter()
        .enumerate()
        .find(|(_, v)| !(0.0..=1.0).contains(*v))
    {
        return Err(PlanError::BadScore { object, value });
    }
    for (row, r) in prob.iter().enumerate() {
        for (col, &value) in r.iter().enumerate() {
            if !(0.0..=1.0).contains(&value) {
                return Err(PlanError::BadProbability { row, col, value });
            }
        }
    }
    let objects: Vec<usize> = (0..n).filter(|&i| scores[i] >= cfg.score_thresh).collect();
    let kept: BTreeSet<usize> = objects.iter().copied().collect();
    // blocked_by[i] = the blockers j of i, ascending.
    let mut blocked_by: Vec<Vec<usize>> = vec![Vec::new(); n];
    for &i in &objects {
        blocked_by[i] = objects
            .iter()
            .copied()
            .filter(|&j| i != j && prob[i][j] >= cfg.edge_thresh)
            .collect();
    }
    let dropped_edges = break_cycles(&objects, &mut blocked_by, prob);
    let edges = objects
        .iter()
        .flat_map(|&i| blocked_by[i].iter().map(move |&j| (i, j)))
        .map(|(i, j)| Edge {
            blocked: i,
            blocker: j,
            prob: prob[i][j],
        })
        .collect();
    let free_now = objects
        .iter()
        .copied()
        .filter(|&i| blocked_by[i].is_empty())
        .collect();
    let target = match target {
        None => None,
        Some(t) if !kept.contains(&t) => {
            return Err(PlanError::UnknownTarget {
                target: t,
                kept: objects,
            })
        }
        Some(t) => Some(TargetPlan {
            target: t,
            removals: removal_sequence(t, &blocked_by),
        }),
    };
    Ok(Plan {
        objects,
        edges,
        free_now,
        dropped_edges,
        target,
    })
}

/// Sort key of the edge "i blocked by j": ascending keys rank strongest first (higher
/// probability, then the larger pair). Edge probabilities are at least the edge threshold,
/// so positive and finite, and their bit patterns order like their values.
type RankKey = (Reverse<u64>, Reverse<usize>, Reverse<usize>);

fn rank_key(prob: &[Vec<f64>], i: usize, j: usize) -> RankKey {
    debug_assert!(prob[i][j] > 0.0 && prob[i][j].is_finite());
    (Reverse(prob[i][j].to_bits()), Reverse(i), Reverse(j))
}

/// Drops edges until `blocked_by` is acyclic, by the greedy rule of the module docs, one
/// strongly connected component at a time; returns the dropped edges, strongest first.
fn break_cycles(objects: &[usize], blocked_by: &mut [Vec<usize>], prob: &[Vec<f64>]) -> Vec<Edge> {
    let (component, count) = strong_components(objects, blocked_by);
    let mut members: Vec<Vec<usize>> = vec![Vec::new(); count];
    for &i in objects {
        members[component[i]].push(i);
    }
    let mut local = vec![usize::MAX; blocked_by.len()];
    let mut dropped: Vec<RankKey> = Vec::new();
    for nodes in members.iter().filter(|m| m.len() > 1) {
        let c = component[nodes[0]];
        for (l, &i) in nodes.iter().enumerate() {
            local[i] = l;
        }
        let mut edges: Vec<RankKey> = Vec::new();
        for &i in nodes {
            let inside = blocked_by[i].iter().filter(|&&j| component[j] == c);
            edges.extend(inside.map(|&j| rank_key(prob, i, j)));
        }
        edges.sort_unstable();
        let ranked: Vec<(usize, usize)> = edges
            .iter()
            .map(|&(_, Reverse(i), Reverse(j))| (local[i], local[j]))
            .collect();
        let kept = keep_acyclic(nodes.len(), &ranked);
        // The dropped pairs, as a bitset over (local blocked, local blocker).
        let k = nodes.len();
        let mut gone = vec![0u64; k * k.div_ceil(64)];
        for ((key, &(li, lj)), _) in edges
            .iter()
            .zip(&ranked)
            .zip(&kept)
            .filter(|(_, keep)| !**keep)
        {
            let bit = li * k + lj;
            gone[bit / 64] |= 1 << (bit % 64);
            dropped.push(*key);
        }
        for &i in nodes {
            let li = local[i] * k;
            blocked_by[i].retain(|&j| {
                component[j] != c || {
                    let bit = li + local[j];
                    gone[bit / 64] >> (bit % 64) & 1 == 0
                }
            });
        }
    }
    // Each component's are in order already; this merges them.
    dropped.sort_unstable();
    dropped
        .into_iter()
        .map(|(_, Reverse(blocked), Reverse(blocker))| Edge {
            blocked,
            blocker,
            prob: prob[blocked][blocker],
        })
        .collect()
}

/// Tarjan's strongly connected components of the graph `objects` → `blocked_by`
/// (iterative, O(V + E)): the component of each node (`usize::MAX` for ids not in
/// `objects`) and the number of components.
fn strong_components(objects: &[usize], blocked_by: &[Vec<usize>]) -> (Vec<usize>, usize) {
    const NONE: usize = usize::MAX;
    let n = blocked_by.len();
    let mut index = vec![NONE; n];
    let mut low = vec![0; n];
    let mut on_stack = vec![false; n];
    let mut component = vec![NONE; n];
    let mut stack = Vec::new();
    // (node, position of its next successor to visit)
    let mut calls: Vec<(usize, usize)> = Vec::new();
    let mut next_index = 0;
    let mut count = 0;
    for &root in objects {
        if index[root] != NONE {
            continue;
        }
        index[root] = next_index;
        low[root] = next_index;
        next_index += 1;
        stack.push(root);
        on_stack[root] = true;
        calls.push((root, 0));
        while let Some(&(v, pos)) = calls.last() {
            if let Some(&w) = blocked_by[v].get(pos) {
                if let Some(top) = calls.last_mut() {
                    top.1 += 1;
                }
                if index[w] == NONE {
                    index[w] = next_index;
                    low[w] = next_index;
                    next_index += 1;
                    stack.push(w);
                    on_stack[w] = true;
                    calls.push((w, 0));
                } else if on_stack[w] {
                    low[v] = low[v].min(index[w]);
                }
                continue;
            }
            calls.pop();
            if let Some(&(parent, _)) = calls.last() {
                low[parent] = low[parent].min(low[v]);
            }
            if low[v] == index[v] {
                while let Some(w) = stack.pop() {
                    on_stack[w] = false;
                    component[w] = count;
                    if w == v {
                        break;
                    }
                }
                count += 1;
            }
        }
    }
    (component, count)
}

/// "Does `from` reach `to`" on a growing set of kept edges.
trait Reachability {
    fn reaches(&mut self, from: usize, to: usize) -> bool;
    /// Adds the edge `from` → `to` (which closes no cycle).
    fn add(&mut self, from: usize, to: usize);
}

/// The greedy rule on `k` nodes, edges `(blocked, blocker)` strongest first: whether each
/// is kept. Picks the reachability structure with the smaller cost bound (module docs).
fn keep_acyclic(k: usize, ranked: &[(usize, usize)]) -> Vec<bool> {
    let (k128, m) = (k as u128, ranked.len() as u128);
    if m * (k128 + m) <= m + k128 * k128 * k128 / 64 {
        greedy(Search::new(k), ranked)
    } else {
        greedy(Closure::new(k), ranked)
    }
}

fn greedy(mut kept: impl Reachability, ranked: &[(usize, usize)]) -> Vec<bool> {
    ranked
        .iter()
        .map(|&(i, j)| {
            let keep = !kept.reaches(j, i);
            if keep {
                kept.add(i, j);
            }
            keep
        })
        .collect()
}

/// Kept edges as adjacency lists, queried by depth-first search.
struct Search {
    succ: Vec<Vec<usize>>,
    seen: Vec<u32>,
    round: u32,
    stack: Vec<usize>,
}

impl Search {
    fn new(k: usize) -> Self {
        Self {
            succ: vec![Vec::new(); k],
            seen: vec![0; k],
            round: 0,
            stack: Vec::new(),
        }
    }
}

impl Reachability for Search {
    fn reaches(&mut self, from: usize, to: usize) -> bool {
        if self.round == u32::MAX {
            self.seen.fill(0);
            self.round = 0;
        }
        self.round += 1;
        self.stack.clear();
        self.stack.push(from);
        self.seen[from] = self.round;
        while let Some(i) = self.stack.pop() {
            if i == to {
                return true;
            }
            for &j in &self.succ[i] {
                if self.seen[j] != self.round {
                    self.seen[j] = self.round;
                    self.stack.push(j);
                }
            }
        }
        false
    }

    fn add(&mut self, from: usize, to: usize) {
        self.succ[from].push(to);
    }
}

/// The transitive closure of the kept edges as bitsets: row x of `desc` holds what x
/// reaches, row x of `anc` what reaches x (x itself excluded).
struct Closure {
    words: usize,
    desc: Vec<u64>,
    anc: Vec<u64>,
    /// Scratch rows of [`Closure::add`].
    sources: Vec<u64>,
    targets: Vec<u64>,
    gain_desc: Vec<u64>,
    gain_anc: Vec<u64>,
}

impl Closure {
    fn new(k: usize) -> Self {
        let words = k.div_ceil(64);
        Self {
            words,
            desc: vec![0; k * words],
            anc: vec![0; k * words],
            sources: vec![0; words],
            targets: vec![0; words],
            gain_desc: vec![0; words],
            gain_anc: vec![0; words],
        }
    }
}

/// ORs `add` into every row of `rows` (of `add.len()` words) named by a set bit of `which`.
fn or_rows(rows: &mut [u64], which: &[u64], add: &[u64]) {
    let words = add.len();
    for (w, &bits) in which.iter().enumerate() {
        let mut bits = bits;
        while bits != 0 {
            let x = w * 64 + bits.trailing_zeros() as usize;
            bits &= bits - 1;
            for (r, a) in rows[x * words..(x + 1) * words].iter_mut().zip(add) {
                *r |= a;
            }
        }
    }
}

impl Reachability for Closure {
    fn reaches(&mut self, from: usize, to: usize) -> bool {
        self.desc[from * self.words + to / 64] >> (to % 64) & 1 == 1
    }

    /// The new pairs are (x, y) for x in sources = anc(from) ∪ {from} and y in
    /// targets = desc(to) ∪ {to}. An x that already reaches `to` already reaches all of
    /// targets, and a y already reached from `from` is already reached from all of
    /// sources, so only the other rows change — and each of them gains a pair.
    fn add(&mut self, from: usize, to: usize) {
        if self.reaches(from, to) {
            return;
        }
        let w = self.words;
        let (from_row, to_row) = (from * w..(from + 1) * w, to * w..(to + 1) * w);
        self.sources.copy_from_slice(&self.anc[from_row.clone()]);
        self.sources[from / 64] |= 1 << (from % 64);
        self.targets.copy_from_slice(&self.desc[to_row.clone()]);
        self.targets[to / 64] |= 1 << (to % 64);
        for k in 0..w {
            self.gain_desc[k] = self.sources[k] & !self.anc[to_row.start + k];
            self.gain_anc[k] = self.targets[k] & !self.desc[from_row.start + k];
        }
        or_rows(&mut self.desc, &self.gain_desc, &self.targets);
        or_rows(&mut self.anc, &self.gain_anc, &self.sources);
    }
}

/// Every object `target` is transitively blocked by, blockers first; among the objects
/// ready at a step the smallest id first (Kahn's algorithm with a min-heap, O(E log V)),
/// so the output is deterministic. `blocked_by` must be acyclic.
fn removal_sequence(target: usize, blocked_by: &[Vec<usize>]) -> Vec<usize> {
    let needed: Vec<usize> = bfs_reach(target, |&i| blocked_by[i].iter().copied())
        .filter(|&i| i != target)
        .collect();
    // pending[i]: blockers of i not removed yet (all of them are needed too);
    // blocks[j]: the needed objects j blocks.
    let mut pending = vec![0usize; blocked_by.len()];
    let mut blocks: Vec<Vec<usize>> = vec![Vec::new(); blocked_by.len()];
    for &i in &needed {
        pending[i] = blocked_by[i].len();
        for &j in &blocked_by[i] {
            blocks[j].push(i);
        }
    }
    let mut ready: BinaryHeap<Reverse<usize>> = needed
        .iter()
        .copied()
        .filter(|&i| pending[i] == 0)
        .map(Reverse)
        .collect();
    let mut order = Vec::with_capacity(needed.len());
    while let Some(Reverse(j)) = ready.pop() {
        order.push(j);
        for &i in &blocks[j] {
            pending[i] -= 1;
            if pending[i] == 0 {
                ready.push(Reverse(i));
            }
        }
    }
    debug_assert_eq!(
        order.len(),
        needed.len(),
        "the graph is acyclic after break_cycles"
    );
    order
}

/// Human-readable summary of a plan.
pub fn render_text(plan: &Plan, names: &dyn Fn(usize) -> String) -> String {
    let list = |ids: &[usize]| ids.iter().map(|&i| names(i)).collect::<Vec<_>>().join(", ");
    let mut out = format!(
        "objects: {}\nfree to pick now: {}\n",
        plan.objects.len(),
        list(&plan.free_now)
    );
    for e in &plan.dropped_edges {
        out.push_str(&format!(
            "cycle broken: dropped edge {} blocked by {} (p = {:.3})\n",
            names(e.blocked),
            names(e.blocker),
            e.prob
        ));
    }
    if let Some(t) = &plan.target {
        if t.removals.is_empty() {
            out.push_str(&format!(
                "target {} is free: pick it now\n",
                names(t.target)
            ));
        } else {
            out.push_str(&format!(
                "to free target {}: remove {} ({} pick{}), then pick it\n",
                names(t.target),
                list(&t.removals),
                t.removals.len(),
                if t.removals.len() == 1 { "" } else { "s" }
            ));
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    const CFG: PlanConfig = PlanConfig {
        score_thresh: 0.5,
        edge_thresh: 0.5,
    };

    /// `edges` = (blocked, blocker, prob).
    fn graph(n: usize, edges: &[(usize, usize, f64)]) -> Vec<Vec<f64>> {
        let mut g = vec![vec![0.0; n]; n];
        for &(i, j, p) in edges {
            g[i][j] = p;
        }
        g
    }

    /// Every blocker of a removed object (within the sequence) comes before it.
    fn assert_topological(seq: &[usize], g: &[Vec<f64>]) {
        for (pos, &i) in seq.iter().enumerate() {
            for (later, &j) in seq.iter().enumerate() {
                if g[i][j] >= 0.5 {
                    assert!(later < pos, "{j} blocks {i} but comes after it in {seq:?}");
                }
            }
        }
    }

    #[test]
    fn chain_removes_everything_above_top_first() {
        // 0 under 1 under 2 under 3: 0 blocked by 1, 1 by 2, 2 by 3.
        let g = graph(4, &[(0, 1, 0.9), (1, 2, 0.8), (2, 3, 0.7)]);
        let p = plan(&[0.9; 4], &g, &CFG, Some(0)).unwrap();
        assert_eq!(p.free_now, vec![3]);
        assert_eq!(p.target.as_ref().unwrap().removals, vec![3, 2, 1]);
        assert!(p.dropped_edges.is_empty());
        let p = plan(&[0.9; 4], &g, &CFG, Some(3)).unwrap();
        assert!(p.target.unwrap().removals.is_empty());
    }

    #[test]
    fn diamond_needs_both_branches_and_their_common_top() {
        // 0 blocked by 1 and 2; both blocked by 3; 4 unrelated and free.
        let g = graph(5, &[(0, 1, 0.9), (0, 2, 0.9), (1, 3, 0.9), (2, 3, 0.9)]);
        let p = plan(&[0.9; 5], &g, &CFG, Some(0)).unwrap();
        let seq = p.target.unwrap().removals;
        assert_eq!(seq, vec![3, 1, 2]);
        assert_topological(&seq, &g);
        assert_eq!(p.free_now, vec![3, 4]);
        // Target 1 only needs 3, not 2.
        let p = plan(&[0.9; 5], &g, &CFG, Some(1)).unwrap();
        assert_eq!(p.target.unwrap().removals, vec![3]);
    }

    #[test]
    fn cycle_is_broken_at_its_weakest_edge() {
        // 0 blocked by 1 (0.9), 1 blocked by 2 (0.8), 2 blocked by 0 (0.6): a 3-cycle.
        let g = graph(3, &[(0, 1, 0.9), (1, 2, 0.8), (2, 0, 0.6)]);
        let p = plan(&[0.9; 3], &g, &CFG, Some(0)).unwrap();
        assert_eq!(
            p.dropped_edges,
            vec![Edge {
                blocked: 2,
                blocker: 0,
                prob: 0.6
            }]
        );
        assert_eq!(p.free_now, vec![2]);
        assert_eq!(p.target.unwrap().removals, vec![2, 1]);
        assert_eq!(p.edges.len(), 2);
    }

    #[test]
    fn the_summary_counts_removals_in_words() {
        let name = |i: usize| format!("#{i}");
        let one = plan(&[0.9; 2], &graph(2, &[(0, 1, 0.9)]), &CFG, Some(0)).unwrap();
        assert!(
            render_text(&one, &name).contains("remove #1 (1 pick), then pick it"),
            "{}",
            render_text(&one, &name)
        );
        let g = graph(3, &[(0, 1, 0.9), (1, 2, 0.8)]);
        let two = plan(&[0.9; 3], &g, &CFG, Some(0)).unwrap();
        assert!(
            render_text(&two, &name).contains("(2 picks), then pick it"),
            "{}",
            render_text(&two, &name)
        );
    }

    #[test]
    fn two_cycles_sharing_a_node_are_both_broken() {
        let g = graph(3, &[(0, 1, 0.9), (1, 0, 0.55), (1, 2, 0.9), (2, 1, 0.7)]);
        let p = plan(&[0.9; 3], &g, &CFG, None).unwrap();
        let mut dropped: Vec<(usize, usize)> = p
            .dropped_edges
            .iter()
            .map(|e| (e.blocked, e.blocker))
            .collect();
        dropped.sort();
        assert_eq!(dropped, vec![(1, 0), (2, 1)]);
        assert_eq!(p.free_now, vec![2]);
    }

    #[test]
    fn thresholds_filter_objects_and_edges() {
        // Object 1 scores low: its edge disappears with it and 0 becomes free.
        let g = graph(3, &[(0, 1, 0.9), (2, 0, 0.4)]);
        let p = plan(&[0.9, 0.3, 0.9], &g, &CFG, None).unwrap();
        assert_eq!(p.objects, vec![0, 2]);
        assert_eq!(p.free_now, vec![0, 2]);
        assert!(p.edges.is_empty());
    }

    #[test]
    fn unknown_target_and_bad_graphs_are_errors() {
        let g = graph(2, &[]);
        let err = plan(&[0.9, 0.1], &g, &CFG, Some(1)).unwrap_err();
        assert!(
            matches!(err, PlanError::UnknownTarget { target: 1, .. }),
            "{err}"
        );
        let err = plan(&[0.9, 0.9], &g, &CFG, Some(7)).unwrap_err();
        assert!(err.to_string().contains("unknown target id 7"));
        let err = plan(&[0.9, 0.9], &[vec![0.0, 0.0], vec![0.0]], &CFG, None).unwrap_err();
        assert!(matches!(err, PlanError::RaggedGraph { .. }));
        let err = plan(
            &[0.9, 0.9],
            &[vec![0.0, f64::NAN], vec![0.0, 0.0]],
            &CFG,
            None,
        )
        .unwrap_err();
        assert!(matches!(
            err,
            PlanError::BadProbability { row: 0, col: 1, .. }
        ));
    }

    #[test]
    fn non_finite_and_out_of_range_numbers_are_errors() {
        let g = graph(2, &[(0, 1, 0.9)]);
        for scores in [
            [0.9, f64::NAN],
            [0.9, -0.1],
            [0.9, 1.5],
            [0.9, f64::INFINITY],
        ] {
            let err = plan(&scores, &g, &CFG, None).unwrap_err();
            assert!(
                matches!(err, PlanError::BadScore { object: 1, .. }),
                "{err}"
            );
            assert!(err.to_string().starts_with("objects[1].score = "), "{err}");
        }
        for value in [f64::INFINITY, f64::NEG_INFINITY, -0.5, 1.01] {
            let bad = graph(2, &[(1, 0, value)]);
            let err = plan(&[0.9; 2], &bad, &CFG, None).unwrap_err();
            assert!(
                matches!(err, PlanError::BadProbability { row: 1, col: 0, .. }),
                "{err}"
            );
        }
        for edge_thresh in [f64::NAN, 0.0, -1.0, 1.5, f64::INFINITY] {
            let cfg = PlanConfig { edge_thresh, ..CFG };
            let err = plan(&[0.9; 2], &g, &cfg, None).unwrap_err();
            assert!(err.to_string().starts_with("edge_thresh = "), "{err}");
        }
        for score_thresh in [f64::NAN, -0.1, 1.5] {
            let cfg = PlanConfig {
                score_thresh,
                ..CFG
            };
            let err = plan(&[0.9; 2], &g, &cfg, None).unwrap_err();
            assert!(err.to_string().starts_with("score_thresh = "), "{err}");
        }
        // The bounds themselves are valid.
        let cfg = PlanConfig {
            score_thresh: 0.0,
            edge_thresh: 1.0,
        };
        assert!(plan(&[0.0, 1.0], &graph(2, &[(0, 1, 1.0)]), &cfg, None).is_ok());
    }

    fn prediction() -> PredictionFile {
        use crate::prediction::{assemble, PredictedObject};
        let obj = |score| PredictedObject {
            bbox: [0.0, 0.0, 1.0, 1.0],
            label: 1,
            category: "x".into(),
            score,
        };
        // 0 blocked by 1 (0.8), 2 blocked by 1 (0.6); 1 is free.
        let probs = graph(3, &[(0, 1, 0.8), (0, 2, 0.2), (2, 1, 0.6)]);
        assemble(
            "a.png",
            (4, 4),
            0.5,
            0.5,
            vec![obj(0.9), obj(0.8), obj(0.7)],
            probs,
        )
    }

    #[test]
    fn stored_lists_are_checked_against_edge_probs() {
        let good = prediction();
        assert!(stored_list_disagreements(&good).is_empty());
        // Order does not matter.
        let mut shuffled = good.clone();
        shuffled.edges.reverse();
        assert!(stored_list_disagreements(&shuffled).is_empty());

        let mut bad = good.clone();
        bad.edges.remove(0);
        bad.edges.push(Edge {
            blocked: 0,
            blocker: 2,
            prob: 0.2,
        });
        bad.edges[0].prob = 0.99;
        bad.free = vec![0, 1];
        let found = stored_list_disagreements(&bad);
        let want = [
            "edges gives 2 blocked by 1 p = 0.99, but edge_probs[2][1] = 0.6",
            "edges lists 0 blocked by 2, but edge_probs[0][2] = 0.2 is below edge_thresh 0.5",
            "edges lacks 0 blocked by 1, though edge_probs[0][1] = 0.8 reaches edge_thresh 0.5",
            "free lists 0, which edge_probs says is blocked",
        ];
        assert_eq!(found, want);
        bad.free.clear();
        assert!(stored_list_disagreements(&bad)
            .contains(&"free lacks 1, which nothing blocks in edge_probs".to_string()));
        // The plan itself comes from edge_probs either way.
        let p_good = plan_prediction(&good, &CFG, Some(0)).unwrap();
        assert_eq!(plan_prediction(&bad, &CFG, Some(0)).unwrap(), p_good);
        assert_eq!(p_good.free_now, vec![1]);
    }

    #[test]
    fn a_prediction_s_own_thresholds_and_edge_list_must_be_valid() {
        let mut p = prediction();
        p.edge_thresh = 0.0;
        let err = plan_prediction(&p, &CFG, None).unwrap_err().to_string();
        assert_eq!(err, "edge_thresh = 0 is not a threshold in (0, 1]");
        let mut p = prediction();
        p.score_thresh = 2.0;
        let err = plan_prediction(&p, &CFG, None).unwrap_err().to_string();
        assert_eq!(err, "score_thresh = 2 is not a threshold in [0, 1]");
        let mut p = prediction();
        p.edges[1].prob = f64::NAN;
        let err = plan_prediction(&p, &CFG, None).unwrap_err().to_string();
        assert_eq!(err, "edges[1].prob = NaN is not a probability");
    }

    proptest::proptest! {
        /// Depth-first search and the bitset closure are two ways to answer the same
        /// question, so the greedy rule keeps the same edges with either (one to three
        /// words per row, duplicate edges included).
        #[test]
        fn search_and_closure_keep_the_same_edges(
            k in 1usize..=140,
            raw in proptest::collection::vec((0usize..140, 0usize..140), 0..800),
        ) {
            let ranked: Vec<(usize, usize)> = raw
                .into_iter()
                .map(|(i, j)| (i % k, j % k))
                .filter(|(i, j)| i != j)
                .collect();
            let by_search = greedy(Search::new(k), &ranked);
            proptest::prop_assert_eq!(by_search, greedy(Closure::new(k), &ranked));
        }
    }

    #[test]
    fn diagonal_self_edges_are_ignored() {
        let g = graph(2, &[(0, 0, 0.99), (1, 1, 0.99)]);
        let p = plan(&[0.9; 2], &g, &CFG, None).unwrap();
        assert_eq!(p.free_now, vec![0, 1]);
        assert!(p.dropped_edges.is_empty());
    }
}
