//! Distributed dynamic obstacle avoidance, Section III-C of the paper.
//!
//! Inside an obstacle (a collision, which the metrics count), eq. (8) taken literally points
//! *inward*, since p_i - p*_{i,k} then points toward the centre. We keep the barrier's intent
//! instead: alpha is the outward normal over the distance to the boundary, n_k / |d|, the same
//! formula as in the annulus (where n_k / d equals eq. (8) exactly). At the centre itself,
//! where n_k is undefined, n_k = +x.
//!
//! The barrier saturates: within [`MIN_DISTANCE`] = 1 mm of the boundary, on either side, 1/|d|
//! is replaced by the even quadratic (3 - (d / d_min)^2) / (2 d_min), which meets 1/|d| at
//! |d| = d_min with the same slope. So |alpha| <= 1.5 / d_min = 1500, and alpha is continuously
//! differentiable across the boundary (Lipschitz constant 1 / d_min^2 = 1e6). The paper's 1/d
//! grows without bound at the boundary, which a robot driven into an obstacle (a policy without
//! a shield) crosses: with a floor of 1e-12 m on d instead (and its kink) an error-controlled
//! integrator's step size underflows there. The saturation changes nothing for a robot that
//! stays 1 mm or more from every boundary (the law keeps the paper's robots about 0.4 m away):
//! there alpha is the paper's, bit for bit; for one that reaches the boundary it caps the
//! barrier's push on zeta at 1.5 c_alpha / d_min (6e5 m/s^2 at the paper's gains; in the
//! `paper_no_diffusion` mode, where alpha drives p directly, 6e5 m/s).

use crate::scenario::Obstacle;
use crate::{Real, Vec2};

/// Distance to the boundary within which alpha saturates, metres (module docs).
pub const MIN_DISTANCE: Real = 1e-3;

/// n / |d| with the saturation of the module docs: exactly n / |d| for |d| >= MIN_DISTANCE.
#[inline]
fn barrier(n: Vec2, d: Real) -> Vec2 {
    let a = d.abs();
    if a >= MIN_DISTANCE {
        n / a
    } else {
        let r = d / MIN_DISTANCE;
        n * ((3.0 - r * r) / (2.0 * MIN_DISTANCE))
    }
}

/// Signed distance d = ||p_i - c_k|| - R_k from p_i to obstacle k's boundary (< 0 inside).
#[inline]
pub fn boundary_distance(p_i: Vec2, obstacle: &Obstacle) -> Real {
    (p_i - obstacle.center).norm() - obstacle.radius
}

/// Switching function of eq. (8): s = d - R_safe; the annulus term is on iff s <= 0.
#[inline]
pub fn annulus_switch(p_i: Vec2, obstacle: &Obstacle, r_safe: Real) -> Real {
    boundary_distance(p_i, obstacle) - r_safe
}

#[inline]
fn outward_normal(p_i: Vec2, obstacle: &Obstacle) -> (Vec2, Real) {
    let dist = (p_i - obstacle.center).norm();
    (normal_at(p_i, obstacle, dist), dist)
}

/// The outward unit normal at p_i, given dist = ||p_i - c_k|| ((1, 0) at the centre).
#[inline]
fn normal_at(p_i: Vec2, obstacle: &Obstacle, dist: Real) -> Vec2 {
    if dist > 0.0 {
        (p_i - obstacle.center) / dist
    } else {
        Vec2::new(1.0, 0.0)
    }
}

/// Eq. (9): the point of obstacle k's boundary nearest to p_i, c_k + R_k (p_i - c_k)/||p_i - c_k||.
#[inline]
pub fn nearest_boundary_point(p_i: Vec2, obstacle: &Obstacle) -> Vec2 {
    let (n, _) = outward_normal(p_i, obstacle);
    obstacle.center + obstacle.radius * n
}

/// Eq. (9) with dist = ||p_i - c_k|| already known (the obstacle sensor ranks obstacles by it,
/// then needs the points of the nearest: one square root for both).
#[inline]
pub(crate) fn nearest_boundary_point_at(p_i: Vec2, obstacle: &Obstacle, dist: Real) -> Vec2 {
    obstacle.center + obstacle.radius * normal_at(p_i, obstacle, dist)
}

