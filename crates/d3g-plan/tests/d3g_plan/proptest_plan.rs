//! Property tests of planning on random graphs: on graphs of up to 7 objects against brute
//! force (every subset of the edges, Floyd–Warshall reachability, removal by repeated
//! search), on graphs of up to 60 objects against a plain re-implementation of the
//! documented cycle-breaking rule, and on graphs of up to 1,000 objects against the
//! independent checks of the `common` module.

use crate::common;

use std::collections::BTreeSet;

use common::{check_plan, random_dense, rng, stronger_first, CFG};
use d3g_plan::{plan, Edge, PlanError};
use proptest::prelude::*;
use rand::Rng;

/// `r[i][j]`: a path of one edge or more leads from i to j (Floyd–Warshall).
fn reachability(n: usize, edges: &[(usize, usize)]) -> Vec<Vec<bool>> {
    let mut r = vec![vec![false; n]; n];
    for &(i, j) in edges {
        r[i][j] = true;
    }
    for k in 0..n {
        let via = r[k].clone();
        for row in r.iter_mut().filter(|row| row[k]) {
            for (x, &v) in row.iter_mut().zip(&via) {
                *x |= v;
            }
        }
    }
    r
}

fn acyclic(n: usize, edges: &[(usize, usize)]) -> bool {
    let r = reachability(n, edges);
    (0..n).all(|i| !r[i][i])
}

/// The thresholded edges between kept objects, strongest first.
fn ranked_edges(scores: &[f64], prob: &[Vec<f64>]) -> Vec<(usize, usize, f64)> {
    let n = scores.len();
    let kept = |i: usize| scores[i] >= CFG.score_thresh;
    let mut edges: Vec<(usize, usize, f64)> = (0..n)
        .flat_map(|i| (0..n).map(move |j| (i, j)))
        .filter(|&(i, j)| i != j && kept(i) && kept(j) && prob[i][j] >= CFG.edge_thresh)
        .map(|(i, j)| (i, j, prob[i][j]))
        .collect();
    edges.sort_by(stronger_first);
    edges
}

/// The documented rule, literally: strongest edge first, each kept unless the blocker
/// already reaches the blocked object along kept edges (`reaches` decides that).
fn reference(
    ranked: &[(usize, usize, f64)],
    reaches: impl Fn(&[(usize, usize)], usize, usize) -> bool,
) -> (Vec<(usize, usize)>, Vec<Edge>) {
    let mut kept = Vec::new();
    let mut dropped = Vec::new();
    for &(i, j, prob) in ranked {
        if reaches(&kept, j, i) {
            dropped.push(Edge {
                blocked: i,
                blocker: j,
                prob,
            });
        } else {
            kept.push((i, j));
        }
    }
    kept.sort_unstable();
    (kept, dropped)
}

/// Depth-first search along `edges` from `from`.
fn dfs_reaches(edges: &[(usize, usize)], from: usize, to: usize) -> bool {
    let mut seen = BTreeSet::from([from]);
    let mut stack = vec![from];
    while let Some(i) = stack.pop() {
        for &(a, b) in edges {
            if a == i {
                if b == to {
                    return true;
                }
                if seen.insert(b) {
                    stack.push(b);
                }
            }
        }
    }
    false
}

fn pairs(plan_edges: &[Edge]) -> Vec<(usize, usize)> {
    plan_edges.iter().map(|e| (e.blocked, e.blocker)).collect()
}

/// Small graphs with repeated probabilities (ties), some objects below the score
/// threshold, and anything on the diagonal.
fn small_case() -> impl Strategy<Value = (Vec<f64>, Vec<Vec<f64>>, Option<usize>)> {
    (0usize..=7).prop_flat_map(|n| {
        let p = prop_oneof![
            3 => Just(0.0),
            1 => Just(0.3),
            2 => Just(0.5),
            2 => Just(0.6),
            2 => Just(0.75),
            2 => Just(0.9),
            1 => Just(1.0),
        ];
        (
            proptest::collection::vec(prop_oneof![1 => Just(0.2), 5 => Just(0.9)], n),
            proptest::collection::vec(proptest::collection::vec(p, n), n),
            proptest::option::of(0usize..8),
        )
    })
}

