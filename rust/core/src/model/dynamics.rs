//! The closed loop: plant (1) under the combined law (2), with the controller states of (6), (10).
//!
//! The state is one flat vector `y = [p (2N) | zeta (2N) | gamma (2) | effort (1)]`, so the
//! integrators are plain vector code; `effort` is the running integral of sum_i ||u_i||^2, carried
//! as a quadrature so that it is integrated to the same accuracy as the state.
//! The discrete part of the hybrid state is `active[i * m + k]`: whether agent i's annulus
//! term for obstacle k is switched on (eq. (8)). Between located crossings it is held fixed.

use bytemuck::cast_slice;

use crate::model::avoidance::{alpha_active, annulus_switch, u_obstacle};
use crate::model::formation::u_formation;
use crate::model::group::{centroid, gamma_rate, u_group};
use crate::scenario::Scenario;
use crate::{Real, Vec2};

/// Index arithmetic of the flat state vector.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Layout {
    pub n: usize,
}

impl Layout {
    /// Length of y.
    pub const fn len(self) -> usize {
        4 * self.n + 3
    }
    /// Always false: y holds at least gamma and effort.
    pub const fn is_empty(self) -> bool {
        false
    }
    pub const fn zeta(self) -> usize {
        2 * self.n
    }
    pub const fn gamma(self) -> usize {
        4 * self.n
    }
    pub const fn effort(self) -> usize {
        4 * self.n + 2
    }
    /// Positions as points.
    #[inline]
    pub fn p(self, y: &[Real]) -> &[Vec2] {
        cast_slice(&y[..2 * self.n])
    }
    /// Avoidance states as vectors.
    #[inline]
    pub fn zetas(self, y: &[Real]) -> &[Vec2] {
        cast_slice(&y[2 * self.n..4 * self.n])
    }
    #[inline]
    pub fn gamma_of(self, y: &[Real]) -> Vec2 {
        Vec2::new(y[4 * self.n], y[4 * self.n + 1])
    }
}

/// How agent i's velocity input u_i is formed during an env step (held between env steps).
#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub enum AgentInput {
    /// The paper's law, eq. (2): u_i = uf_i + ug + uo_i.
    #[default]
    Law,
    /// u_i = v.
    Replace(Vec2),
    /// u_i = eq. (2) + v.
    Residual(Vec2),
    /// u_i = v + zeta_i: the paper's avoidance term (11) added to an external input (eq. (2) with
    /// uf + ug replaced).
    ReplacePlusZeta(Vec2),
    /// u_i = uf_i + ug + ualpha_i: eq. (8) applied directly, without the diffusion of eq. (10)
    /// (the `paper_no_diffusion` baseline); zeta_i is then held at its value.
    LawNoDiffusion,
}

/// Initial flat state from a scenario.
pub fn initial_state(sc: &Scenario) -> Vec<Real> {
    let l = Layout { n: sc.num_agents() };
    let mut y = vec![0.0; l.len()];
    for (i, (p, z)) in sc.initial_positions().iter().zip(sc.initial_zeta()).enumerate() {
        y[2 * i] = p.x;
        y[2 * i + 1] = p.y;
        y[l.zeta() + 2 * i] = z.x;
        y[l.zeta() + 2 * i + 1] = z.y;
    }
    let g = sc.initial_gamma();
    y[l.gamma()] = g.x;
    y[l.gamma() + 1] = g.y;
    y
}

/// The switching state implied by positions alone: on iff s = d - R_safe <= 0 (eq. (8)).
pub fn active_from_positions(sc: &Scenario, y: &[Real], active: &mut [bool]) {
    let l = Layout { n: sc.num_agents() };
    let m = sc.num_obstacles();
    for (i, p) in l.p(y).iter().enumerate() {
        for (k, o) in sc.obstacles.iter().enumerate() {
            active[i * m + k] = annulus_switch(*p, o, sc.r_safe) <= 0.0;
        }
    }
}

/// Eq. (2): the paper's u_i = uf_i + ug + uo_i at state y (the reference action).
pub fn law_input(sc: &Scenario, y: &[Real], i: usize) -> Vec2 {
    let l = Layout { n: sc.num_agents() };
    let p = l.p(y);
    let g = &sc.gains;
    let ug = u_group(centroid(p), l.gamma_of(y), sc.goal, g.c_p, g.c_i);
    u_formation(i, p, &sc.offsets, &sc.graph, g.c_f) + ug + u_obstacle(l.zetas(y)[i])
}

