//! Statistics of a dependency graph (paper §III / Table II): DAG check, clutter depth and
//! width, relative width, edge and object counts.
//!
//! Edges point from the upper object to the lower one: `a -> b` iff `graph[b][a] == 1`
//! (b is blocked by a). A *leaf* has nothing on top of it (empty row), a *root* lies on
//! nothing (empty column). Depth counts **nodes** on the longest of the shortest leaf→root
//! paths, so an isolated object has depth 1 and "depth ≥ 3" means three layers to dig
//! through; width is the size of the largest weakly connected component.

use pathfinding::directed::bfs::bfs_loop;
use pathfinding::directed::dijkstra::dijkstra_all;
use pathfinding::directed::topological_sort::topological_sort;
use pathfinding::undirected::connected_components::connected_components;
use serde::{Deserialize, Serialize};

/// Dense dependency graph in our convention: `graph[i][j] = 1` means i is blocked by j.
pub type Graph = Vec<Vec<u8>>;

/// Statistics of one graph.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct GraphStats {
    /// Number of objects (nodes).
    pub objects: usize,
    /// Number of "lies on" relations (edges).
    pub edges: usize,
    /// Whether the graph has no directed cycle.
    pub is_dag: bool,
    /// Number of weakly connected components.
    pub components: usize,
    /// Clutter width: nodes in the largest weakly connected component.
    pub width: usize,
    /// `width / objects` (0 for an empty graph).
    pub relative_width: f64,
    /// Clutter depth in nodes: the longest of the shortest leaf→root paths, plus one.
    pub depth: usize,
    /// The longest directed path in edges (0 when the graph has a cycle).
    pub longest_chain: usize,
    /// `edges / objects` (0 for an empty graph).
    pub edges_per_object: f64,
}

/// The objects lying directly on object `i` (0-based): the blockers of i.
fn uppers(graph: &Graph, i: usize) -> impl Iterator<Item = usize> + '_ {
    graph[i]
        .iter()
        .enumerate()
        .filter(|(_, &c)| c == 1)
        .map(|(j, _)| j)
}

/// The objects that object `a` lies on (0-based): successors along upper→lower edges.
fn lowers(graph: &Graph, a: usize) -> impl Iterator<Item = usize> + '_ {
    (0..graph.len()).filter(move |&b| graph[b][a] == 1)
}

/// Objects with nothing on top of them (1-based ids, ascending).
pub fn leaves(graph: &Graph) -> Vec<usize> {
    (0..graph.len())
        .filter(|&i| uppers(graph, i).next().is_none())
        .map(|i| i + 1)
        .collect()
}

/// Objects lying on nothing (1-based ids, ascending).
pub fn roots(graph: &Graph) -> Vec<usize> {
    (0..graph.len())
        .filter(|&a| lowers(graph, a).next().is_none())
        .map(|a| a + 1)
        .collect()
}

/// A directed cycle (1-based ids, upper→lower, first id repeated at the end), if any.
pub fn find_cycle(graph: &Graph) -> Option<Vec<usize>> {
    let n = graph.len();
    let all: Vec<usize> = (0..n).collect();
    let node = topological_sort(&all, |&a| lowers(graph, a).collect::<Vec<_>>()).err()?;
    let cycle = bfs_loop(&node, |&a| lowers(graph, a).collect::<Vec<_>>())?;
    Some(cycle.into_iter().map(|a| a + 1).collect())
}

/// Formats a cycle as `3 -> 5 -> 3`.
pub fn format_cycle(cycle: &[usize]) -> String {
    cycle
        .iter()
        .map(usize::to_string)
        .collect::<Vec<_>>()
        .join(" -> ")
}

/// The depth in nodes and the first (leaf, root) pair realising it, leaves and roots taken
/// in ascending id order (1-based). `None` for an empty graph.
pub fn depth_witness(graph: &Graph) -> Option<(usize, usize, usize)> {
    let root_set = roots(graph);
    let mut best: Option<(usize, usize, usize)> = None;
    for leaf in leaves(graph) {
        let reached = dijkstra_all(&(leaf - 1), |&a| {
            lowers(graph, a).map(|b| (b, 1usize)).collect::<Vec<_>>()
        });
        for &root in &root_set {
            let edges = if root == leaf {
                Some(0)
            } else {
                reached.get(&(root - 1)).map(|(_, c)| *c)
            };
            if let Some(edges) = edges {
                if best.is_none_or(|(d, _, _)| edges + 1 > d) {
                    best = Some((edges + 1, leaf, root));
                }
            }
        }
    }
    best
}

