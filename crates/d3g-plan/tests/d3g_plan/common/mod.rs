//! Seeded generators of edge-probability matrices and independent checks of a plan, shared
//! by the tests and the benchmark (`#[path]`-included there). Every generator is a pure
//! function of its arguments (ChaCha8).
#![allow(dead_code)]

use std::cmp::Ordering;
use std::collections::BTreeSet;

use d3g_plan::{Plan, PlanConfig};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// The thresholds of every generated case.
pub const CFG: PlanConfig = PlanConfig {
    score_thresh: 0.5,
    edge_thresh: 0.5,
};

/// A seeded generator.
pub fn rng(seed: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(seed)
}

/// Every object blocks every other, with probabilities in [0.5, 1).
pub fn all_blocking(n: usize, seed: u64) -> Vec<Vec<f64>> {
    let mut r = rng(seed);
    (0..n)
        .map(|i| {
            (0..n)
                .map(|j| {
                    if i == j {
                        0.0
                    } else {
                        r.random_range(0.5..1.0)
                    }
                })
                .collect()
        })
        .collect()
}

/// Every object blocks every other, but "i blocked by j" is more probable for every j > i
/// (in [0.8, 1)) than for every j < i (in [0.5, 0.7)): the confident edges form the stack
/// 0 under 1 under … under n − 1 and every other edge contradicts it.
pub fn planted_order(n: usize, seed: u64) -> Vec<Vec<f64>> {
    let mut r = rng(seed);
    (0..n)
        .map(|i| {
            (0..n)
                .map(|j| match j.cmp(&i) {
                    Ordering::Equal => 0.0,
                    Ordering::Greater => r.random_range(0.8..1.0),
                    Ordering::Less => r.random_range(0.5..0.7),
                })
                .collect()
        })
        .collect()
}

/// Each ordered pair is an edge (probability in [0.5, 1)) with chance `density`, else it has
/// a probability below the 0.5 threshold.
pub fn random_dense(n: usize, density: f64, seed: u64) -> Vec<Vec<f64>> {
    let mut r = rng(seed);
    (0..n)
        .map(|i| {
            (0..n)
                .map(|j| {
                    if i == j {
                        0.0
                    } else if r.random_bool(density) {
                        r.random_range(0.5..1.0)
                    } else {
                        r.random_range(0.0..0.5)
                    }
                })
                .collect()
        })
        .collect()
}

/// A cluttered bin as a detector sees it: objects in random stacking order, each lying under
/// at most three objects higher in the stack (edges in [0.5, 1)), every other pair a small
/// probability (below 0.2). Acyclic.
pub fn sparse_acyclic(n: usize, seed: u64) -> Vec<Vec<f64>> {
    let mut r = rng(seed);
    let mut height: Vec<usize> = (0..n).collect();
    for i in (1..n).rev() {
        height.swap(i, r.random_range(0..=i));
    }
    let mut by_height = vec![0; n];
    for (i, &h) in height.iter().enumerate() {
        by_height[h] = i;
    }
    let mut g: Vec<Vec<f64>> = (0..n)
        .map(|i| {
            (0..n)
                .map(|j| {
                    if i == j {
                        0.0
                    } else {
                        r.random_range(0.0..0.2)
                    }
                })
                .collect()
        })
        .collect();
    for i in 0..n {
        let above = n - 1 - height[i];
        for _ in 0..r.random_range(0..=3usize.min(above)) {
            let j = by_height[height[i] + 1 + r.random_range(0..above.min(20))];
            g[i][j] = r.random_range(0.5..1.0);
        }
    }
    g
}

/// Ranks edges `(blocked, blocker, prob)` strongest first: higher probability first, and
/// among equal probabilities the larger (blocked, blocker) pair first.
pub fn stronger_first(a: &(usize, usize, f64), b: &(usize, usize, f64)) -> Ordering {
    b.2.total_cmp(&a.2).then((b.0, b.1).cmp(&(a.0, a.1)))
}

/// Sets of `u64` words.
pub fn has(set: &[u64], i: usize) -> bool {
    set[i / 64] >> (i % 64) & 1 == 1
}

