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
    rhs_sliding(sc, y, active, inputs, None, dy)
}

/// Rate at which the sliding treatment pulls a drift off the rim back to s = ds/dt = 0, 1/s:
/// the equivalent control targets d2s/dt2 = -2 w ds/dt - w^2 s (critically damped), slow next
/// to a substep (w h = 0.125 at h = 1.25 ms), fast next to the group's motion.
pub const SLIDING_RATE: Real = 100.0;

/// Eqs. (8), (10), (11): whether agent i's input mode lets the switch act on d2s/dt2 through zeta_i
/// (eq. (11)): the law, the residual and the law's avoidance term on a policy. (`Replace` does
/// not feel zeta, and in `LawNoDiffusion` alpha drives p directly, a first-order switch.)
pub fn slides_through_zeta(input: AgentInput) -> bool {
    matches!(input, AgentInput::Law | AgentInput::Residual(_) | AgentInput::ReplacePlusZeta(_))
}

/// Eqs. (1)-(11) on a rim: the equivalent control (Filippov) of the switch of `pair` = i m + k.
///
/// With s = ||p_i - c_k|| - R_k - R_safe, n the outward normal and r = ||p_i - c_k||:
/// ds/dt = n . u_i and d2s/dt2 = (|u_i|^2 - (n . u_i)^2) / r + n . du_i/dt, in which the switch
/// enters through dzeta_i/dt (eqs. (10), (11)) as lambda c_alpha n . alpha_i, lambda in [0, 1]
/// (0: off, 1: on). Given `dy`, the right-hand side with the pair off, returns the unclamped
/// (lambda, lambda_eq): lambda keeps the motion on the second-order sliding set s = ds/dt = 0
/// with the [`SLIDING_RATE`] correction of a drift, lambda_eq = -(d2s/dt2 with the pair off) /
/// (c_alpha n . alpha_i) is the equivalent control itself; the motion slides while lambda_eq
/// lies in [0, 1] (Filippov's condition). None if agent i's mode does not slide through zeta.
pub fn sliding_lambda(
    sc: &Scenario,
    y: &[Real],
    inputs: &[AgentInput],
    pair: usize,
    dy: &[Real],
) -> Option<(Real, Real)> {
    let n = sc.num_agents();
    let m = sc.num_obstacles();
    let (i, k) = (pair / m, pair % m);
    let input = inputs.get(i).copied().unwrap_or_default();
    if !slides_through_zeta(input) {
        return None;
    }
    let l = Layout { n };
    let o = &sc.obstacles[k];
    let p = l.p(y)[i];
    let rel = p - o.center;
    let r = rel.norm();
    if r <= 0.0 {
        return None;
    }
    let nrm = rel / r;
    let s = r - o.radius - sc.r_safe;
    let u = l.p(dy);
    let ui = u[i];
    let sd = nrm.dot(&ui);
    // du_i/dt with the pair off: eq. (11)'s dzeta_i/dt, plus eqs. (3), (6) differentiated for
    // the law's modes.
    let mut dui = Vec2::new(dy[l.zeta() + 2 * i], dy[l.zeta() + 2 * i + 1]);
    if !matches!(input, AgentInput::ReplacePlusZeta(_)) {
        let g = &sc.gains;
        let mut form = Vec2::zeros();
        for (j, w) in sc.graph.neighbours(i) {
            form += w * (u[j] - ui);
        }
        let ubar = u.iter().sum::<Vec2>() / n as Real;
        let gamma_rate = Vec2::new(dy[l.gamma()], dy[l.gamma() + 1]);
        dui += g.c_f * form - g.c_p * ubar + g.c_i * gamma_rate;
    }
    let a0 = (ui.norm_squared() - sd * sd) / r + nrm.dot(&dui);
    let b = sc.gains.c_alpha * nrm.dot(&alpha_active(p, o));
    if b.is_nan() || b <= 0.0 {
        return None;
    }
    let w = SLIDING_RATE;
    Some(((-a0 - 2.0 * w * sd - w * w * s) / b, -a0 / b))
}

/// Eqs. (1), (2), (6), (10) with the Filippov motion on a rim: [`rhs`] with `sliding` =
/// Some(pair) on its rim: that pair's annulus term enters eq. (10)
/// weighted by its equivalent control lambda (clamped to [0, 1], [`sliding_lambda`]) instead of
/// the held switch. The other pairs as `active` says.
pub fn rhs_sliding(
    sc: &Scenario,
    y: &[Real],
    active: &[bool],
    inputs: &[AgentInput],
    sliding: Option<usize>,
    dy: &mut [Real],
) {
    rhs_held(sc, y, active, inputs, sliding, dy);
    let Some(pair) = sliding else { return };
    let Some((lambda, _)) = sliding_lambda(sc, y, inputs, pair, dy) else { return };
    let (n, m) = (sc.num_agents(), sc.num_obstacles());
    let (i, k) = (pair / m, pair % m);
    let l = Layout { n };
    let a = sc.gains.c_alpha * lambda.clamp(0.0, 1.0) * alpha_active(l.p(y)[i], &sc.obstacles[k]);
    dy[l.zeta() + 2 * i] += a.x;
    dy[l.zeta() + 2 * i + 1] += a.y;
}

