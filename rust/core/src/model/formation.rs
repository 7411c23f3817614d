//! Distributed formation control, Section III-A of the paper.

use crate::model::graph::Graph;
use crate::{Real, Vec2};

/// Eq. (3): uf_i = c_f * sum_{j in N_i} w_ij ((p_j - p_i) - (p*_j - p*_i)).
#[inline]
pub fn u_formation(i: usize, p: &[Vec2], offsets: &[Vec2], graph: &Graph, c_f: Real) -> Vec2 {
    let mut acc = Vec2::zeros();
    for (j, w) in graph.neighbours(i) {
        acc += w * ((p[j] - p[i]) - (offsets[j] - offsets[i]));
    }
    c_f * acc
}

/// Eq. (4) as a metric: max over edges of ||(p_j - p_i) - (p*_j - p*_i)||; zero iff in formation.
pub fn formation_error(p: &[Vec2], offsets: &[Vec2], graph: &Graph) -> Real {
    graph.edges().map(|((i, j), _)| ((p[j] - p[i]) - (offsets[j] - offsets[i])).norm()).fold(0.0, Real::max)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn path3() -> Graph {
        Graph::new(3, &[[0, 1], [1, 2]], &[1.0, 2.0]).unwrap()
    }

    #[test]
    fn no_formation_input_in_formation() {
        let offsets = [Vec2::new(0.0, 0.0), Vec2::new(0.0, 3.0), Vec2::new(-2.0, 0.0)];
        // Any translation of the offsets is in formation.
        let shift = Vec2::new(5.5, -1.25);
        let p: Vec<Vec2> = offsets.iter().map(|o| o + shift).collect();
        let g = path3();
        for i in 0..3 {
            let u = u_formation(i, &p, &offsets, &g, 10.0);
            assert!(u.norm() < 1e-13, "agent {i}: u_f = {u:?}, expected 0");
        }
        assert!(formation_error(&p, &offsets, &g) < 1e-14);
    }

    #[test]
    fn hand_computed_two_edge_case() {
        // p = (0,0), (1,0), (1,1); offsets zero; w_01 = 1, w_12 = 2; c_f = 10.
        let p = [Vec2::new(0.0, 0.0), Vec2::new(1.0, 0.0), Vec2::new(1.0, 1.0)];
        let o = [Vec2::zeros(); 3];
        let g = path3();
        // agent 1: 1*((0,0)-(1,0)) + 2*((1,1)-(1,0)) = (-1, 2), times 10.
        assert_eq!(u_formation(1, &p, &o, &g, 10.0), Vec2::new(-10.0, 20.0));
        assert_eq!(u_formation(0, &p, &o, &g, 10.0), Vec2::new(10.0, 0.0));
        assert_eq!(formation_error(&p, &o, &g), 1.0);
    }

    #[test]
    fn formation_inputs_sum_to_zero() {
        // 1^T (L (x) I2) = 0: the formation law never moves the centroid.
        let p = [Vec2::new(0.3, 2.0), Vec2::new(-1.0, 0.5), Vec2::new(4.0, 1.0)];
        let o = [Vec2::new(0.0, 0.0), Vec2::new(0.0, 3.0), Vec2::new(-2.0, 0.0)];
        let g = path3();
        let s: Vec2 = (0..3).map(|i| u_formation(i, &p, &o, &g, 10.0)).sum();
        assert!(s.norm() < 1e-12, "sum of u_f = {s:?}");
    }
}
