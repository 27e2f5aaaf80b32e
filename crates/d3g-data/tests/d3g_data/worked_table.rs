//! The tables of `fixtures/metagraspnet/WORKED_STATISTICS.md`, row by row, from the sample
//! order files copied into `fixtures/metagraspnet/` (CSV views, real views, and the JSON-only
//! views).

use std::path::PathBuf;

use d3g_data::graph::{self, GraphStats};
use d3g_data::order;

fn fixture(rel: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../fixtures/metagraspnet")
        .join(rel)
}

/// One row of the table: objects, edges, DAG, weak components, width, leaves, roots, depth in
/// nodes, realising leaf→root pair, longest chain in edges.
struct Row {
    objects: usize,
    edges: usize,
    components: usize,
    width: usize,
    leaves: &'static [usize],
    roots: &'static [usize],
    depth_nodes: usize,
    pair: (usize, usize),
    longest_chain: usize,
}

#[track_caller]
fn check(file: &str, expected: Row) {
    let g = order::read(&fixture(file)).unwrap_or_else(|e| panic!("{e}"));
    let s = GraphStats::compute(&g);
    assert!(s.is_dag, "{file}: not a DAG");
    assert_eq!(s.objects, expected.objects, "{file}: objects");
    assert_eq!(s.edges, expected.edges, "{file}: edges");
    assert_eq!(s.components, expected.components, "{file}: weak components");
    assert_eq!(s.width, expected.width, "{file}: width");
    assert_eq!(graph::leaves(&g), expected.leaves, "{file}: leaves");
    assert_eq!(graph::roots(&g), expected.roots, "{file}: roots");
    assert_eq!(s.depth, expected.depth_nodes, "{file}: depth in nodes");
    let (depth, leaf, root) = graph::depth_witness(&g).unwrap();
    assert_eq!(
        depth - 1,
        expected.depth_nodes - 1,
        "{file}: depth in edges"
    );
    assert_eq!((leaf, root), expected.pair, "{file}: realising pair");
    assert_eq!(
        s.longest_chain, expected.longest_chain,
        "{file}: longest chain"
    );
    assert!((s.relative_width - expected.width as f64 / expected.objects as f64).abs() < 1e-12);
}

macro_rules! row {
    ($file:expr, $n:expr, $e:expr, $c:expr, $w:expr, [$($l:expr),*], [$($r:expr),*], $d:expr, $pair:expr, $chain:expr) => {
        check($file, Row { objects: $n, edges: $e, components: $c, width: $w, leaves: &[$($l),*], roots: &[$($r),*],
                           depth_nodes: $d, pair: $pair, longest_chain: $chain })
    };
}

#[test]
fn sim_csv_rows() {
    row!(
        "sim/scene1557/0_order.csv",
        10,
        12,
        1,
        10,
        [1, 4],
        [2, 6, 7, 8, 9],
        3,
        (1, 2),
        3
    );
    row!(
        "sim/scene1557/1_order.csv",
        10,
        11,
        1,
        10,
        [1, 4],
        [2, 6, 8, 9, 10],
        3,
        (1, 6),
        3
    );
    row!(
        "sim/scene1557/2_order.csv",
        10,
        10,
        2,
        9,
        [1, 4, 6, 10],
        [2, 7, 8, 9, 10],
        3,
        (1, 2),
        2
    );
    row!(
        "sim/scene1557/4_order.csv",
        10,
        12,
        1,
        10,
        [1, 4],
        [2, 6, 8, 9],
        3,
        (1, 6),
        3
    );
    row!(
        "sim/scene1557/11_order.csv",
        10,
        11,
        1,
        10,
        [1, 4, 10],
        [2, 6, 7, 8, 9],
        3,
        (1, 2),
        2
    );
    row!(
        "sim/scene1557/15_order.csv",
        10,
        14,
        1,
        10,
        [6, 10],
        [2, 7, 8, 9],
        3,
        (6, 2),
        4
    );
    row!(
        "sim/scene1557/16_order.csv",
        10,
        12,
        1,
        10,
        [4, 10],
        [2, 6, 8, 9],
        3,
        (4, 6),
        3
    );
    row!(
        "sim/scene1557/22_order.csv",
        10,
        12,
        1,
        10,
        [1, 4, 6],
        [2, 7, 8, 9],
        3,
        (1, 2),
        3
    );
    row!(
        "sim/scene1557/28_order.csv",
        10,
        13,
        1,
        10,
        [4, 10],
        [2, 6, 8, 9],
        3,
        (4, 6),
        3
    );
    row!(
        "sim/scene1557/29_order.csv",
        10,
        12,
        1,
        10,
        [1, 4],
        [2, 6, 8, 9, 10],
        3,
        (1, 2),
        3
    );
    row!(
        "sim/scene1557/30_order.csv",
        10,
        11,
        1,
        10,
        [1, 4, 6],
        [2, 7, 8, 9, 10],
        3,
        (1, 2),
        2
    );
    row!(
        "sim/scene1557/32_order.csv",
        10,
        13,
        1,
        10,
        [1, 4],
        [2, 6, 8, 9],
        3,
        (1, 2),
        3
    );
    row!(
        "sim/scene1557/35_order.csv",
        10,
        11,
        1,
        10,
        [1, 4, 6, 10],
        [2, 7, 8, 9],
        3,
        (1, 2),
        2
    );
    row!(
        "sim/scene1557/36_order.csv",
        10,
        14,
        1,
        10,
        [1, 4],
        [2, 6, 8, 9],
        3,
        (1, 2),
        3
    );
}

