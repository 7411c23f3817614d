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
    rhs_held(sc, y, active, inputs, |_| NO_RIMS, dy)
}

/// The pairs (i m + k) robot i slides on: none, one rim, or two at once (a corner of two
/// overlapping annuli; the second slot only with the first).
pub type Rims = [Option<usize>; 2];

/// A robot on no rim.
pub const NO_RIMS: Rims = [None, None];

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

/// Eqs. (1)-(11) on a rim: the terms of the switch of `pair` = i m + k in the derivative of s it
/// enters.
///
/// With s = ||p_i - c_k|| - R_k - R_safe, n the outward normal and r = ||p_i - c_k||:
/// ds/dt = n . u_i and d2s/dt2 = (|u_i|^2 - (n . u_i)^2) / r + n . du_i/dt. Under the law (and
/// the modes whose u_i contains zeta_i, eq. (11)) the switch enters only d2s/dt2, through
/// dzeta_i/dt (eq. (10)), as lambda c_alpha n . alpha_i, lambda in [0, 1] (0: off, 1: on); the
/// u_j of the neighbours do not depend on any switch. Under `LawNoDiffusion` eq. (8) drives p_i
/// itself: the switch enters ds/dt = n . u_i (first order). Given `dy`, the right-hand side with
/// the pair off, returns [`RimTerms`]. None if agent i's mode does not slide (`Replace`).
pub fn rim_terms(sc: &Scenario, y: &[Real], inputs: &[AgentInput], pair: usize, dy: &[Real]) -> Option<RimTerms> {
    let n = sc.num_agents();
    let m = sc.num_obstacles();
    let (i, k) = (pair / m, pair % m);
    let input = inputs.get(i).copied().unwrap_or_default();
    let first_order = input == AgentInput::LawNoDiffusion;
    if !first_order && !slides_through_zeta(input) {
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
    let b = sc.gains.c_alpha * nrm.dot(&alpha_active(p, o));
    if b.is_nan() || b <= 0.0 {
        return None;
    }
    if first_order {
        // u_i = uf_i + ug + c_alpha sum alpha: ds/dt = n . u_i (pair off) + lambda b.
        return Some(RimTerms { s, sd, a0: sd, b, first_order });
    }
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
    Some(RimTerms { s, sd, a0, b, first_order })
}

/// The switching surface of one pair and the derivative of s its switch enters, from
/// [`rim_terms`]: d2s/dt2 = a0 + lambda b (second order), or ds/dt = a0 + lambda b (first).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RimTerms {
    /// s = d - R_safe.
    pub s: Real,
    /// ds/dt = n . u_i (with the pair off).
    pub sd: Real,
    /// d2s/dt2 (first order: ds/dt) with the pair off.
    pub a0: Real,
    /// What the switch adds to it when on: c_alpha n . alpha_i (> 0).
    pub b: Real,
    /// `LawNoDiffusion`: the switch acts on ds/dt.
    pub first_order: bool,
}

impl RimTerms {
    /// Filippov's equivalent control: lambda_eq = -a0 / b, the weight that holds d2s/dt2 = 0
    /// (first order: ds/dt = 0); the motion slides while it lies in [0, 1].
    pub fn lambda_eq(&self) -> Real {
        -self.a0 / self.b
    }
    /// The weight that holds d2s/dt2 = -2 w ds/dt - w^2 s (first order: ds/dt = -w s; w =
    /// [`SLIDING_RATE`]): a drift off the sliding set decays.
    pub fn lambda(&self) -> Real {
        let w = SLIDING_RATE;
        if self.first_order {
            (-self.a0 - w * self.s) / self.b
        } else {
            (-self.a0 - 2.0 * w * self.sd - w * w * self.s) / self.b
        }
    }
}

/// Eqs. (1)-(11) on a rim: the equivalent control (Filippov) of the switch of `pair` = i m + k,
/// as (lambda, lambda_eq) of [`RimTerms`], unclamped. `dy` is the right-hand side with the pair
/// off. None if agent i's mode does not slide through zeta.
pub fn sliding_lambda(
    sc: &Scenario,
    y: &[Real],
    inputs: &[AgentInput],
    pair: usize,
    dy: &[Real],
) -> Option<(Real, Real)> {
    rim_terms(sc, y, inputs, pair, dy).map(|t| (t.lambda(), t.lambda_eq()))
}

