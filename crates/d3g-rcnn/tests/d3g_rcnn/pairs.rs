//! The pair utilities of the relation heads: hand-computed orders, graphs, ROIs and labels for
//! n = 0..4, the dense rules (ties, the OR rule), round trips on random DAGs, and the errors.

use d3g_rcnn::pairs::Box4;
use d3g_rcnn::{
    ggnn_labels, ggnn_rois, ggnn_to_blocked_by, gvmrn_labels, gvmrn_to_blocked_by, ordered_pairs,
    triu_pairs, union_box, vmrn_labels, vmrn_rois, vmrn_to_blocked_by, GvmrnGraph, GvmrnNode,
    RcnnError, MAX_OBJECTS,
};

type R = Result<(), RcnnError>;

/// A blocked-by graph of `n` objects from `(i, j)` entries: `blocked_by[i][j] = 1`.
fn graph(n: usize, ones: &[(usize, usize)]) -> Vec<Vec<u8>> {
    let mut g = vec![vec![0u8; n]; n];
    for &(i, j) in ones {
        g[i][j] = 1;
    }
    g
}

/// The 3-object graph: object 0 lies on 1 and 2 lies on 1, so 1 is blocked by 0 and by 2.
fn three() -> Vec<Vec<u8>> {
    graph(3, &[(1, 0), (1, 2)])
}

fn one_hot(labels: &[u8]) -> Vec<[f32; 3]> {
    labels
        .iter()
        .map(|&l| {
            let mut row = [0.0; 3];
            row[l as usize] = 1.0;
            row
        })
        .collect()
}

use GvmrnNode::{Object as O, Relation as Rel};

#[test]
fn n0_and_n1_are_empty() -> R {
    let empty: Vec<Vec<u8>> = vec![];
    assert!(triu_pairs(0)?.is_empty());
    assert!(ordered_pairs(0)?.is_empty());
    assert!(vmrn_labels(&empty)?.is_empty());
    assert!(ggnn_labels(&empty)?.is_empty());
    let g0 = GvmrnGraph::new(0)?;
    assert!(g0.nodes.is_empty() && g0.edges.is_empty());
    assert_eq!(g0.n_relations(), 0);
    assert!(vmrn_to_blocked_by(0, &[])?.is_empty());
    assert!(ggnn_to_blocked_by(0, &[])?.is_empty());

    let one = vec![vec![0u8]];
    assert!(triu_pairs(1)?.is_empty());
    assert!(ordered_pairs(1)?.is_empty());
    assert!(vmrn_labels(&one)?.is_empty());
    assert!(gvmrn_labels(&one)?.is_empty());
    let g1 = GvmrnGraph::new(1)?;
    assert_eq!(g1.nodes, vec![O(0)]);
    assert_eq!(g1.edges, vec![(0, 0)]);
    let b: Box4 = [1.0, 2.0, 3.0, 4.0];
    assert_eq!(g1.rois(&[b])?, vec![b]);
    assert_eq!(vmrn_to_blocked_by(1, &[])?, one);
    assert_eq!(gvmrn_to_blocked_by(1, &[])?, one);
    Ok(())
}

#[test]
fn n2_one_lies_on_the_other() -> R {
    // 0 lies on 1: A[0][1] = 1, blocked_by[1][0] = 1.
    let g = graph(2, &[(1, 0)]);
    assert_eq!(triu_pairs(2)?, vec![(0, 1)]);
    assert_eq!(ordered_pairs(2)?, vec![(0, 1), (1, 0)]);
    assert_eq!(vmrn_labels(&g)?, vec![1]);
    assert_eq!(ggnn_labels(&g)?, vec![1, 2]);
    assert_eq!(gvmrn_labels(&g)?, vec![1, 2]);
    let gv = GvmrnGraph::new(2)?;
    assert_eq!(
        gv.nodes,
        vec![O(0), O(1), Rel { s: 0, d: 1 }, Rel { s: 1, d: 0 }]
    );
    assert_eq!(
        gv.edges,
        vec![(0, 0), (1, 1), (0, 2), (2, 1), (1, 3), (3, 0)]
    );
    // The reverse: 1 lies on 0.
    let r = graph(2, &[(0, 1)]);
    assert_eq!(vmrn_labels(&r)?, vec![2]);
    assert_eq!(ggnn_labels(&r)?, vec![2, 1]);
    Ok(())
}