#[test]
fn real_csv_rows() {
    row!(
        "real/scene46/3_order.csv",
        3,
        0,
        3,
        1,
        [1, 2, 3],
        [1, 2, 3],
        1,
        (1, 1),
        0
    );
    row!(
        "real/scene418/3_order.csv",
        10,
        8,
        2,
        5,
        [1, 6, 7, 8],
        [2, 4, 5, 10],
        3,
        (1, 5),
        2
    );
    // The 8 edges of scene418, upper → lower.
    let g = order::read(&fixture("real/scene418/3_order.csv")).unwrap();
    let mut edges: Vec<(usize, usize)> = Vec::new();
    for (b, row) in g.iter().enumerate() {
        for (a, &c) in row.iter().enumerate() {
            if c == 1 {
                edges.push((a + 1, b + 1));
            }
        }
    }
    edges.sort_unstable();
    assert_eq!(
        edges,
        vec![
            (1, 2),
            (1, 3),
            (1, 4),
            (3, 5),
            (6, 10),
            (7, 10),
            (8, 9),
            (9, 10)
        ]
    );
}

#[test]
fn json_only_rows() {
    // viewpoint, edges, largest WCC, depth nodes, longest chain (all: 10 objects, DAG).
    let rows = [
        (3, 14, 10, 3, 4),
        (5, 12, 10, 3, 3),
        (6, 11, 10, 3, 2),
        (7, 11, 10, 3, 2),
        (8, 13, 10, 3, 3),
        (9, 14, 10, 3, 3),
        (10, 12, 10, 3, 3),
        (12, 14, 10, 3, 3),
        (13, 11, 10, 3, 3),
        (14, 10, 9, 3, 2),
        (17, 12, 10, 3, 3),
        (18, 11, 10, 3, 2),
        (19, 11, 10, 3, 2),
        (20, 13, 10, 3, 3),
        (21, 14, 10, 3, 3),
        (23, 11, 10, 3, 2),
        (24, 14, 10, 3, 3),
        (25, 12, 10, 3, 3),
        (26, 10, 9, 3, 2),
        (27, 14, 10, 3, 4),
        (31, 11, 10, 3, 2),
        (33, 14, 10, 3, 3),
        (34, 12, 10, 3, 3),
    ];
    for (view, edges, width, depth, chain) in rows {
        let file = format!("sim/scene1557/{view}_order.json");
        let s = GraphStats::compute(&order::read(&fixture(&file)).unwrap());
        assert_eq!(
            (
                s.objects,
                s.edges,
                s.is_dag,
                s.width,
                s.depth,
                s.longest_chain
            ),
            (10, edges, true, width, depth, chain),
            "{file}"
        );
    }
}

#[test]
fn json_parents_equal_csv_for_every_view_with_both() {
    for view in [0, 1, 2, 4, 11, 15, 16, 22, 28, 29, 30, 32, 35, 36] {
        let csv = order::read(&fixture(&format!("sim/scene1557/{view}_order.csv"))).unwrap();
        let json = order::read(&fixture(&format!("sim/scene1557/{view}_order.json"))).unwrap();
        assert_eq!(csv, json, "view {view}");
        // The sim writer reproduces numpy's savetxt output byte for byte.
        let text =
            std::fs::read_to_string(fixture(&format!("sim/scene1557/{view}_order.csv"))).unwrap();
        assert_eq!(order::to_sim_csv(&csv), text, "view {view}");
    }
}

#[test]
fn find_prefers_csv_and_falls_back_to_json() {
    let dir = fixture("sim/scene1557");
    assert!(order::find(&dir, 0).unwrap().ends_with("0_order.csv"));
    assert!(order::find(&dir, 3).unwrap().ends_with("3_order.json"));
    assert!(order::find(&dir, 99).is_none());
}
