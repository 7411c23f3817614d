//! Control-barrier-function filter (Ames et al. 2017, the paper's ref. [8]) for one single
//! integrator among circular obstacles.
//!
//! h_k(p) = ||p - c_k|| - R_k - margin; the filter returns the u closest to u_nom with
//! dh_k/dt = n_k . u >= -kappa h_k for every k. Held over a step of length dt with
//! kappa dt <= 1, it keeps h_k >= 0 exactly in discrete time, since h_k is convex in p:
//! h_k(p + u dt) >= h_k(p) + n_k . u dt >= (1 - kappa dt) h_k(p).

use crate::scenario::Obstacle;
use crate::{Real, Vec2};

/// Result of the filter.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Filtered {
    pub u: Vec2,
    /// false when the constraints admit no common u (then the most violated one is met).
    pub feasible: bool,
}

const TOL: Real = 1e-12;

/// The CBF-QP min ||u - u_nom||^2 s.t. n_k . u >= -kappa h_k, solved exactly by enumerating
/// the faces of the feasible polygon (0, 1 or 2 active constraints; the problem is 2-D).
pub fn cbf_filter(p: Vec2, u_nom: Vec2, obstacles: &[Obstacle], margin: Real, kappa: Real) -> Filtered {
    // Constraint k: a_k . u >= b_k with |a_k| = 1.
    let cons = |k: usize| -> (Vec2, Real) {
        let o = &obstacles[k];
        let r = p - o.center;
        let dist = r.norm();
        let a = if dist > 0.0 { r / dist } else { Vec2::new(1.0, 0.0) };
        (a, -kappa * (dist - o.radius - margin))
    };
    let m = obstacles.len();
    let ok = |u: Vec2| {
        (0..m).all(|k| {
            let (a, b) = cons(k);
            a.dot(&u) >= b - TOL
        })
    };
    if ok(u_nom) {
        return Filtered { u: u_nom, feasible: true };
    }
    let mut best: Option<(Real, Vec2)> = None;
    let mut consider = |u: Vec2| {
        let d = (u - u_nom).norm_squared();
        if best.is_none_or(|(bd, _)| d < bd) {
            best = Some((d, u));
        }
    };
    for k in 0..m {
        let (a, b) = cons(k);
        let v = b - a.dot(&u_nom);
        if v > 0.0 {
            let u = u_nom + v * a;
            if ok(u) {
                consider(u);
            }
        }
    }
    for k in 0..m {
        for l in k + 1..m {
            let (a1, b1) = cons(k);
            let (a2, b2) = cons(l);
            let det = a1.x * a2.y - a1.y * a2.x;
            if det.abs() < 1e-12 {
                continue;
            }
            let u = Vec2::new((b1 * a2.y - a1.y * b2) / det, (a1.x * b2 - b1 * a2.x) / det);
            if ok(u) {
                consider(u);
            }
        }
    }
    match best {
        Some((_, u)) => Filtered { u, feasible: true },
        None => {
            // Infeasible: satisfy the most violated constraint (the nearest obstacle).
            let k = (0..m)
                .max_by(|&i, &j| {
                    let (ai, bi) = cons(i);
                    let (aj, bj) = cons(j);
                    (bi - ai.dot(&u_nom)).total_cmp(&(bj - aj.dot(&u_nom)))
                })
                .expect("m > 0 here: u_nom violates some constraint");
            let (a, b) = cons(k);
            Filtered { u: u_nom + (b - a.dot(&u_nom)) * a, feasible: false }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const O: Obstacle = Obstacle { center: Vec2::new(0.0, 0.0), radius: 1.0 };

    #[test]
    fn inactive_far_from_obstacles() {
        let f = cbf_filter(Vec2::new(5.0, 0.0), Vec2::new(-1.0, 0.0), &[O], 0.1, 5.0);
        assert_eq!(f.u, Vec2::new(-1.0, 0.0));
    }

    #[test]
    fn one_active_constraint_closed_form() {
        // h = 2 - 1 - 0.1 = 0.9, kappa = 1: n . u >= -0.9, n = +x. u_nom = (-2, 1).
        let f = cbf_filter(Vec2::new(2.0, 0.0), Vec2::new(-2.0, 1.0), &[O], 0.1, 1.0);
        assert!(f.feasible);
        assert!((f.u - Vec2::new(-0.9, 1.0)).norm() < 1e-12, "{:?}", f.u);
    }

    #[test]
    fn two_active_constraints_meet_at_a_vertex() {
        let o2 = Obstacle { center: Vec2::new(4.0, 0.0), radius: 1.0 };
        // Between two obstacles: h = 1 - 0 = 1 to each (margin 0), kappa = 1:
        // u.x >= -1 and -u.x >= -1. Nominal (3, 0) -> (1, 0).
        let f = cbf_filter(Vec2::new(2.0, 0.0), Vec2::new(3.0, 0.5), &[O, o2], 0.0, 1.0);
        assert!(f.feasible && (f.u - Vec2::new(1.0, 0.5)).norm() < 1e-12, "{:?}", f.u);
    }

    #[test]
    fn held_filtered_input_keeps_h_nonnegative() {
        let dt = 0.01;
        let kappa = 50.0;
        let mut p = Vec2::new(1.5, 0.2);
        for _ in 0..2000 {
            let f = cbf_filter(p, Vec2::new(-30.0, -1.0), &[O], 0.1, kappa);
            p += f.u * dt;
            let h = (p - O.center).norm() - 1.1;
            assert!(h >= -1e-12, "h = {h}");
        }
    }
}