#[test]
fn n3_hand_computed() -> R {
    let g = three();
    assert_eq!(triu_pairs(3)?, vec![(0, 1), (0, 2), (1, 2)]);
    assert_eq!(
        ordered_pairs(3)?,
        vec![(0, 1), (0, 2), (1, 2), (1, 0), (2, 0), (2, 1)]
    );
    // (0,1): A[0][1] -> 1; (0,2): none -> 0; (1,2): A[2][1] -> 2.
    assert_eq!(vmrn_labels(&g)?, vec![1, 0, 2]);
    // (0,1) 1, (0,2) 0, (1,2) 2, (1,0) 2, (2,0) 0, (2,1) 1.
    assert_eq!(ggnn_labels(&g)?, vec![1, 0, 2, 2, 0, 1]);
    assert_eq!(gvmrn_labels(&g)?, vec![1, 0, 2, 2, 0, 1]);

    let gv = GvmrnGraph::new(3)?;
    assert_eq!(
        gv.nodes,
        vec![
            O(0),
            O(1),
            O(2),
            Rel { s: 0, d: 1 }, // 3
            Rel { s: 0, d: 2 }, // 4
            Rel { s: 1, d: 2 }, // 5
            Rel { s: 1, d: 0 }, // 6
            Rel { s: 2, d: 0 }, // 7
            Rel { s: 2, d: 1 }, // 8
        ]
    );
    assert_eq!(
        gv.edges,
        vec![
            (0, 0),
            (1, 1),
            (2, 2),
            (0, 3),
            (3, 1),
            (0, 4),
            (4, 2),
            (1, 5),
            (5, 2),
            (1, 6),
            (6, 0),
            (2, 7),
            (7, 0),
            (2, 8),
            (8, 1),
        ]
    );
    assert_eq!(gv.n_relations(), 6);
    // In-degree of every object node is n (its self-loop and n-1 relation nodes), of every
    // relation node 1 (GCNConv adds its self-loop).
    for t in 0..9 {
        let indeg = gv.edges.iter().filter(|e| e.1 == t).count();
        assert_eq!(indeg, if t < 3 { 3 } else { 1 }, "node {t}");
    }

    let b0: Box4 = [0.0, 0.0, 10.0, 10.0];
    let b1: Box4 = [5.0, 5.0, 20.0, 8.0];
    let b2: Box4 = [-3.0, 7.0, 1.0, 30.0];
    let boxes = [b0, b1, b2];
    let u01: Box4 = [0.0, 0.0, 20.0, 10.0];
    let u02: Box4 = [-3.0, 0.0, 10.0, 30.0];
    let u12: Box4 = [-3.0, 5.0, 20.0, 30.0];
    assert_eq!(
        gv.rois(&boxes)?,
        vec![b0, b1, b2, u01, u02, u12, u01, u02, u12]
    );
    assert_eq!(
        vmrn_rois(&boxes)?,
        vec![[b0, b1, u01], [b0, b2, u02], [b1, b2, u12]]
    );
    assert_eq!(
        ggnn_rois(&boxes)?,
        vec![
            [b0, b1, u01],
            [b0, b2, u02],
            [b1, b2, u12],
            [b1, b0, u01],
            [b2, b0, u02],
            [b2, b1, u12],
        ]
    );

    // Dense rules, by hand.
    let vmrn = [[0.1, 0.7, 0.2], [0.8, 0.1, 0.1], [0.0, -1.0, 3.0]];
    assert_eq!(vmrn_to_blocked_by(3, &vmrn)?, g);
    // The OR rule: node (0,1) says nothing, but node (1,0) says class 2 -> A[0][1];
    // node (2,1) says class 1 -> A[2][1]; (1,2) says 0.
    let z = [1.0, 0.0, 0.0];
    let ordered = [z, z, z, [0.0, 0.0, 1.0], z, [0.0, 1.0, 0.0]];
    assert_eq!(gvmrn_to_blocked_by(3, &ordered)?, g);
    assert_eq!(ggnn_to_blocked_by(3, &ordered)?, g);
    Ok(())
}