/// Eq. (8): barrier repulsion alpha_i^k, (p_i - p*_{i,k}) / ||p_i - p*_{i,k}||^2 inside the safe
/// annulus (d <= R_safe), zero outside; outward inside the obstacle (module docs).
#[inline]
pub fn alpha(p_i: Vec2, obstacle: &Obstacle, r_safe: Real) -> Vec2 {
    let (n, dist) = outward_normal(p_i, obstacle);
    let d = dist - obstacle.radius;
    if d > r_safe {
        Vec2::zeros()
    } else {
        barrier(n, d)
    }
}

/// Eq. (8) as the unswitched annulus term: alpha_i^k assuming the annulus is active. The
/// integrators use this with a switching state held fixed between located crossings.
#[inline]
pub fn alpha_active(p_i: Vec2, obstacle: &Obstacle) -> Vec2 {
    let (n, dist) = outward_normal(p_i, obstacle);
    barrier(n, dist - obstacle.radius)
}

/// Eq. (8) summed over obstacles in range: ualpha_i = c_alpha sum_k alpha_i^k(p_i).
pub fn u_alpha(p_i: Vec2, obstacles: &[Obstacle], r_safe: Real, c_alpha: Real) -> Vec2 {
    let s: Vec2 = obstacles.iter().map(|o| alpha(p_i, o, r_safe)).sum();
    c_alpha * s
}

/// Eq. (10): d zeta_i / dt = c_zeta sum_j w_ij (zeta_j - zeta_i) + ualpha_i.
#[inline]
pub fn zeta_rate(i: usize, zeta: &[Vec2], graph: &crate::model::graph::Graph, u_alpha_i: Vec2, c_zeta: Real) -> Vec2 {
    let mut acc = Vec2::zeros();
    for (j, w) in graph.neighbours(i) {
        acc += w * (zeta[j] - zeta[i]);
    }
    c_zeta * acc + u_alpha_i
}