/// Eqs. (1)-(11) on one rim or a corner: the weights (lambda_1, lambda_2) of the annulus terms
/// of `rims` (agent i's) given `dy`, the field with them off; lambda_2 = 0 on one rim.
/// `eq`: Filippov's equivalent controls (d2s_j/dt2 = 0, first order ds_j/dt = 0) instead of the
/// weights with the drift correction. On a corner both surfaces s_1 = s_2 = 0 are held, their
/// second (first) derivatives a0_j + sum_k lambda_k c_alpha n_j . alpha_k, a 2 x 2 system. None if
/// the mode does not slide, or the corner's normals are (nearly) parallel. Unclamped; also
/// whether the switch is of first order.
pub fn rim_lambdas(
    sc: &Scenario,
    y: &[Real],
    inputs: &[AgentInput],
    rims: Rims,
    dy: &[Real],
    eq: bool,
) -> Option<(Real, Real, bool)> {
    let r1 = rim_terms(sc, y, inputs, rims[0]?, dy)?;
    let target = |r: &RimTerms| if eq { r.lambda_eq() } else { r.lambda() } * r.b;
    let Some(p2) = rims[1] else { return Some((target(&r1) / r1.b, 0.0, r1.first_order)) };
    let r2 = rim_terms(sc, y, inputs, p2, dy)?;
    let m = sc.num_obstacles();
    let p = Layout { n: sc.num_agents() }.p(y)[p2 / m];
    let (o1, o2) = (&sc.obstacles[rims[0]? % m], &sc.obstacles[p2 % m]);
    let (n1, n2) = ((p - o1.center).normalize(), (p - o2.center).normalize());
    let ca = sc.gains.c_alpha;
    let (b12, b21) = (ca * n1.dot(&alpha_active(p, o2)), ca * n2.dot(&alpha_active(p, o1)));
    let det = r1.b * r2.b - b12 * b21;
    if det.is_nan() || det <= 1e-6 * r1.b * r2.b {
        return None;
    }
    let (t1, t2) = (target(&r1), target(&r2));
    Some(((t1 * r2.b - b12 * t2) / det, (r1.b * t2 - b21 * t1) / det, r1.first_order))
}

/// Eqs. (1), (2), (6), (10) with the Filippov motion on the rims: [`rhs`] where `sliding[i]`
/// names the rims robot i slides on: their annulus terms enter agent i's eq. (10) (under
/// `LawNoDiffusion`: its u_i) weighted by their equivalent controls (clamped to [0, 1],
/// [`rim_lambdas`]) instead of the held switch. The other pairs as `active` says. Several robots
/// may slide at once: the switch of robot i enters only dzeta_i/dt (its u_i), and d2s_i/dt2
/// (ds_i/dt) depends on no other robot's switch (the u_j of the law do not depend on switches),
/// so each robot's weights are taken from the one field with every sliding pair off. `sliding`
/// is empty (none) or has one entry per agent.
pub fn rhs_sliding(
    sc: &Scenario,
    y: &[Real],
    active: &[bool],
    inputs: &[AgentInput],
    sliding: &[Rims],
    dy: &mut [Real],
) {
    rhs_sliding_off(sc, y, active, inputs, sliding, dy);
    let (n, m) = (sc.num_agents(), sc.num_obstacles());
    let l = Layout { n };
    // First-order robots first: their weights change u_i, which a second-order neighbour's
    // d2s_j/dt2 reads (eq. (3) differentiated).
    for pass_first in [true, false] {
        for (i, rims) in sliding.iter().enumerate() {
            let Some(p1) = rims[0] else { continue };
            // The order a robot's weights are taken in is its mode's (`RimTerms::first_order`):
            // decided before they are computed, so each robot's are computed once.
            let first = inputs.get(i).copied().unwrap_or_default() == AgentInput::LawNoDiffusion;
            if first != pass_first {
                continue;
            }
            let Some((l1, l2, _)) = rim_lambdas(sc, y, inputs, *rims, dy, false) else { continue };
            let p = l.p(y)[i];
            let mut a = l1.clamp(0.0, 1.0) * alpha_active(p, &sc.obstacles[p1 % m]);
            if let Some(p2) = rims[1] {
                a += l2.clamp(0.0, 1.0) * alpha_active(p, &sc.obstacles[p2 % m]);
            }
            let a = sc.gains.c_alpha * a;
            if first {
                let u = Vec2::new(dy[2 * i], dy[2 * i + 1]);
                dy[l.effort()] += (u + a).norm_squared() - u.norm_squared();
                dy[2 * i] += a.x;
                dy[2 * i + 1] += a.y;
            } else {
                dy[l.zeta() + 2 * i] += a.x;
                dy[l.zeta() + 2 * i + 1] += a.y;
            }
        }
    }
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
    let m = sc.num_obstacles().max(1);
    rhs_held(sc, y, active, inputs, |i| [off.filter(|&p| p / m == i), None], dy)
}