/// Closed-loop right-hand side of eqs. (1), (2), (6), (10) for a fixed switching state.
///
/// `inputs` is empty (every agent follows the law) or has one entry per agent.
pub fn rhs(sc: &Scenario, y: &[Real], active: &[bool], inputs: &[AgentInput], dy: &mut [Real]) {
    let n = sc.num_agents();
    let m = sc.num_obstacles();
    let l = Layout { n };
    let p = l.p(y);
    let zeta = l.zetas(y);
    let g = &sc.gains;
    let p_cen = centroid(p);
    let ug = u_group(p_cen, l.gamma_of(y), sc.goal, g.c_p, g.c_i);
    let mut effort = 0.0;
    let (dp, rest) = dy.split_at_mut(2 * n);
    let (dz, rest) = rest.split_at_mut(2 * n);
    for i in 0..n {
        // Eq. (8): ualpha_i / c_alpha, summed over the active annuli.
        let mut a = Vec2::zeros();
        for (k, o) in sc.obstacles.iter().enumerate() {
            if active[i * m + k] {
                a += alpha_active(p[i], o);
            }
        }
        let input = inputs.get(i).copied().unwrap_or_default();
        let law = || u_formation(i, p, &sc.offsets, &sc.graph, g.c_f) + ug;
        let u = match input {
            AgentInput::Law => law() + u_obstacle(zeta[i]),
            AgentInput::Replace(v) => v,
            AgentInput::Residual(v) => law() + u_obstacle(zeta[i]) + v,
            AgentInput::ReplacePlusZeta(v) => v + zeta[i],
            AgentInput::LawNoDiffusion => law() + g.c_alpha * a,
        };
        dp[2 * i] = u.x;
        dp[2 * i + 1] = u.y;
        effort += u.norm_squared();

        // Eq. (10) with ualpha_i = c_alpha * a.
        let rz = if input == AgentInput::LawNoDiffusion {
            Vec2::zeros()
        } else {
            let mut diff = Vec2::zeros();
            for (j, w) in sc.graph.neighbours(i) {
                diff += w * (zeta[j] - zeta[i]);
            }
            g.c_zeta * diff + g.c_alpha * a
        };
        dz[2 * i] = rz.x;
        dz[2 * i + 1] = rz.y;
    }
    let gr = gamma_rate(p_cen, sc.goal);
    rest[0] = gr.x;
    rest[1] = gr.y;
    rest[2] = effort;
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::avoidance::{u_alpha, zeta_rate};
    use crate::scenario::builtin;

    #[test]
    fn rhs_matches_the_pure_laws() {
        let sc = builtin::load("paper_fig1_v0").unwrap();
        let n = sc.num_agents();
        let l = Layout { n };
        let mut y = initial_state(&sc);
        // Put agent 0 in O1's annulus and give zeta a value.
        y[0] = 4.0;
        y[1] = 7.0 + 0.75 + 0.3;
        y[l.zeta() + 3] = 0.7;
        let mut active = vec![false; n * sc.num_obstacles()];
        active_from_positions(&sc, &y, &mut active);
        assert_eq!(active, vec![true, false, false, false, false, false]);
        let mut dy = vec![0.0; l.len()];
        rhs(&sc, &y, &active, &[], &mut dy);
        let p = l.p(&y);
        let zeta = l.zetas(&y);
        for i in 0..n {
            let u = law_input(&sc, &y, i);
            assert_eq!(Vec2::new(dy[2 * i], dy[2 * i + 1]), u);
            let ua = u_alpha(p[i], &sc.obstacles, sc.r_safe, sc.gains.c_alpha);
            let zr = zeta_rate(i, zeta, &sc.graph, ua, sc.gains.c_zeta);
            let got = Vec2::new(dy[l.zeta() + 2 * i], dy[l.zeta() + 2 * i + 1]);
            assert!((got - zr).norm() < 1e-12, "agent {i}: {got:?} vs {zr:?}");
        }
    }
}