/// Eq. (11): the avoidance input is the controller state, uo_i = zeta_i.
#[inline]
pub fn u_obstacle(zeta_i: Vec2) -> Vec2 {
    zeta_i
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::graph::Graph;

    const O: Obstacle = Obstacle { center: Vec2::new(4.0, 7.0), radius: 0.75 };

    #[test]
    fn nearest_boundary_point_hand_computed() {
        let p = Vec2::new(4.0, 9.0);
        assert_eq!(nearest_boundary_point(p, &O), Vec2::new(4.0, 7.75));
        let q = Vec2::new(7.0, 11.0); // direction (3, 4)/5
        let b = nearest_boundary_point(q, &O);
        assert!((b - Vec2::new(4.45, 7.6)).norm() < 1e-14, "{b:?}");
    }

    #[test]
    fn alpha_is_zero_outside_the_annulus() {
        for p in [Vec2::new(4.0, 9.0), Vec2::new(5.26, 7.0), Vec2::new(-3.0, 0.0)] {
            assert_eq!(alpha(p, &O, 0.5), Vec2::zeros(), "p = {p:?}");
        }
    }

    #[test]
    fn alpha_inside_the_annulus_matches_eq_8_and_has_magnitude_one_over_d() {
        // d = 0.2 above the obstacle: alpha = (0, 0.2)/0.04 = (0, 5).
        let p = Vec2::new(4.0, 7.95);
        let a = alpha(p, &O, 0.5);
        assert!((a - Vec2::new(0.0, 5.0)).norm() < 1e-12, "{a:?}");
        // Literal eq. (8) at a generic point of the annulus.
        let q = Vec2::new(4.3, 7.9);
        let ps = nearest_boundary_point(q, &O);
        let lit = (q - ps) / (q - ps).norm_squared();
        let d = boundary_distance(q, &O);
        assert!(d > 0.0 && d < 0.5);
        assert!((alpha(q, &O, 0.5) - lit).norm() < 1e-12);
        assert!((alpha(q, &O, 0.5).norm() - 1.0 / d).abs() < 1e-12);
        // On the annulus rim (d = R_safe, inclusive) the term is on: magnitude 1/R_safe.
        let rim = Vec2::new(4.0, 7.0 + 0.75 + 0.5);
        assert!((alpha(rim, &O, 0.5).norm() - 2.0).abs() < 1e-12);
        let c = 400.0 * alpha(p, &O, 0.5);
        assert!((u_alpha(p, &[O], 0.5, 400.0) - c).norm() < 1e-12);
    }

    #[test]
    fn alpha_inside_an_obstacle_points_outward() {
        let p = Vec2::new(4.0, 7.5); // 0.25 inside the boundary
        let a = alpha(p, &O, 0.5);
        assert!(a.y > 0.0 && (a.norm() - 4.0).abs() < 1e-12, "{a:?}");
        assert!(alpha(O.center, &O, 0.5).norm().is_finite());
    }

    #[test]
    fn the_barrier_saturates_smoothly_within_a_millimetre_of_the_boundary() {
        let at = |d: Real| alpha(Vec2::new(4.0, 7.0 + 0.75 + d), &O, 0.5).y;
        // Unchanged from 1 mm on; bounded by 1.5 / MIN_DISTANCE; even in d; C1 at +-1 mm.
        assert_eq!(at(2e-3), 1.0 / (7.0 + 0.75 + 2e-3 - 7.0 - 0.75));
        assert!((at(0.0) - 1.5 / MIN_DISTANCE).abs() < 1e-9, "{}", at(0.0));
        assert!((at(5e-4) - at(-5e-4)).abs() < 1e-6);
        let e = 1e-9;
        let slope = |d: Real| (at(d + e) - at(d - e)) / (2.0 * e);
        for d in [MIN_DISTANCE, -MIN_DISTANCE] {
            let (lo, hi) = (slope(d - 1e-7), slope(d + 1e-7));
            assert!((lo - hi).abs() < 1e-2 * lo.abs(), "slope at {d}: {lo} vs {hi}");
        }
        assert!(at(-0.3) > 0.0, "outward inside");
    }

    #[test]
    fn u_alpha_sums_over_obstacles_in_range() {
        let o2 = Obstacle { center: Vec2::new(6.0, 7.0), radius: 0.75 };
        let p = Vec2::new(5.0, 7.0); // d = 0.25 to both
        let u = u_alpha(p, &[O, o2], 0.5, 400.0);
        assert!(u.norm() < 1e-12, "opposite pushes cancel: {u:?}");
    }

    #[test]
    fn mean_of_zeta_moves_only_by_mean_of_u_alpha() {
        let g = Graph::new(4, &[[0, 1], [1, 2], [2, 3], [0, 2]], &[1.0, 0.5, 2.0, 1.5]).unwrap();
        let zeta = [Vec2::new(1.0, -2.0), Vec2::new(0.5, 3.0), Vec2::new(-4.0, 0.0), Vec2::new(2.0, 2.0)];
        let ua = [Vec2::new(10.0, 0.0), Vec2::zeros(), Vec2::new(0.0, -3.0), Vec2::zeros()];
        let mean_rate: Vec2 = (0..4).map(|i| zeta_rate(i, &zeta, &g, ua[i], 10.0)).sum::<Vec2>() / 4.0;
        let mean_ua: Vec2 = ua.iter().sum::<Vec2>() / 4.0;
        assert!((mean_rate - mean_ua).norm() < 1e-12, "{mean_rate:?} vs {mean_ua:?}");
    }

    #[test]
    fn zeta_rate_hand_computed() {
        let g = Graph::new(2, &[[0, 1]], &[2.0]).unwrap();
        let zeta = [Vec2::new(1.0, 0.0), Vec2::new(0.0, 1.0)];
        let r = zeta_rate(0, &zeta, &g, Vec2::new(0.5, 0.5), 10.0);
        // 10 * 2 * (-1, 1) + (0.5, 0.5)
        assert_eq!(r, Vec2::new(-19.5, 20.5));
        assert_eq!(u_obstacle(zeta[1]), zeta[1]);
    }
}
