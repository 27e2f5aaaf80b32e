//! Planning on 1,000-object graphs full of cycles: the plan is checked against
//! independently computed reachability (the `common` module), and where the right answer is
//! known in advance, against that answer.

use crate::common;

use common::{all_blocking, check_plan, has, planted_order, random_dense, sparse_acyclic, CFG};
use d3g_plan::{plan, Edge};

const N: usize = 1000;

/// The object that every other object transitively lies on, if there is one.
fn bottom(reach: &[Vec<u64>], n: usize) -> Option<usize> {
    (0..n).find(|&t| (0..n).filter(|&i| has(&reach[t], i)).count() == n - 1)
}

#[test]
fn one_thousand_objects_that_all_block_each_other_are_planned() {
    let g = all_blocking(N, 1);
    let scores = vec![0.9; N];
    let p = plan(&scores, &g, &CFG, None).unwrap();
    let reach = check_plan(&scores, &g, &p, None);
    // Minimality forces exactly one edge of each pair to stay (were both dropped, each
    // would close a cycle with the kept edges, so those would have one): a total order.
    assert_eq!(p.edges.len(), N * (N - 1) / 2);
    assert_eq!(p.dropped_edges.len(), N * (N - 1) / 2);
    assert_eq!(p.free_now.len(), 1);
    let t = bottom(&reach, N).expect("a total order has a bottom object");
    let p = plan(&scores, &g, &CFG, Some(t)).unwrap();
    check_plan(&scores, &g, &p, Some(t));
    let removals = &p.target.as_ref().unwrap().removals;
    assert_eq!(removals.len(), N - 1);
    assert_eq!(removals[0], p.free_now[0]);
}

#[test]
fn a_confident_stack_survives_among_contradicting_edges() {
    // The confident edges say 0 under 1 under … under 999; every edge against that order is
    // less probable than every edge along it, so exactly the contradicting ones go.
    let g = planted_order(N, 2);
    let scores = vec![0.9; N];
    let p = plan(&scores, &g, &CFG, Some(0)).unwrap();
    check_plan(&scores, &g, &p, Some(0));
    assert!(p.edges.iter().all(|e| e.blocker > e.blocked));
    assert!(p.dropped_edges.iter().all(|e| e.blocker < e.blocked));
    assert_eq!(p.dropped_edges.len(), N * (N - 1) / 2);
    assert_eq!(p.free_now, vec![N - 1]);
    let want: Vec<usize> = (1..N).rev().collect();
    assert_eq!(p.target.unwrap().removals, want);
}

#[test]
fn a_random_dense_graph_of_1000_objects_is_planned() {
    let g = random_dense(N, 0.5, 3);
    // Every tenth object scores below the threshold and takes its edges with it.
    let scores: Vec<f64> = (0..N)
        .map(|i| if i % 10 == 3 { 0.3 } else { 0.9 })
        .collect();
    let p = plan(&scores, &g, &CFG, None).unwrap();
    let reach = check_plan(&scores, &g, &p, None);
    assert!(!p.dropped_edges.is_empty());
    // Targets: the most buried kept object, and a few more.
    let deepest = (0..N)
        .filter(|&t| scores[t] >= CFG.score_thresh)
        .max_by_key(|&t| (0..N).filter(|&i| has(&reach[t], i)).count())
        .unwrap();
    for t in [deepest, 0, 500, 999] {
        let p = plan(&scores, &g, &CFG, Some(t)).unwrap();
        check_plan(&scores, &g, &p, Some(t));
    }
}

#[test]
fn a_sparse_acyclic_bin_of_1000_objects_loses_no_edge() {
    let g = sparse_acyclic(N, 4);
    let scores = vec![0.9; N];
    for t in [0, 1, 2, 3] {
        let p = plan(&scores, &g, &CFG, Some(t)).unwrap();
        check_plan(&scores, &g, &p, Some(t));
        assert!(p.dropped_edges.is_empty());
    }
}

#[test]
fn five_hundred_two_cycles_each_lose_their_weaker_edge() {
    // Objects 2k and 2k + 1 lie on each other; the k-th pair's edges have probabilities
    // 0.6 and 0.9 in an order that alternates.
    let mut g = vec![vec![0.0; N]; N];
    let mut want = Vec::new();
    for k in 0..N / 2 {
        let (a, b) = (2 * k, 2 * k + 1);
        let (weak, strong) = if k % 2 == 0 {
            ((a, b), (b, a))
        } else {
            ((b, a), (a, b))
        };
        g[weak.0][weak.1] = 0.6;
        g[strong.0][strong.1] = 0.9;
        want.push(Edge {
            blocked: weak.0,
            blocker: weak.1,
            prob: 0.6,
        });
    }
    let scores = vec![0.9; N];
    let p = plan(&scores, &g, &CFG, Some(1)).unwrap();
    check_plan(&scores, &g, &p, Some(1));
    // Equal probabilities: listed by (blocked, blocker), larger first.
    want.reverse();
    assert_eq!(p.dropped_edges, want);
    // 1 is blocked by 0 only (the pair's stronger edge).
    assert_eq!(p.target.unwrap().removals, vec![0]);
}
