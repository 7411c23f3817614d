//! The undirected, weighted formation graph G(V, E) of Section II and its Laplacian L.

use crate::error::{Error, Result};
use crate::Real;

/// Undirected graph with positive weights w_ij = w_ji, stored as compressed neighbour lists.
#[derive(Clone, Debug, PartialEq)]
pub struct Graph {
    n: usize,
    edges: Vec<(usize, usize)>,
    weights: Vec<Real>,
    /// Neighbours of agent i with their weights are `adj[start[i]..start[i + 1]]` (one slice
    /// per lookup: the right-hand side and the outputs walk them for every agent).
    start: Vec<usize>,
    adj: Vec<(usize, Real)>,
}

impl Graph {
    /// Builds and checks the graph: indices in range, no self-loop, no duplicate, weights > 0,
    /// connected (the paper assumes a connected graph, Section II).
    pub fn new(n: usize, edges: &[[usize; 2]], weights: &[Real]) -> Result<Self> {
        assert_eq!(edges.len(), weights.len(), "caller checks the weights' length");
        let mut seen = std::collections::BTreeMap::new();
        for (e, &[i, j]) in edges.iter().enumerate() {
            for a in [i, j] {
                if a >= n {
                    return Err(Error::invalid(
                        format!("graph.edges[{e}]"),
                        format!("edge [{i}, {j}] names agent {a}, but there are {n} agents (indexed from 0)"),
                    ));
                }
            }
            if i == j {
                return Err(Error::invalid(format!("graph.edges[{e}]"), format!("self-loop [{i}, {j}]")));
            }
            let key = (i.min(j), i.max(j));
            if let Some(first) = seen.insert(key, e) {
                return Err(Error::invalid(
                    format!("graph.edges[{e}]"),
                    format!("edge [{i}, {j}] duplicates graph.edges[{first}] (the graph is undirected)"),
                ));
            }
            let w = weights[e];
            if !w.is_finite() || w <= 0.0 {
                return Err(Error::invalid(format!("graph.weights[{e}]"), format!("must be finite and > 0, got {w}")));
            }
        }
        let mut deg = vec![0usize; n];
        for &[i, j] in edges {
            deg[i] += 1;
            deg[j] += 1;
        }
        let mut start = vec![0usize; n + 1];
        for i in 0..n {
            start[i + 1] = start[i] + deg[i];
        }
        let mut fill = start.clone();
        let mut adj = vec![(0usize, 0.0); start[n]];
        for (e, &[i, j]) in edges.iter().enumerate() {
            for (a, b) in [(i, j), (j, i)] {
                adj[fill[a]] = (b, weights[e]);
                fill[a] += 1;
            }
        }
        let g = Graph { n, edges: edges.iter().map(|&[i, j]| (i, j)).collect(), weights: weights.to_vec(), start, adj };
        let unreached = g.unreached_from_0();
        if !unreached.is_empty() {
            return Err(Error::invalid(
                "graph.edges",
                format!("the graph is not connected: agents {unreached:?} cannot be reached from agent 0"),
            ));
        }
        Ok(g)
    }

    fn unreached_from_0(&self) -> Vec<usize> {
        if self.n == 0 {
            return vec![];
        }
        let mut seen = vec![false; self.n];
        let mut stack = vec![0usize];
        seen[0] = true;
        while let Some(i) = stack.pop() {
            for (j, _) in self.neighbours(i) {
                if !seen[j] {
                    seen[j] = true;
                    stack.push(j);
                }
            }
        }
        (0..self.n).filter(|&i| !seen[i]).collect()
    }

    /// Number of agents (nodes).
    pub fn num_nodes(&self) -> usize {
        self.n
    }

    /// The edges (i, j) as given, and their weights.
    pub fn edges(&self) -> impl Iterator<Item = ((usize, usize), Real)> + '_ {
        self.edges.iter().copied().zip(self.weights.iter().copied())
    }

    /// Number of edges.
    pub fn num_edges(&self) -> usize {
        self.edges.len()
    }

    /// Neighbours j in N_i with their weights w_ij.
    #[inline]
    pub fn neighbours(&self, i: usize) -> impl Iterator<Item = (usize, Real)> + '_ {
        self.adj[self.start[i]..self.start[i + 1]].iter().copied()
    }

    /// Degree of agent i.
    pub fn degree(&self, i: usize) -> usize {
        self.start[i + 1] - self.start[i]
    }

    /// Largest degree.
    pub fn max_degree(&self) -> usize {
        (0..self.n).map(|i| self.degree(i)).max().unwrap_or(0)
    }

    /// Dense Laplacian L = D - W (row-major N x N), for tests and analysis.
    pub fn laplacian(&self) -> Vec<Real> {
        let n = self.n;
        let mut l = vec![0.0; n * n];
        for ((i, j), w) in self.edges() {
            l[i * n + j] -= w;
            l[j * n + i] -= w;
            l[i * n + i] += w;
            l[j * n + j] += w;
        }
        l
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn triangle() -> Graph {
        Graph::new(3, &[[0, 1], [1, 2], [0, 2]], &[1.0, 2.0, 0.5]).unwrap()
    }

    #[test]
    fn laplacian_rows_and_columns_sum_to_zero() {
        let g = triangle();
        let l = g.laplacian();
        for i in 0..3 {
            let row: Real = (0..3).map(|j| l[i * 3 + j]).sum();
            let col: Real = (0..3).map(|j| l[j * 3 + i]).sum();
            assert!(row.abs() < 1e-15 && col.abs() < 1e-15, "row {i}: {row}, col {i}: {col}");
        }
        assert_eq!(l[0], 1.5);
        assert_eq!(l[1], -1.0);
    }

    #[test]
    fn neighbours_are_symmetric_with_weights() {
        let g = triangle();
        let n1: Vec<_> = g.neighbours(1).collect();
        assert_eq!(n1, vec![(0, 1.0), (2, 2.0)]);
        assert_eq!(g.max_degree(), 2);
    }

    #[test]
    fn disconnected_graph_is_rejected_with_the_unreached_agents() {
        let e = Graph::new(4, &[[0, 1], [2, 3]], &[1.0, 1.0]).unwrap_err();
        assert!(e.to_string().contains("not connected") && e.to_string().contains("[2, 3]"), "{e}");
    }

    #[test]
    fn bad_edges_are_rejected() {
        let e = Graph::new(3, &[[0, 3]], &[1.0]).unwrap_err().to_string();
        assert!(e.contains("graph.edges[0]") && e.contains("agent 3"), "{e}");
        let e = Graph::new(3, &[[1, 1]], &[1.0]).unwrap_err().to_string();
        assert!(e.contains("self-loop"), "{e}");
        let e = Graph::new(3, &[[0, 1], [1, 0]], &[1.0, 1.0]).unwrap_err().to_string();
        assert!(e.contains("graph.edges[1]") && e.contains("duplicates graph.edges[0]"), "{e}");
        let e = Graph::new(2, &[[0, 1]], &[-1.0]).unwrap_err().to_string();
        assert!(e.contains("graph.weights[0]") && e.contains("-1"), "{e}");
    }
}