/// Eqs. (1), (2), (6), (10): [`rhs`] with every sliding pair (`sliding[i]`, one entry per agent
/// or none) treated as inactive: the field the equivalent controls are taken from.
pub fn rhs_sliding_off(
    sc: &Scenario,
    y: &[Real],
    active: &[bool],
    inputs: &[AgentInput],
    sliding: &[Rims],
    dy: &mut [Real],
) {
    rhs_held(sc, y, active, inputs, |i| sliding.get(i).copied().unwrap_or(NO_RIMS), dy)
}

/// Eqs. (1), (2), (6), (10) with the switch held at `active`, except agent i's pairs `off(i)`,
/// treated as inactive.
#[inline]
fn rhs_held<F: Fn(usize) -> Rims>(
    sc: &Scenario,
    y: &[Real],
    active: &[bool],
    inputs: &[AgentInput],
    off: F,
    dy: &mut [Real],
) {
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
        // Robot i's switches as one slice (one index check); most robots have none on.
        let on_i = &active[i * m..(i + 1) * m];
        if on_i.contains(&true) {
            let off_i = off(i);
            for (k, (o, &on)) in sc.obstacles.iter().zip(on_i).enumerate() {
                if on && off_i[0] != Some(i * m + k) && off_i[1] != Some(i * m + k) {
                    a += alpha_active(p[i], o);
                }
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
            rhs_sliding(&sc, &y, &active, &[], &[[Some(0), None], NO_RIMS, NO_RIMS], &mut f);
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
    fn on_a_corner_the_two_equivalent_controls_hold_both_surfaces() {
        // Two obstacles whose annuli overlap (rims of radius 1 with centres 1.8 apart); agent 0
        // on a point where both rims meet, in several states. Along the sliding field both
        // d2s_j/dt2 equal their targets -2 w ds_j/dt - w^2 s_j wherever the 2 x 2 weights need no
        // clamp; and under `LawNoDiffusion` both ds_j/dt equal -w s_j.
        let mut spec = builtin::load("paper_fig1_v0").unwrap().spec().clone();
        spec.obstacles = vec![
            crate::scenario::ObstacleSpec { center: [0.0, 0.0], radius: 0.5 },
            crate::scenario::ObstacleSpec { center: [1.8, 0.0], radius: 0.5 },
        ];
        // In formation (p*_21 = (0, 3), p*_31 = (-2, 0)), so that u_1, u_2 stay small.
        let c = 0.19f64.sqrt() + 1e-5;
        spec.agents[0].position = [0.9, c];
        spec.agents[1].position = [0.9, c + 3.0];
        spec.agents[2].position = [-1.1, c];
        let sc = Scenario::new(spec).unwrap();
        let l = Layout { n: 3 };
        let rims = [Some(0), Some(1)];
        let sliding = [rims, NO_RIMS, NO_RIMS];
        let active = vec![true, true, false, false, false, false];
        let s_of = |y: &[Real], k: usize| {
            let o = sc.obstacles[k];
            (Vec2::new(y[0], y[1]) - o.center).norm() - o.radius - sc.r_safe
        };
        let rate = |y: &[Real], f: &[Real], k: usize| {
            let n = (Vec2::new(y[0], y[1]) - sc.obstacles[k].center).normalize();
            n.dot(&Vec2::new(f[0], f[1]))
        };
        let mut unclamped = 0;
        for case in 0..24 {
            let mut y = initial_state(&sc);
            y[0] = 0.9;
            y[1] = 0.19f64.sqrt() + 1e-5;
            // zeta_0 cancels the rest of u_0 but for a small drift, so that the robot stays near
            // the corner; the neighbours' zeta set the diffusion into zeta_0 (eq. (10)), so that
            // the weights span [0, 1] and beyond.
            let mut d0 = vec![0.0; l.len()];
            rhs(&sc, &y, &[false; 6], &[], &mut d0);
            let th = 0.4 * case as Real;
            let z = Vec2::new(-d0[0], -d0[1]) + 0.05 * Vec2::new(th.cos(), th.sin());
            let q = z + (0.5 + (case % 3) as Real) * Vec2::new((3.0 * th).cos(), (3.0 * th).sin());
            for (j, zj) in [(0, z), (1, q), (2, q)] {
                y[l.zeta() + 2 * j] = zj.x;
                y[l.zeta() + 2 * j + 1] = zj.y;
            }
            // Second order: d2s_j/dt2 along the field, by central differences of ds_j/dt.
            let mut f = vec![0.0; l.len()];
            rhs_sliding(&sc, &y, &active, &[], &sliding, &mut f);
            let mut off = vec![0.0; l.len()];
            rhs_sliding_off(&sc, &y, &active, &[], &sliding, &mut off);
            let (l1, l2, first) = rim_lambdas(&sc, &y, &[], rims, &off, false).unwrap();
            assert!(!first);
            let eps = 1e-7;
            let yp: Vec<Real> = y.iter().zip(&f).map(|(a, b)| a + eps * b).collect();
            let ym: Vec<Real> = y.iter().zip(&f).map(|(a, b)| a - eps * b).collect();
            let (mut fp, mut fm) = (vec![0.0; l.len()], vec![0.0; l.len()]);
            rhs_sliding(&sc, &yp, &active, &[], &sliding, &mut fp);
            rhs_sliding(&sc, &ym, &active, &[], &sliding, &mut fm);
            if (0.0..=1.0).contains(&l1) && (0.0..=1.0).contains(&l2) {
                unclamped += 1;
                for k in 0..2 {
                    // ds/dt = n . u_0 does not depend on the switches under the law.
                    let sdd = (rate(&yp, &fp, k) - rate(&ym, &fm, k)) / (2.0 * eps);
                    let w = SLIDING_RATE;
                    let want = -2.0 * w * rate(&y, &f, k) - w * w * s_of(&y, k);
                    assert!((sdd - want).abs() < 1e-3 * (1.0 + want.abs()), "case {case} rim {k}: {sdd} vs {want}");
                }
            }
            // First order: the weights act on u_0 itself.
            let inputs = [AgentInput::LawNoDiffusion; 3];
            rhs_sliding(&sc, &y, &active, &inputs, &sliding, &mut f);
            rhs_sliding_off(&sc, &y, &active, &inputs, &sliding, &mut off);
            let (m1, m2, first) = rim_lambdas(&sc, &y, &inputs, rims, &off, false).unwrap();
            assert!(first);
            if (0.0..=1.0).contains(&m1) && (0.0..=1.0).contains(&m2) {
                for k in 0..2 {
                    let want = -SLIDING_RATE * s_of(&y, k);
                    assert!((rate(&y, &f, k) - want).abs() < 1e-9, "case {case} rim {k} (first order)");
                }
            }
        }
        assert!(unclamped >= 2, "{unclamped} states with both weights in [0, 1]");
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