fn seeded_case(sizes: std::ops::RangeInclusive<usize>) -> impl Strategy<Value = (usize, f64, u64)> {
    (
        sizes,
        prop_oneof![Just(0.01), Just(0.05), Just(0.2), Just(0.5), Just(1.0)],
        any::<u64>(),
    )
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(512))]

    #[test]
    fn small_graphs_agree_with_brute_force((scores, prob, target) in small_case()) {
        let n = scores.len();
        let result = plan(&scores, &prob, &CFG, target);
        let objects: Vec<usize> = (0..n).filter(|&i| scores[i] >= CFG.score_thresh).collect();
        if let Some(t) = target.filter(|t| !objects.contains(t)) {
            let unknown = matches!(result, Err(PlanError::UnknownTarget { target, .. }) if target == t);
            prop_assert!(unknown, "{:?}", result);
            return Ok(());
        }
        let p = result.unwrap();
        check_plan(&scores, &prob, &p, target);

        let ranked = ranked_edges(&scores, &prob);
        let (kept, dropped) = reference(&ranked, |edges, from, to| {
            reachability(n, edges)[from][to]
        });
        prop_assert_eq!(pairs(&p.edges), kept.clone());
        prop_assert_eq!(&p.dropped_edges, &dropped);

        // Over every subset of the edges: the dropped set is a feedback arc set (its
        // removal leaves no cycle) and a minimal one (no proper subset of it is); an
        // acyclic graph loses nothing.
        let all: Vec<(usize, usize)> = ranked.iter().map(|&(i, j, _)| (i, j)).collect();
        if all.len() <= 14 {
            let without = |mask: u32| -> Vec<(usize, usize)> {
                all.iter()
                    .enumerate()
                    .filter(|&(k, _)| mask >> k & 1 == 0)
                    .map(|(_, &e)| e)
                    .collect()
            };
            let is_fas: Vec<bool> = (0..1u32 << all.len()).map(|m| acyclic(n, &without(m))).collect();
            let d: u32 = pairs(&p.dropped_edges)
                .iter()
                .map(|e| 1 << all.iter().position(|a| a == e).unwrap())
                .sum();
            prop_assert!(is_fas[d as usize]);
            for sub in 0..d {
                if sub & d == sub {
                    prop_assert!(!is_fas[sub as usize], "a proper subset {:b} of {:b} breaks every cycle", sub, d);
                }
            }
            if is_fas[0] {
                prop_assert!(p.dropped_edges.is_empty());
            }
        }

        // Free now, and the removals for the target, from the kept edges by brute force.
        let free: Vec<usize> = objects
            .iter()
            .copied()
            .filter(|&i| kept.iter().all(|&(a, _)| a != i))
            .collect();
        prop_assert_eq!(&p.free_now, &free);
        if let Some(t) = target {
            let r = reachability(n, &kept);
            let mut left: BTreeSet<usize> = (0..n).filter(|&j| r[t][j]).collect();
            let mut order = Vec::new();
            while let Some(&next) = left
                .iter()
                .find(|&&i| kept.iter().all(|&(a, b)| a != i || !left.contains(&b)))
            {
                left.remove(&next);
                order.push(next);
            }
            prop_assert!(left.is_empty());
            prop_assert_eq!(&p.target.as_ref().unwrap().removals, &order);
        }
    }

    #[test]
    fn a_simple_cycle_loses_its_weakest_edge(
        len in 2usize..=40,
        extra in 0usize..4,
        probs in proptest::collection::vec(prop_oneof![Just(0.5), Just(0.7), Just(0.9), (500u32..=1000).prop_map(|k| f64::from(k) / 1000.0)], 40),
        seed in any::<u64>(),
    ) {
        let n = len + extra;
        let mut order: Vec<usize> = (0..n).collect();
        let mut r = rng(seed);
        for i in (1..n).rev() {
            order.swap(i, r.random_range(0..=i));
        }
        let mut g = vec![vec![0.0; n]; n];
        let mut cycle = Vec::new();
        for k in 0..len {
            let (i, j) = (order[k], order[(k + 1) % len]);
            g[i][j] = probs[k];
            cycle.push((i, j, probs[k]));
        }
        let scores = vec![0.9; n];
        let p = plan(&scores, &g, &CFG, None).unwrap();
        check_plan(&scores, &g, &p, None);
        // The weakest: least probable, ties to the smallest (blocked, blocker).
        let weakest = cycle
            .iter()
            .min_by(|a, b| a.2.total_cmp(&b.2).then((a.0, a.1).cmp(&(b.0, b.1))))
            .unwrap();
        prop_assert_eq!(
            p.dropped_edges,
            vec![Edge { blocked: weakest.0, blocker: weakest.1, prob: weakest.2 }]
        );
        prop_assert_eq!(p.edges.len(), len - 1);
    }

    #[test]
    fn an_acyclic_graph_loses_nothing((n, density, seed) in seeded_case(0..=300), target in any::<usize>()) {
        // Edges only from lower to higher stacking height, heights a random permutation.
        let mut height: Vec<usize> = (0..n).collect();
        let mut r = rng(seed);
        for i in (1..n).rev() {
            height.swap(i, r.random_range(0..=i));
        }
        let mut g = random_dense(n, density, seed ^ 1);
        for i in 0..n {
            for j in 0..n {
                if height[j] <= height[i] {
                    g[i][j] = g[i][j].min(0.4);
                }
            }
        }
        let scores = vec![0.9; n];
        let target = (n > 0).then(|| target % n);
        let p = plan(&scores, &g, &CFG, target).unwrap();
        check_plan(&scores, &g, &p, target);
        prop_assert!(p.dropped_edges.is_empty());
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]

    #[test]
    fn medium_graphs_follow_the_documented_rule((n, density, seed) in seeded_case(8..=60), target in any::<usize>()) {
        let g = random_dense(n, density, seed);
        let scores = vec![0.9; n];
        let target = Some(target % n);
        let p = plan(&scores, &g, &CFG, target).unwrap();
        check_plan(&scores, &g, &p, target);
        let (kept, dropped) = reference(&ranked_edges(&scores, &g), dfs_reaches);
        prop_assert_eq!(pairs(&p.edges), kept);
        prop_assert_eq!(p.dropped_edges, dropped);
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(8))]

    #[test]
    fn large_graphs_give_valid_plans((n, density, seed) in seeded_case(100..=1000), target in any::<usize>()) {
        let g = random_dense(n, density, seed);
        let scores: Vec<f64> = (0..n).map(|i| if i % 7 == 0 { 0.4 } else { 0.9 }).collect();
        let target = (target % n) / 7 * 7 + 1;
        let target = (target < n).then_some(target);
        let p = plan(&scores, &g, &CFG, target).unwrap();
        check_plan(&scores, &g, &p, target);
    }
}
