//! Coordinated group stabilisation, Section III-B of the paper, with the centroid driven to a goal g.

use crate::{Real, Vec2};

/// Centroid p_cen = (1/N) sum_i p_i of Definition 2.4.
#[inline]
pub fn centroid(p: &[Vec2]) -> Vec2 {
    let s: Vec2 = p.iter().sum();
    s / p.len() as Real
}

/// Eq. (6): ug = -c_P (p_cen - g) + c_I gamma, broadcast to every agent (eq. (7)).
#[inline]
pub fn u_group(p_cen: Vec2, gamma: Vec2, goal: Vec2, c_p: Real, c_i: Real) -> Vec2 {
    -c_p * (p_cen - goal) + c_i * gamma
}

/// Eq. (6): d gamma / dt = -(p_cen - g).
#[inline]
pub fn gamma_rate(p_cen: Vec2, goal: Vec2) -> Vec2 {
    goal - p_cen
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hand_computed_group_command() {
        let p = [Vec2::new(1.0, 2.0), Vec2::new(3.0, 4.0)];
        let c = centroid(&p);
        assert_eq!(c, Vec2::new(2.0, 3.0));
        let u = u_group(c, Vec2::new(1.0, -1.0), Vec2::new(0.0, 1.0), 1.0, 0.9);
        // -(2, 2) + 0.9 (1, -1) = (-1.1, -2.9)
        assert!((u - Vec2::new(-1.1, -2.9)).norm() < 1e-15, "{u:?}");
        assert_eq!(gamma_rate(c, Vec2::new(0.0, 1.0)), Vec2::new(-2.0, -2.0));
    }

    #[test]
    fn equilibrium_at_goal_with_zero_integral() {
        let g = Vec2::new(-3.0, 7.0);
        assert_eq!(u_group(g, Vec2::zeros(), g, 1.0, 0.9), Vec2::zeros());
        assert_eq!(gamma_rate(g, g), Vec2::zeros());
    }
}