fn longest_chain(graph: &Graph) -> usize {
    let n = graph.len();
    let all: Vec<usize> = (0..n).collect();
    let Ok(order) = topological_sort(&all, |&a| lowers(graph, a).collect::<Vec<_>>()) else {
        return 0;
    };
    let mut longest = vec![0usize; n];
    for &a in order.iter().rev() {
        longest[a] = lowers(graph, a).map(|b| longest[b] + 1).max().unwrap_or(0);
    }
    longest.into_iter().max().unwrap_or(0)
}

impl GraphStats {
    /// Computes every statistic. A cyclic graph still gets its counts and shortest-path
    /// depth, with `is_dag = false`; callers that need a pick order reject it.
    pub fn compute(graph: &Graph) -> GraphStats {
        let objects = graph.len();
        let edges = graph.iter().flatten().filter(|&&c| c == 1).count();
        let all: Vec<usize> = (0..objects).collect();
        let components = connected_components(&all, |&a| {
            uppers(graph, a).chain(lowers(graph, a)).collect::<Vec<_>>()
        });
        let width = components.iter().map(|c| c.len()).max().unwrap_or(0);
        let ratio = |x: usize| {
            if objects == 0 {
                0.0
            } else {
                x as f64 / objects as f64
            }
        };
        GraphStats {
            objects,
            edges,
            is_dag: find_cycle(graph).is_none(),
            components: components.len(),
            width,
            relative_width: ratio(width),
            depth: depth_witness(graph).map_or(0, |(d, _, _)| d),
            longest_chain: longest_chain(graph),
            edges_per_object: ratio(edges),
        }
    }
}

/// Checks that `graph` is square.
pub fn is_square(graph: &Graph) -> bool {
    graph.iter().all(|row| row.len() == graph.len())
}

/// Removes the objects whose `keep` flag is false from rows and columns.
pub fn retain(graph: &Graph, keep: &[bool]) -> Graph {
    graph
        .iter()
        .zip(keep)
        .filter(|(_, &k)| k)
        .map(|(row, _)| {
            row.iter()
                .zip(keep)
                .filter(|(_, &k)| k)
                .map(|(&c, _)| c)
                .collect()
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Graph from upper→lower edges over `n` objects (1-based).
    fn from_edges(n: usize, edges: &[(usize, usize)]) -> Graph {
        let mut g = vec![vec![0u8; n]; n];
        for &(a, b) in edges {
            g[b - 1][a - 1] = 1;
        }
        g
    }

    #[test]
    fn chain_with_shortcut_uses_shortest_path() {
        // 1 on 2 on 3 on 4, plus 1 directly on 4: shortest 1->4 is one edge, depth 2 nodes
        // for that pair; but leaf 1 reaches root 4 only, so depth = 2 and longest chain = 3.
        let g = from_edges(4, &[(1, 2), (2, 3), (3, 4), (1, 4)]);
        let s = GraphStats::compute(&g);
        assert_eq!(
            (s.objects, s.edges, s.depth, s.longest_chain, s.width),
            (4, 4, 2, 3, 4)
        );
        assert_eq!(depth_witness(&g), Some((2, 1, 4)));
    }

    #[test]
    fn isolated_and_empty() {
        let s = GraphStats::compute(&vec![vec![0]]);
        assert_eq!(
            (s.depth, s.width, s.relative_width, s.components),
            (1, 1, 1.0, 1)
        );
        let e = GraphStats::compute(&Graph::new());
        assert_eq!(
            (e.objects, e.depth, e.width, e.relative_width),
            (0, 0, 0, 0.0)
        );
    }

    #[test]
    fn cycle_is_found_and_named() {
        let g = from_edges(3, &[(1, 2), (2, 3), (3, 2)]);
        let cycle = find_cycle(&g).unwrap();
        assert_eq!(cycle.len(), 3);
        assert_eq!(cycle.first(), cycle.last());
        assert!(cycle.contains(&2) && cycle.contains(&3));
        assert!(!GraphStats::compute(&g).is_dag);
        assert_eq!(find_cycle(&from_edges(2, &[(1, 1)])), Some(vec![1, 1]));
    }

    #[test]
    fn retain_drops_rows_and_columns() {
        let g = from_edges(3, &[(1, 2), (2, 3)]);
        assert_eq!(
            retain(&g, &[true, false, true]),
            vec![vec![0, 0], vec![0, 0]]
        );
        assert_eq!(retain(&g, &[true, true, false]), from_edges(2, &[(1, 2)]));
    }
}