/// What each node reaches along `edges` (blocked → blocker) on `n` nodes, itself excluded,
/// as bitsets; `None` when the edges have a cycle. Kahn's order, then closures in reverse.
pub fn closure(n: usize, edges: &[(usize, usize)]) -> Option<Vec<Vec<u64>>> {
    let mut succ = vec![Vec::new(); n];
    let mut indegree = vec![0usize; n];
    for &(i, j) in edges {
        succ[i].push(j);
        indegree[j] += 1;
    }
    let mut order: Vec<usize> = (0..n).filter(|&i| indegree[i] == 0).collect();
    let mut head = 0;
    while head < order.len() {
        let i = order[head];
        head += 1;
        for &j in &succ[i] {
            indegree[j] -= 1;
            if indegree[j] == 0 {
                order.push(j);
            }
        }
    }
    if order.len() < n {
        return None;
    }
    let words = n.div_ceil(64);
    let mut reach = vec![vec![0u64; words]; n];
    for &i in order.iter().rev() {
        let mut set = vec![0u64; words];
        for &j in &succ[i] {
            set[j / 64] |= 1 << (j % 64);
            for (s, r) in set.iter_mut().zip(&reach[j]) {
                *s |= r;
            }
        }
        reach[i] = set;
    }
    Some(reach)
}

/// Checks a plan of `prob` at [`CFG`] for `target` (a kept object) without trusting any of
/// the planner's code, and returns the closure of its kept edges:
/// - kept and dropped edges are exactly the thresholded edges between kept objects, each
///   with its probability, and the dropped ones are listed strongest first;
/// - the kept edges are acyclic, so the dropped edges are a feedback arc set, and it is
///   minimal: restoring any one dropped edge closes a cycle;
/// - `free_now` is every kept object with no kept edge in its row;
/// - the removals are exactly what the target transitively is blocked by, each after all
///   its kept blockers.
pub fn check_plan(
    scores: &[f64],
    prob: &[Vec<f64>],
    plan: &Plan,
    target: Option<usize>,
) -> Vec<Vec<u64>> {
    let n = scores.len();
    let objects: Vec<usize> = (0..n).filter(|&i| scores[i] >= CFG.score_thresh).collect();
    assert_eq!(plan.objects, objects);
    let expected: BTreeSet<(usize, usize)> = objects
        .iter()
        .flat_map(|&i| objects.iter().map(move |&j| (i, j)))
        .filter(|&(i, j)| i != j && prob[i][j] >= CFG.edge_thresh)
        .collect();
    let kept: Vec<(usize, usize)> = plan.edges.iter().map(|e| (e.blocked, e.blocker)).collect();
    let dropped: Vec<(usize, usize)> = plan
        .dropped_edges
        .iter()
        .map(|e| (e.blocked, e.blocker))
        .collect();
    for e in plan.edges.iter().chain(&plan.dropped_edges) {
        assert_eq!(e.prob, prob[e.blocked][e.blocker], "{e:?}");
    }
    let mut all: Vec<(usize, usize)> = kept.iter().chain(&dropped).copied().collect();
    all.sort_unstable();
    let all_len = all.len();
    all.dedup();
    assert_eq!(
        all.len(),
        all_len,
        "an edge is both kept and dropped, or listed twice"
    );
    assert_eq!(all.into_iter().collect::<BTreeSet<_>>(), expected);
    let ranked: Vec<(usize, usize, f64)> = plan
        .dropped_edges
        .iter()
        .map(|e| (e.blocked, e.blocker, e.prob))
        .collect();
    assert!(
        ranked
            .windows(2)
            .all(|w| stronger_first(&w[0], &w[1]) == Ordering::Less),
        "dropped edges not listed strongest first"
    );
    let reach = closure(n, &kept).expect("the kept edges have a cycle");
    for &(i, j) in &dropped {
        assert!(
            has(&reach[j], i),
            "dropped edge {i} blocked by {j} closes no cycle: the dropped set is not minimal"
        );
    }
    let mut blocked = vec![false; n];
    for &(i, _) in &kept {
        blocked[i] = true;
    }
    let free: Vec<usize> = objects.iter().copied().filter(|&i| !blocked[i]).collect();
    assert_eq!(plan.free_now, free);
    if let Some(t) = target {
        let removals = &plan.target.as_ref().expect("a target plan").removals;
        let want: BTreeSet<usize> = (0..n).filter(|&i| has(&reach[t], i)).collect();
        assert_eq!(removals.iter().copied().collect::<BTreeSet<_>>(), want);
        assert_eq!(removals.len(), want.len());
        let mut position = vec![usize::MAX; n];
        for (k, &i) in removals.iter().enumerate() {
            position[i] = k;
        }
        for &(i, j) in &kept {
            if position[i] != usize::MAX {
                assert!(
                    position[j] < position[i],
                    "{j} blocks {i} but is removed after it"
                );
            }
        }
    }
    reach
}