#[test]
fn n4_hand_computed() -> R {
    // 3 lies on 0 (blocked_by[0][3]) and 1 lies on 2 (blocked_by[2][1]).
    let g = graph(4, &[(0, 3), (2, 1)]);
    assert_eq!(
        triu_pairs(4)?,
        vec![(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)]
    );
    assert_eq!(
        ordered_pairs(4)?,
        vec![
            (0, 1),
            (0, 2),
            (0, 3),
            (1, 2),
            (1, 3),
            (2, 3),
            (1, 0),
            (2, 0),
            (3, 0),
            (2, 1),
            (3, 1),
            (3, 2),
        ]
    );
    assert_eq!(vmrn_labels(&g)?, vec![0, 0, 2, 1, 0, 0]);
    assert_eq!(ggnn_labels(&g)?, vec![0, 0, 2, 1, 0, 0, 0, 0, 1, 2, 0, 0]);
    let gv = GvmrnGraph::new(4)?;
    assert_eq!(gv.nodes.len(), 4 + 12);
    assert_eq!(gv.edges.len(), 4 + 24);
    assert_eq!(gv.nodes[4 + 8], Rel { s: 3, d: 0 });
    assert_eq!(&gv.edges[4 + 2 * 8..4 + 2 * 8 + 2], &[(3, 12), (12, 0)]);
    Ok(())
}

#[test]
fn argmax_ties_take_the_first_maximum() -> R {
    // [1, 1, 0] -> 0 (no relation); [0, 2, 2] -> 1; [0, 1, 1] on the reverse node -> 1.
    assert_eq!(vmrn_to_blocked_by(2, &[[1.0, 1.0, 0.0]])?, graph(2, &[]));
    assert_eq!(
        vmrn_to_blocked_by(2, &[[0.0, 2.0, 2.0]])?,
        graph(2, &[(1, 0)])
    );
    assert_eq!(
        ggnn_to_blocked_by(2, &[[1.0, 0.0, 1.0], [0.0, 1.0, 1.0]])?,
        graph(2, &[(0, 1)])
    );
    // Probabilities work as logits.
    assert_eq!(
        vmrn_to_blocked_by(2, &[[0.2, 0.3, 0.5]])?,
        graph(2, &[(0, 1)])
    );
    Ok(())
}

#[test]
fn union_box_cases() {
    let a: Box4 = [0.0, 0.0, 2.0, 2.0];
    let b: Box4 = [1.0, -1.0, 3.0, 1.0];
    assert_eq!(union_box(a, b), [0.0, -1.0, 3.0, 2.0]);
    assert_eq!(union_box(b, a), union_box(a, b));
    assert_eq!(union_box(a, a), a);
    // A box inside another.
    assert_eq!(union_box(a, [0.5, 0.5, 1.0, 1.0]), a);
    // Disjoint boxes.
    assert_eq!(
        union_box([10.0, 10.0, 11.0, 12.0], [0.0, 20.0, 1.0, 21.0]),
        [0.0, 10.0, 11.0, 21.0]
    );
}

/// A small seeded generator (SplitMix64), so the test needs no dependency.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    fn below(&mut self, n: u64) -> usize {
        (self.next() % n) as usize
    }
}

/// A random DAG on `n` objects: a random order, edges only from earlier to later objects.
fn random_dag(rng: &mut Rng, n: usize, percent: usize) -> Vec<Vec<u8>> {
    let mut order: Vec<usize> = (0..n).collect();
    for i in (1..n).rev() {
        order.swap(i, rng.below(i as u64 + 1));
    }
    let mut g = vec![vec![0u8; n]; n];
    for a in 0..n {
        for b in a + 1..n {
            if rng.below(100) < percent {
                g[order[a]][order[b]] = 1;
            }
        }
    }
    g
}