/// Eqs. (1), (2), (6), (10): [`rhs`] with the pair `off` (if any) treated as inactive.
pub fn rhs_pair_off(
    sc: &Scenario,
    y: &[Real],
    active: &[bool],
    inputs: &[AgentInput],
    off: Option<usize>,
    dy: &mut [Real],
) {
    rhs_held(sc, y, active, inputs, off, dy)
}

fn rhs_held(sc: &Scenario, y: &[Real], active: &[bool], inputs: &[AgentInput], off: Option<usize>, dy: &mut [Real]) {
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
            if active[i * m + k] && off != Some(i * m + k) {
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

    /// ds/dt of agent 0 to obstacle 0 at y (u_0 does not depend on the switch in the law).
    fn s_rate(sc: &Scenario, y: &[Real], active: &[bool]) -> Real {
        let mut dy = vec![0.0; y.len()];
        rhs(sc, y, active, &[], &mut dy);
        let rel = Vec2::new(y[0], y[1]) - sc.obstacles[0].center;
        (rel / rel.norm()).dot(&Vec2::new(dy[0], dy[1]))
    }

    #[test]
    fn the_sliding_field_gives_the_second_derivative_its_equivalent_control_sets() {
        // Agent 0 near O1's rim in several states: along the sliding field f (lambda clamped),
        // d2s/dt2 by central differences of ds/dt equals c_alpha n.alpha (lambda_c - lambda_eq),
        // which is how lambda_eq is defined (eq. (10)'s switch weighted by lambda). Where the
        // clamp does not act it is the correction -2 w ds/dt - w^2 s.
        let sc = builtin::load("paper_fig1_v0").unwrap();
        let l = Layout { n: 3 };
        let o = sc.obstacles[0];
        let mut unclamped = 0;
        for case in 0..24 {
            let th = 0.3 + 0.25 * case as Real;
            let mut y = initial_state(&sc);
            let rim = o.radius + sc.r_safe + 1e-4 * (case % 3) as Real - 1e-4;
            y[0] = o.center.x + rim * th.cos();
            y[1] = o.center.y + rim * th.sin();
            // zeta_0 cancels the law's normal speed but for delta, so that ds/dt = delta is
            // small and lambda spans [0, 1] and beyond.
            let active = vec![true, false, false, false, false, false];
            let nrm = Vec2::new(th.cos(), th.sin());
            let mut d0 = vec![0.0; l.len()];
            rhs(&sc, &y, &active, &[], &mut d0);
            let delta = -0.6 + 0.05 * case as Real;
            let z = (delta - nrm.dot(&Vec2::new(d0[0], d0[1]))) * nrm;
            y[l.zeta()] = z.x;
            y[l.zeta() + 1] = z.y;
            let mut f = vec![0.0; l.len()];
            rhs_sliding(&sc, &y, &active, &[], Some(0), &mut f);
            let mut off = vec![0.0; l.len()];
            rhs_pair_off(&sc, &y, &active, &[], Some(0), &mut off);
            let (lam, eq) = sliding_lambda(&sc, &y, &[], 0, &off).unwrap();
            let eps = 1e-7;
            let yp: Vec<Real> = y.iter().zip(&f).map(|(a, b)| a + eps * b).collect();
            let ym: Vec<Real> = y.iter().zip(&f).map(|(a, b)| a - eps * b).collect();
            let sdd = (s_rate(&sc, &yp, &active) - s_rate(&sc, &ym, &active)) / (2.0 * eps);
            let b = sc.gains.c_alpha
                * (Vec2::new(y[0], y[1]) - o.center).normalize().dot(&alpha_active(Vec2::new(y[0], y[1]), &o));
            let want = b * (lam.clamp(0.0, 1.0) - eq);
            assert!(
                (sdd - want).abs() < 1e-4 * (1.0 + b),
                "case {case}: d2s/dt2 {sdd} vs {want} (lambda {lam}, eq {eq})"
            );
            if (0.0..=1.0).contains(&lam) {
                unclamped += 1;
                let s = (Vec2::new(y[0], y[1]) - o.center).norm() - o.radius - sc.r_safe;
                let sd = s_rate(&sc, &y, &active);
                let w = SLIDING_RATE;
                assert!((sdd + 2.0 * w * sd + w * w * s).abs() < 1e-4 * (1.0 + b), "case {case}");
            }
        }
        assert!(unclamped >= 2, "{unclamped} states with lambda in [0, 1]");
    }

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