#[test]
fn round_trips_on_random_dags() -> R {
    let mut rng = Rng(0xD3);
    let mut edges = 0;
    for n in 0..=12 {
        for trial in 0..20 {
            let g = random_dag(&mut rng, n, [10, 30, 60, 100][trial % 4]);
            edges += g.iter().flatten().filter(|&&v| v == 1).count();

            let v = vmrn_labels(&g)?;
            assert_eq!(v.len(), n * n.saturating_sub(1) / 2);
            assert_eq!(vmrn_to_blocked_by(n, &one_hot(&v))?, g, "VMRN n={n}");

            let gv = GvmrnGraph::new(n)?;
            let l = gvmrn_labels(&g)?;
            assert_eq!(l.len(), gv.n_relations());
            assert_eq!(gvmrn_to_blocked_by(n, &one_hot(&l))?, g, "GVMRN n={n}");

            let l = ggnn_labels(&g)?;
            assert_eq!(ggnn_to_blocked_by(n, &one_hot(&l))?, g, "GGNN n={n}");

            // Each head alone is enough for the OR rule: the triu half alone (reverse nodes
            // all class 0) gives back the graph too.
            let half = l.len() / 2;
            let mut only_triu = one_hot(&l);
            for row in &mut only_triu[half..] {
                *row = [1.0, 0.0, 0.0];
            }
            assert_eq!(ggnn_to_blocked_by(n, &only_triu)?, g, "triu half n={n}");
            // The pair labels of the two orders are mirrored: 1 <-> 2, 0 <-> 0.
            for k in 0..half {
                assert_eq!(l[k + half], [0, 2, 1][l[k] as usize]);
                assert_eq!(l[k], v[k]);
            }
        }
    }
    assert!(edges > 1000, "the DAGs have edges ({edges})");
    Ok(())
}

#[test]
fn errors() {
    // Not square: a short row, a missing row.
    let short = vec![vec![0u8, 0], vec![0u8]];
    assert!(matches!(vmrn_labels(&short), Err(RcnnError::BadGraph(_))));
    let wide = vec![vec![0u8, 0, 0], vec![0u8, 0, 0]];
    assert!(matches!(ggnn_labels(&wide), Err(RcnnError::BadGraph(_))));
    // Not 0/1.
    let two = vec![vec![0u8, 2], vec![0u8, 0]];
    assert!(matches!(gvmrn_labels(&two), Err(RcnnError::BadGraph(_))));
    // Logits of the wrong count.
    assert!(matches!(
        vmrn_to_blocked_by(3, &[[0.0; 3]; 2]),
        Err(RcnnError::LengthMismatch {
            got: 2,
            expected: 3,
            ..
        })
    ));
    assert!(matches!(
        gvmrn_to_blocked_by(3, &[[0.0; 3]; 3]),
        Err(RcnnError::LengthMismatch {
            got: 3,
            expected: 6,
            ..
        })
    ));
    assert!(matches!(
        ggnn_to_blocked_by(2, &[]),
        Err(RcnnError::LengthMismatch { .. })
    ));
    // NaN logits.
    assert!(matches!(
        vmrn_to_blocked_by(3, &[[0.0; 3], [0.0, f32::NAN, 0.0], [0.0; 3]]),
        Err(RcnnError::NaN { index: 1, .. })
    ));
    // Boxes of the wrong count.
    assert!(matches!(
        GvmrnGraph::new(2).and_then(|g| g.rois(&[[0.0; 4]])),
        Err(RcnnError::LengthMismatch { .. })
    ));
    // Too many objects.
    let big = MAX_OBJECTS + 1;
    assert!(triu_pairs(MAX_OBJECTS).is_ok());
    for r in [
        triu_pairs(big).map(drop),
        ordered_pairs(big).map(drop),
        GvmrnGraph::new(big).map(drop),
        vmrn_to_blocked_by(big, &[]).map(drop),
        ggnn_to_blocked_by(big, &[]).map(drop),
        vmrn_rois(&vec![[0.0; 4]; big]).map(drop),
        ggnn_rois(&vec![[0.0; 4]; big]).map(drop),
        vmrn_labels(&vec![vec![0u8; big]; big]).map(drop),
    ] {
        assert!(matches!(
            r,
            Err(RcnnError::TooManyObjects { n, max }) if n == big && max == MAX_OBJECTS
        ));
    }
}
