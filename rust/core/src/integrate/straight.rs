//! The env step when every robot's velocity is held (mode `replace`: eq. (1) with u_i = v_i).
//! The robots move on straight segments, so each safe-annulus crossing (the switch of eq. (8))
//! is a root of a quadratic in t, known before anything is integrated; gamma (eq. (6)) and the
//! control effort are polynomials in t. A step that meets no annulus with every switch off is
//! exact (zeta from e^{Ah}). Otherwise only zeta (eq. (10), forced by eq. (8) along the known
//! path) needs a quadrature between the crossings: under RK4, zeta's own equation in the modes
//! of the graph's diffusion, each piece between crossings whole (each mode's decay exact, the
//! forcing by three-point Gauss-Legendre, refined near the boundaries: [`modal_zeta`]; the
//! substep grid only where points are reported), or error-controlled dopri5 on the state. No
//! crossing is searched for, none can be missed (a segment meets a circle at most twice), and
//! there is no event budget or fallback.

use super::exact::{ExactStep, Modes};
use super::{Observer, Stepper, WorldState};
use crate::error::Result;
use crate::model::avoidance::alpha_active;
use crate::model::dynamics::{AgentInput, Layout};
use crate::model::group::centroid;
use crate::scenario::{Method, Obstacle, Scenario};
use crate::{Real, Vec2};

#[cfg(test)]
thread_local! {
    /// Tests only: the straight step takes RK4 on zeta, as for a system without modes (the
    /// eigensolver failed), so that the fallback is checked on scenarios that do have them.
    pub(crate) static RK4_ON_ZETA: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

fn rk4_on_zeta() -> bool {
    #[cfg(test)]
    return RK4_ON_ZETA.with(|c| c.get());
    #[cfg(not(test))]
    false
}

/// Rounding band of s = ||p - c|| - R - R_safe, relative to the coordinates' size: within it the
/// side of a rim is read from the direction of motion, so that a crossing located at a step's
/// end is not logged again, as a zero-length exit and re-entry, at the next step's start.
const SIDE_BAND: Real = 1e-14;

/// Eq. (8)'s switch along the segment p0 + t v, t in [0, h], of a robot whose switch for
/// obstacle `o` is `on` at t = 0: the times at which it toggles, in order (at most 3: at once,
/// where `on` disagrees with the position, then an entry and an exit). The annulus is the disc
/// ||p - c|| <= R + R_safe, so the robot is inside between the roots of
/// |p0 - c + t v|^2 = (R + R_safe)^2.
pub(crate) fn toggles(p0: Vec2, v: Vec2, o: &Obstacle, r_safe: Real, on: bool, h: Real) -> ([Real; 3], usize) {
    let mut out = ([0.0; 3], 0);
    let mut push = |t: Real| {
        out.0[out.1] = t;
        out.1 += 1;
    };
    let d = p0 - o.center;
    let rho = o.radius + r_safe;
    let dist = d.norm();
    let s0 = dist - rho;
    let band = SIDE_BAND * (1.0 + dist + rho + o.center.norm());
    let (a, b) = (v.norm_squared(), d.dot(&v));
    // The roots (entry, exit), if the line meets the circle: the product c / a from s0 without
    // cancellation, the larger-magnitude root first (no subtraction of near-equal terms).
    let c = s0 * (dist + rho);
    let disc = b * b - a * c;
    let roots = if a > 0.0 && disc > 0.0 {
        let q = -(b + b.signum() * disc.sqrt());
        let (r1, r2) = (q / a, c / q);
        Some((r1.min(r2), r1.max(r2)))
    } else {
        None
    };
    let mut inside = if s0 < -band {
        true
    } else if s0 > band {
        false
    } else if b != 0.0 {
        b < 0.0
    } else {
        on
    };
    // In the band with no exit ahead (a tangent, or at rest on the rim moving out): outside.
    if inside && s0 >= -band && !roots.is_some_and(|(_, hi)| hi > 0.0) {
        inside = false;
    }
    if inside != on {
        push(0.0);
    }
    if let Some((lo, hi)) = roots {
        if inside {
            if hi > 0.0 && hi <= h {
                push(hi);
            }
        } else if lo > 0.0 && lo <= h {
            push(lo);
            if hi <= h {
                push(hi);
            }
        }
    }
    out
}

/// What a straight step's pieces share: eq. (6)'s rate at the start, goal - centroid, the
/// mean velocity (the centroid's), and the effort's constant rate sum |v_i|^2.
#[derive(Clone, Copy)]
struct Segments {
    rate0: Vec2,
    vbar: Vec2,
    effort_rate: Real,
}

/// Eq. (8) along the segments at K times `ts`: c_alpha times the sum of the active annuli's alpha
/// at each robot's position p0_i + t v_i, into `f[j]` for `ts[j]` (zero for a robot with none
/// on). One pass over the robots and their switches serves all K (a step's midpoint and end);
/// each time gets the same operations as alone, so the same bits.
fn forcing<const K: usize>(
    sc: &Scenario,
    p0: &[Vec2],
    vs: &[Vec2],
    active: &[bool],
    ts: [Real; K],
    mut f: [&mut [Vec2]; K],
) {
    let m = sc.num_obstacles();
    for (i, (&p0, &v)) in p0.iter().zip(vs).enumerate() {
        let on_i = &active[i * m..(i + 1) * m];
        for fj in f.iter_mut() {
            fj[i] = Vec2::zeros();
        }
        if !on_i.contains(&true) {
            continue;
        }
        let p = ts.map(|t| p0 + t * v);
        for (o, _) in sc.obstacles.iter().zip(on_i).filter(|(_, &on)| on) {
            for (fj, &pj) in f.iter_mut().zip(&p) {
                fj[i] += alpha_active(pj, o);
            }
        }
        for fj in f.iter_mut() {
            fj[i] *= sc.gains.c_alpha;
        }
    }
}

/// Eq. (10): dzeta_i/dt = c_zeta sum_j w_ij (zeta_j - zeta_i) + f_i, into `k`.
fn zeta_rates(sc: &Scenario, z: &[Vec2], f: Option<&[Vec2]>, k: &mut [Vec2]) {
    let c = sc.gains.c_zeta;
    let n = z.len();
    for (i, (ki, &zi)) in k[..n].iter_mut().zip(z).enumerate() {
        let mut acc = Vec2::zeros();
        for (j, w) in sc.graph.neighbours(i) {
            acc += w * (z[j] - zi);
        }
        *ki = c * acc;
        if let Some(f) = f {
            *ki += f[i];
        }
    }
}

/// Gauss-Legendre's three nodes on [0, 1] are 1/2 - C, 1/2 and 1/2 + C, with C = sqrt(15) / 10,
/// and its weights 5/18, 4/9, 5/18: exact for polynomials up to degree 5.
const GL3_C: Real = 0.387_298_334_620_741_7;
const GL3_W: [Real; 3] = [5.0 / 18.0, 4.0 / 9.0, 5.0 / 18.0];

/// The times of [`GL3_C`]'s nodes in [a, b].
fn gl3_nodes(a: Real, b: Real) -> [Real; 3] {
    let tau = b - a;
    [a + (0.5 - GL3_C) * tau, a + 0.5 * tau, a + (0.5 + GL3_C) * tau]
}

/// A mode's decays over a step of length tau: e^{-rate tau}, then e^{-rate (tau - s_j)} from
/// each Gauss-Legendre node s_j to the end (weights folded in), with `last` the last
/// (rate, decays) computed: a repeated rate (a symmetric graph's modes pair up: paper_fig1_v0's
/// are 30, 0, 30) reuses them, and the graph's zero mode (its rate clamped to exactly 0) decays
/// by exactly 1 = e^{-0}, without the calls.
#[inline]
fn decays(r: Real, tau: Real, last: &mut (Real, [Real; 4])) -> [Real; 4] {
    if r == 0.0 {
        [1.0, GL3_W[0], GL3_W[1], GL3_W[2]]
    } else if r == last.0 {
        last.1
    } else {
        let half = (-r * (0.5 * tau)).exp();
        let off = (-r * (GL3_C * tau)).exp();
        // tau - s_j = (1/2 + C) tau, tau / 2, (1/2 - C) tau.
        let d = [half * half, GL3_W[0] * (half * off), GL3_W[1] * half, GL3_W[2] * (half / off)];
        *last = (r, d);
        d
    }
}

/// Eq. (10) over a step of length tau in the diffusion's modes (`exact::Modes`): with q = V^T
/// zeta and g = V^T f, q_k' = -rate_k q_k + g_k(t), so q_k(tau) = e^{-rate_k tau} q_k(0) +
/// int_0^tau e^{-rate_k (tau - s)} g_k(s) ds. The first term is exact; the integral is
/// three-point Gauss-Legendre on the whole integrand, the forcing of eq. (8) at the nodes
/// ([`gl3_nodes`]: `f`), sixth order, and an unforced step (`f` None) is exact. `q` is work
/// space (N points).
fn modal_zeta(modes: &Modes, z: &mut [Vec2], f: Option<[&[Vec2]; 3]>, tau: Real, q: &mut [Vec2]) {
    // The small groups (the paper's 3, the families' 4) in fixed-size arrays: unrolled, the
    // decays computed before the sums (`exp` is a call, around which they would spill), the
    // same operations in the same order, so the same bits as the loop below.
    macro_rules! fixed {
        ($($n:literal)*) => {
            match z.len() {
                $($n => {
                    if let Ok(z) = <&mut [Vec2; $n]>::try_from(&mut *z) {
                        return modal_zeta_n::<$n>(modes, z, f, tau);
                    }
                })*
                _ => {}
            }
        };
    }
    fixed!(2 3 4 5 6);
    modal_zeta_any(modes, z, f, tau, q);
}

/// [`modal_zeta`] for any N.
fn modal_zeta_any(modes: &Modes, z: &mut [Vec2], f: Option<[&[Vec2]; 3]>, tau: Real, q: &mut [Vec2]) {
    let n = z.len();
    let mut last = (Real::NAN, [0.0; 4]);
    for ((qk, &r), col) in q[..n].iter_mut().zip(&modes.rate).zip(modes.vt.chunks_exact(n)) {
        let [full, d1, d2, d3] = decays(r, tau, &mut last);
        // Mode k's parts, V^T x = sum_i v_ik x_i down mode k's column, in one pass.
        let mut qz = Vec2::zeros();
        *qk = if let Some([f1, f2, f3]) = f {
            let (mut g1, mut g2, mut g3) = (Vec2::zeros(), Vec2::zeros(), Vec2::zeros());
            for ((((&c, &zi), &a), &m), &b) in col.iter().zip(&*z).zip(f1).zip(f2).zip(f3) {
                qz += c * zi;
                g1 += c * a;
                g2 += c * m;
                g3 += c * b;
            }
            full * qz + tau * (d1 * g1 + d2 * g2 + d3 * g3)
        } else {
            for (&c, &zi) in col.iter().zip(&*z) {
                qz += c * zi;
            }
            full * qz
        };
    }
    for (zi, row) in z.iter_mut().zip(modes.v.chunks_exact(n)) {
        *zi = row.iter().zip(&q[..n]).fold(Vec2::zeros(), |acc, (&c, &qk)| acc + c * qk);
    }
}

/// [`modal_zeta`] for N robots known at compile time.
fn modal_zeta_n<const N: usize>(modes: &Modes, z: &mut [Vec2; N], f: Option<[&[Vec2]; 3]>, tau: Real) {
    let (rate, vt, v) = (&modes.rate[..N], &modes.vt[..N * N], &modes.v[..N * N]);
    let mut dec = [[0.0; 4]; N];
    let mut last = (Real::NAN, [0.0; 4]);
    for (d, &r) in dec.iter_mut().zip(rate) {
        *d = decays(r, tau, &mut last);
    }
    let mut q = [Vec2::zeros(); N];
    for (k, (qk, &[full, d1, d2, d3])) in q.iter_mut().zip(&dec).enumerate() {
        let col = &vt[k * N..(k + 1) * N];
        let mut qz = Vec2::zeros();
        *qk = if let Some([f1, f2, f3]) = f {
            let (f1, f2, f3) = (&f1[..N], &f2[..N], &f3[..N]);
            let (mut g1, mut g2, mut g3) = (Vec2::zeros(), Vec2::zeros(), Vec2::zeros());
            for i in 0..N {
                let c = col[i];
                qz += c * z[i];
                g1 += c * f1[i];
                g2 += c * f2[i];
                g3 += c * f3[i];
            }
            full * qz + tau * (d1 * g1 + d2 * g2 + d3 * g3)
        } else {
            for i in 0..N {
                qz += col[i] * z[i];
            }
            full * qz
        };
    }
    for (i, zi) in z.iter_mut().enumerate() {
        let row = &v[i * N..(i + 1) * N];
        *zi = row.iter().zip(&q).fold(Vec2::zeros(), |acc, (&c, &qk)| acc + c * qk);
    }
}

/// Eq. (1): p_i(b) = p_i(0) + b v_i; eq. (6): dgamma/dt = goal - centroid(t), the centroid
/// moving at the mean velocity; the effort at its constant rate: into `out` (y's layout; zeta
/// left as it is), b from the step's start y0.
fn closed_form(l: Layout, y0: &[Real], vs: &[Vec2], seg: Segments, b: Real, out: &mut [Real]) {
    positions_at(l, y0, vs, b, v2(out, l.n));
    let gamma = l.gamma_of(y0) + b * seg.rate0 - (0.5 * b * b) * seg.vbar;
    out[l.gamma()] = gamma.x;
    out[l.gamma() + 1] = gamma.y;
    out[l.effort()] = y0[l.effort()] + b * seg.effort_rate;
}

/// The robots' positions at b on their segments, p_i(b) = p_i(0) + b v_i, into `p`.
fn positions_at(l: Layout, y0: &[Real], vs: &[Vec2], b: Real, p: &mut [Vec2]) {
    for ((p, &p0), &v) in p.iter_mut().zip(l.p(y0)).zip(vs) {
        *p = p0 + b * v;
    }
}

/// The forcing, if any switch is on.
fn f_of(f: &[Vec2], forced: bool) -> Option<&[Vec2]> {
    Some(f).filter(|_| forced)
}

/// The first n points of a work vector.
fn v2(x: &mut [Real], n: usize) -> &mut [Vec2] {
    bytemuck::cast_slice_mut(&mut x[..2 * n])
}

impl Stepper<'_> {
    /// Whether every robot's velocity is held over this env step (`AgentInput::Replace` for
    /// all, none sliding), so that [`Stepper::straight_step`] serves.
    pub(crate) fn moves_straight(&self) -> bool {
        self.mem.n_sliding == 0
            && self.inputs.len() == self.set.layout.n
            && self.inputs.iter().all(|u| matches!(u, AgentInput::Replace(_)))
    }

    /// The env step [t0, t1] on the robots' segments (module docs): the crossings' times from
    /// the quadratics; where there are none and no switch is on, zeta from e^{Ah} (`e`, the
    /// exact step's system) and the step is exact; otherwise the state at each substep end and
    /// crossing in closed form but for zeta, integrated piece by piece. Every point
    /// and crossing is reported as the located integrators report them. The held velocities
    /// are `Scratch::vs` (`fit_exact`).
    pub(crate) fn straight_step<O: Observer>(
        &mut self,
        e: &mut ExactStep,
        state: &mut WorldState,
        t0: Real,
        t1: Real,
        obs: &mut O,
    ) -> Result<()> {
        let (sc, set) = (self.sc, self.set);
        let (l, m, h) = (set.layout, set.m, set.dt);
        let n = l.n;
        let seg = {
            let s = &mut *self.s;
            s.y0.copy_from_slice(&state.y);
            s.toggles.clear();
            s.forcing_at = None;
            let p0s = l.p(&s.y0);
            let (mut vbar, mut effort_rate) = (Vec2::zeros(), 0.0);
            for (i, (&p0, &v)) in p0s.iter().zip(&s.vs).enumerate() {
                vbar += v;
                effort_rate += v.norm_squared();
                let reach = v.norm() * h;
                for (k, o) in sc.obstacles.iter().enumerate() {
                    let pair = i * m + k;
                    let on = state.active[pair];
                    // Out of reach on the side its switch says: nothing to do (no square root).
                    let d2 = (p0 - o.center).norm_squared();
                    let rho = o.radius + sc.r_safe;
                    let slack = 1e-9 * (1.0 + rho + o.center.norm() + p0.norm());
                    let (far, deep) = (rho + reach + slack, rho - reach - slack);
                    if (!on && d2 > far * far) || (on && deep > 0.0 && d2 < deep * deep) {
                        continue;
                    }
                    let (ts, nt) = toggles(p0, v, o, sc.r_safe, on, h);
                    s.toggles.extend(ts[..nt].iter().map(|&t| (t, pair)));
                }
            }
            // Time order, then pair: a total order in which only equal entries tie, so the
            // unstable sort (no allocation, unlike the stable one beyond 20 entries) is
            // deterministic; a pair's own toggles stay in time order.
            s.toggles.sort_unstable_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
            Segments { rate0: sc.goal - centroid(p0s), vbar: vbar / n as Real, effort_rate }
        };
        // No crossing and every switch off: the step is linear, exact in closed form. An
        // observer that wants the inner points gets them from e^{A j h / k}; the end point is
        // the same either way, so the trajectory's bits do not depend on the observer.
        if self.s.toggles.is_empty() && !state.active.contains(&true) {
            let s = &mut *self.s;
            // zeta(h) straight into the state (free_zeta writes all of it or nothing), unless
            // the inner points come first: one of them may fail the finiteness check, which
            // must leave the state as it was.
            let inner = obs.wants_substep_points() && set.substeps > 1;
            let zeta: &mut [Vec2] =
                if inner { v2(&mut s.ytmp, n) } else { bytemuck::cast_slice_mut(&mut state.y[l.zeta()..l.gamma()]) };
            if e.free_zeta(sc, &s.y0, zeta) {
                if inner {
                    let k = set.substeps;
                    let powers = e.powers(sc, k);
                    for j in 1..k as usize {
                        let b = j as Real * (h / k as Real);
                        let s = &mut *self.s;
                        if !powers.zeta_at(j, n, &s.y0, v2(&mut s.yp, n)) {
                            break;
                        }
                        s.yp.copy_within(..2 * n, l.zeta());
                        closed_form(l, &s.y0, &s.vs, seg, b, &mut s.yp);
                        Self::check_finite(&s.yp, t0 + b)?;
                        obs.point(t0 + b, &s.yp, &state.active);
                    }
                    state.y[l.zeta()..l.gamma()].copy_from_slice(&self.s.ytmp[..2 * n]);
                }
                let s = &mut *self.s;
                closed_form(l, &s.y0, &s.vs, seg, h, &mut state.y);
                self.stats.exact_steps += 1;
                self.mem.f0_valid = false;
                self.mem.just_toggled = None;
                Self::check_finite(&state.y, t1)?;
                obs.point(t1, &state.y, &state.active);
                return Ok(());
            }
        }
        // RK4 (on zeta: its modes) on the substep grid; dopri5 over the whole step, its own
        // steps in each piece.
        let modes = e.modes().filter(|_| !rk4_on_zeta());
        let grid = if set.method == Method::Rk4 { set.substeps } else { 1 };
        let hs = h / grid as Real;
        // In the modes, zeta's quadrature is sixth order over a whole piece between crossings
        // (`modal_zeta`), so under RK4 the substep grid is only where points are reported.
        let whole = set.method == Method::Rk4 && modes.is_some();
        // Where the reported inner points' zeta (in `Scratch::yp`) is, if ahead of the path's.
        let mut shadow = None;
        let (mut a, mut next) = (0.0, 0);
        for j in 1..=grid {
            let bj = if j == grid { h } else { j as Real * hs };
            loop {
                let Some(&(te, _)) = self.s.toggles.get(next).filter(|e| e.0 <= bj) else {
                    let t = if j == grid { t1 } else { t0 + bj };
                    match modes.filter(|_| whole && j < grid) {
                        Some(modes) => shadow = Some(self.inner_point(state, seg, modes, a, shadow, bj, t, obs)?),
                        None => {
                            self.piece(state, seg, modes, a, bj, t0, obs)?;
                            a = bj;
                            Self::check_finite(&state.y, t)?;
                            obs.point(t, &state.y, &state.active);
                        }
                    }
                    break;
                };
                if te > a {
                    self.piece(state, seg, modes, a, te, t0, obs)?;
                    a = te;
                    shadow = None;
                }
                let t = if te >= h { t1 } else { t0 + te };
                Self::check_finite(&state.y, t)?;
                while let Some(&(_, pair)) = self.s.toggles.get(next).filter(|e| e.0 == te) {
                    self.toggle(state, pair, t, obs);
                    let i = pair / m;
                    if !self.mem.crossed_in_step[i] {
                        self.mem.crossed_in_step[i] = true;
                        self.crossing_robots += 1;
                    }
                    next += 1;
                }
                // The field changed.
                self.mem.f0_valid = false;
                self.s.forcing_at = None;
                obs.point(t, &state.y, &state.active);
                if te >= bj {
                    break;
                }
            }
        }
        self.stats.straight_steps += 1;
        self.mem.f0_valid = false;
        Ok(())
    }

    /// A point of the substep grid at b inside a piece integrated whole from a (`whole` in
    /// [`Stepper::straight_step`]): the robots' positions, all that an observer that does not
    /// want the substep points reads ([`Observer::positions`]), or the whole state for one
    /// that does, zeta carried in `Scratch::yp` from `shadow` (the last such point in the
    /// piece; None: from a), off the path, which does not depend on it. Returns b.
    #[allow(clippy::too_many_arguments)]
    fn inner_point<O: Observer>(
        &mut self,
        state: &WorldState,
        seg: Segments,
        modes: &Modes,
        a: Real,
        shadow: Option<Real>,
        b: Real,
        t: Real,
        obs: &mut O,
    ) -> Result<Real> {
        let l = self.set.layout;
        let mut yp = std::mem::take(&mut self.s.yp);
        if obs.wants_substep_points() {
            if shadow.is_none() {
                yp[l.zeta()..l.gamma()].copy_from_slice(&state.y[l.zeta()..l.gamma()]);
            }
            let from = shadow.unwrap_or(a);
            self.modal_piece(modes, &state.active, bytemuck::cast_slice_mut(&mut yp[l.zeta()..l.gamma()]), from, b);
            closed_form(l, &self.s.y0, &self.s.vs, seg, b, &mut yp);
            let finite = Self::check_finite(&yp, t);
            if finite.is_ok() {
                obs.point(t, &yp, &state.active);
            }
            self.s.yp = yp;
            finite?;
        } else {
            let p = v2(&mut yp, l.n);
            positions_at(l, &self.s.y0, &self.s.vs, b, p);
            obs.positions(t, p);
            self.s.yp = yp;
        }
        Ok(b)
    }

    /// [a, b] (times from the env step's start t0) with the switches held, by the scenario's
    /// method (RK4: zeta in the diffusion's `modes` if given); the points inside it reported
    /// (dopri5's accepted steps), the one at b left to the caller.
    #[allow(clippy::too_many_arguments)]
    fn piece<O: Observer>(
        &mut self,
        state: &mut WorldState,
        seg: Segments,
        modes: Option<&Modes>,
        a: Real,
        b: Real,
        t0: Real,
        obs: &mut O,
    ) -> Result<()> {
        match self.set.method {
            Method::Rk4 => {
                self.straight_piece(state, seg, a, b, modes);
                Ok(())
            }
            Method::Dopri5 => self.dopri_piece(state, a, b, t0, obs),
        }
    }

    /// [a, b] by error-controlled Dormand-Prince on the whole state with the switches held
    /// (reference quality for zeta; p, gamma and the effort it integrates exactly, their
    /// derivatives being polynomials of degree <= 1).
    fn dopri_piece<O: Observer>(
        &mut self,
        state: &mut WorldState,
        a: Real,
        b: Real,
        t0: Real,
        obs: &mut O,
    ) -> Result<()> {
        let mut t = a;
        while t < b {
            self.check_budget(t0 + t)?;
            if !self.mem.f0_valid {
                self.eval_f0(state);
            }
            let rest = b - t;
            let h = self.trial_size(t0 + t, rest)?;
            let err = self.dopri_trial(state, h);
            let Some(grow) = self.judge(h, err) else { continue };
            std::mem::swap(&mut state.y, &mut self.s.y1);
            std::mem::swap(&mut self.s.f0, &mut self.s.f1);
            if h < rest || grow < 1.0 {
                self.mem.h_adapt = h * grow;
            }
            if h == rest {
                break;
            }
            t += h;
            Self::check_finite(&state.y, t0 + t)?;
            obs.point(t0 + t, &state.y, &state.active);
        }
        self.mem.just_toggled = None;
        Ok(())
    }

    /// [a, b] (times from the env step's start) with the switches held: p, gamma and the
    /// effort at b in closed form, zeta by eq. (10) forced by eq. (8) at the positions on the
    /// segments (unforced while no switch is on), in the diffusion's modes ([`modal_zeta`]; RK4
    /// if the system has none): one step, or [`refinement`]'s where a segment nears an
    /// obstacle's boundary.
    fn straight_piece(&mut self, state: &mut WorldState, seg: Segments, a: Real, b: Real, modes: Option<&Modes>) {
        {
            let s = &*self.s;
            closed_form(self.set.layout, &s.y0, &s.vs, seg, b, &mut state.y);
        }
        let zeta = self.set.layout.zeta()..self.set.layout.gamma();
        match modes {
            Some(modes) => self.modal_piece(modes, &state.active, bytemuck::cast_slice_mut(&mut state.y[zeta]), a, b),
            None => {
                let forced = state.active.contains(&true);
                let k = if forced {
                    refinement(self.sc, self.set.layout.p(&self.s.y0), &self.s.vs, &state.active, a, b)
                } else {
                    1
                };
                // The previous piece ended at a with these switches: its end's forcing is this
                // start's (RK4's nodes include the ends).
                let carried = forced && self.s.forcing_at == Some(a);
                for j in 0..k {
                    let ta = if j == 0 { a } else { a + (b - a) * (j as Real / k as Real) };
                    let tb = if j + 1 == k { b } else { a + (b - a) * ((j + 1) as Real / k as Real) };
                    // A refined piece's steps meet: the forcing at a step's end is the next one's.
                    self.rk4_zeta(state, ta, tb, forced, j > 0 || carried);
                }
                self.s.forcing_at = Some(b).filter(|_| forced);
            }
        }
        self.mem.just_toggled = None;
    }

    /// Eq. (10) over [a, b] on the segments in the diffusion's modes, the switches `active`
    /// throughout: zeta `z` at a into zeta at b. Unforced, one exact step. Forced, the
    /// [`refinement`] of the whole piece if it asks for no more steps than the substeps the
    /// piece spans (away from the boundaries: one), else each stretch of the substep grid with
    /// its own, so that the steps are short only where a robot nears a boundary.
    fn modal_piece(&mut self, modes: &Modes, active: &[bool], z: &mut [Vec2], a: Real, b: Real) {
        if !active.contains(&true) {
            return self.modal_steps(modes, active, z, a, b, 1, false);
        }
        let (sc, l) = (self.sc, self.set.layout);
        let k = refinement(sc, l.p(&self.s.y0), &self.s.vs, active, a, b);
        // The grid's points strictly inside (a, b), as `straight_step` computes them (a / hs
        // may round below an a on the grid: the filter drops that point).
        let hs = self.set.dt / self.set.substeps as Real;
        let first = (a / hs) as usize + 1;
        let inner =
            (first..self.set.substeps as usize).map(|j| j as Real * hs).filter(|&t| t > a).take_while(|&t| t < b);
        if k <= inner.clone().count() + 1 {
            return self.modal_steps(modes, active, z, a, b, k, true);
        }
        let mut from = a;
        for t in inner.chain([b]) {
            let k = refinement(sc, l.p(&self.s.y0), &self.s.vs, active, from, t);
            self.modal_steps(modes, active, z, from, t, k, true);
            from = t;
        }
    }

    /// Eq. (10) over [a, b] on the segments in k equal steps in the diffusion's modes
    /// ([`modal_zeta`]), forced (eq. (8) at each step's nodes) if `forced`: zeta `z` at a into
    /// zeta at b. The switches are `active` throughout.
    #[allow(clippy::too_many_arguments)]
    fn modal_steps(
        &mut self,
        modes: &Modes,
        active: &[bool],
        z: &mut [Vec2],
        a: Real,
        b: Real,
        k: usize,
        forced: bool,
    ) {
        let sc = self.sc;
        let n = self.set.layout.n;
        let s = &mut *self.s;
        let p0 = self.set.layout.p(&s.y0);
        let [q, _, _, _, f1, f2, f3] = &mut s.k;
        let (q, f1, f2, f3) = (v2(q, n), v2(f1, n), v2(f2, n), v2(f3, n));
        for j in 0..k {
            let ta = if j == 0 { a } else { a + (b - a) * (j as Real / k as Real) };
            let tb = if j + 1 == k { b } else { a + (b - a) * ((j + 1) as Real / k as Real) };
            if forced {
                forcing(sc, p0, &s.vs, active, gl3_nodes(ta, tb), [&mut *f1, &mut *f2, &mut *f3]);
            }
            let f = if forced { Some([&f1[..], &f2[..], &f3[..]]) } else { None };
            modal_zeta(modes, z, f, tb - ta, q);
        }
    }

    /// One RK4 step of eq. (10) over [a, b] on the segments, forced (eq. (8)) if `forced`;
    /// `fa_known`: the forcing at a is in `Scratch::k[4]` already (the previous step's end,
    /// which this step leaves there in turn).
    fn rk4_zeta(&mut self, state: &mut WorldState, a: Real, b: Real, forced: bool, fa_known: bool) {
        let sc = self.sc;
        let l: Layout = self.set.layout;
        let n = l.n;
        let s = &mut *self.s;
        let p0 = l.p(&s.y0);
        let tau = b - a;
        let [k1, k2, k3, k4, fa, fm, fb] = &mut s.k;
        let (fa, fm, fb) = (v2(fa, n), v2(fm, n), v2(fb, n));
        if forced {
            if !fa_known {
                forcing(sc, p0, &s.vs, &state.active, [a], [fa]);
            }
            forcing(sc, p0, &s.vs, &state.active, [0.5 * (a + b), b], [fm, fb]);
        }
        let (k1, k2, k3, k4) = (v2(k1, n), v2(k2, n), v2(k3, n), v2(k4, n));
        let zt = v2(&mut s.ytmp, n);
        let z: &mut [Vec2] = bytemuck::cast_slice_mut(&mut state.y[l.zeta()..l.gamma()]);
        zeta_rates(sc, z, f_of(fa, forced), k1);
        for i in 0..n {
            zt[i] = z[i] + (0.5 * tau) * k1[i];
        }
        zeta_rates(sc, zt, f_of(fm, forced), k2);
        for i in 0..n {
            zt[i] = z[i] + (0.5 * tau) * k2[i];
        }
        zeta_rates(sc, zt, f_of(fm, forced), k3);
        for i in 0..n {
            zt[i] = z[i] + tau * k3[i];
        }
        zeta_rates(sc, zt, f_of(fb, forced), k4);
        for i in 0..n {
            z[i] += (tau / 6.0) * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
        }
        if forced {
            s.k.swap(4, 6);
        }
    }
}

/// Steps per unit of (distance travelled / distance to the obstacle's boundary) in
/// [`refinement`]: eq. (8)'s alpha = n / |d| varies on the scale |d|, so RK4 resolves it once
/// a step moves the robot a small fraction of |d|.
const STEPS_PER_SCALE: Real = 8.0;

/// Most steps one piece of the substep grid is split into (bounded work: a piece of 1.25 ms at
/// 10 m/s across the boundary asks for 100).
const MAX_REFINEMENT: usize = 256;

/// Eq. (8) near an obstacle's boundary: the RK4 steps [a, b] needs so that no robot with an
/// annulus on moves more than 1 / [`STEPS_PER_SCALE`] of its distance to that obstacle's
/// boundary, or to its centre, where the normal turns (at least `MIN_DISTANCE`, where the
/// barrier saturates), in one step. 1 away from
/// the boundaries (the annulus is R_safe wide: 0.5 m in the paper), many where a robot in mode
/// `replace` drives into or through an obstacle, where alpha peaks at 1.5 / `MIN_DISTANCE`.
fn refinement(sc: &Scenario, p0: &[Vec2], vs: &[Vec2], active: &[bool], a: Real, b: Real) -> usize {
    let m = sc.num_obstacles();
    let mut k: Real = 1.0;
    for (i, (&p0, &v)) in p0.iter().zip(vs).enumerate() {
        // A robot with no switch on first: no square root for it.
        let on_i = &active[i * m..(i + 1) * m];
        if !on_i.contains(&true) {
            continue;
        }
        let travel = v.norm() * (b - a);
        if travel == 0.0 {
            continue;
        }
        for (o, _) in sc.obstacles.iter().zip(on_i).filter(|(_, &on)| on) {
            // |d| = | ||p(t) - c|| - R | over the segment: 0 if it crosses the circle, else the
            // nearer of its nearest point and its ends.
            let (pa, pb) = (p0 + a * v - o.center, p0 + b * v - o.center);
            let seg = pb - pa;
            let t = (-pa.dot(&seg) / seg.norm_squared()).clamp(0.0, 1.0);
            let near = (pa + t * seg).norm();
            let far = pa.norm().max(pb.norm());
            let d = if near <= o.radius && o.radius <= far {
                0.0
            } else {
                (near - o.radius).abs().min((far - o.radius).abs())
            };
            // Near the centre the normal n turns on the scale of the distance to it.
            let scale = d.min(near).max(crate::model::avoidance::MIN_DISTANCE);
            k = k.max(STEPS_PER_SCALE * travel / scale);
        }
    }
    // Rounded up once: ceil is monotonic, so the max of the ceilings (a libm call each, on a
    // baseline x86-64 build).
    let k = k.ceil();
    // NaN (a non-finite state) takes one step, and the state check reports it.
    if k.is_nan() {
        1
    } else {
        (k as usize).min(MAX_REFINEMENT)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn disc(cx: Real, cy: Real, r: Real) -> Obstacle {
        Obstacle { center: Vec2::new(cx, cy), radius: r }
    }

    #[test]
    fn the_forcing_at_two_nodes_in_one_pass_gives_two_calls_bits() {
        // paper_fig1_v0's obstacles and gains; robots at and around the rims, every pattern of
        // switches of the first two robots.
        let sc = crate::scenario::builtin::load("paper_fig1_v0").unwrap();
        let (n, m) = (sc.num_agents(), sc.num_obstacles());
        let p0: Vec<Vec2> = (0..n).map(|i| Vec2::new(3.2 + 0.4 * i as Real, 6.1 - 0.9 * i as Real)).collect();
        let vs: Vec<Vec2> = (0..n).map(|i| Vec2::new(-7.0 + 3.0 * i as Real, 4.5 - i as Real)).collect();
        for pattern in 0..1u32 << (2 * m) {
            let active: Vec<bool> = (0..n * m).map(|p| p < 2 * m && pattern >> p & 1 == 1).collect();
            let ts = [6.25e-4, 1.25e-3];
            let (mut fm, mut fb) = (vec![Vec2::zeros(); n], vec![Vec2::zeros(); n]);
            forcing(&sc, &p0, &vs, &active, ts, [&mut fm, &mut fb]);
            let (mut gm, mut gb) = (vec![Vec2::repeat(7.0); n], vec![Vec2::repeat(7.0); n]);
            forcing(&sc, &p0, &vs, &active, [ts[0]], [&mut gm]);
            forcing(&sc, &p0, &vs, &active, [ts[1]], [&mut gb]);
            let bits = |z: &[Vec2]| z.iter().flat_map(|p| [p.x.to_bits(), p.y.to_bits()]).collect::<Vec<_>>();
            assert_eq!((bits(&fm), bits(&fb)), (bits(&gm), bits(&gb)), "switches {pattern:b}");
            assert_eq!(pattern == 0, fm.iter().all(|f| *f == Vec2::zeros()), "switches {pattern:b}");
        }
    }

    #[test]
    fn a_reused_or_zero_mode_decay_is_the_calls_value() {
        let tau: Real = 1e-2;
        let mut last = (Real::NAN, [0.0; 4]);
        for r in [30.0, 0.0, 30.0, 7.5, 30.0, 0.0, 1e-300, 7.5_f64] {
            let mut fresh = (Real::NAN, [0.0; 4]);
            let want = decays(r, tau, &mut fresh);
            let bits = |d: [Real; 4]| d.map(Real::to_bits);
            assert_eq!(bits(decays(r, tau, &mut last)), bits(want), "rate {r}");
            // The decays to the end from the nodes, weights divided out.
            let exact = [
                (-r * tau).exp(),
                (-r * (0.5 + GL3_C) * tau).exp(),
                (-r * 0.5 * tau).exp(),
                (-r * (0.5 - GL3_C) * tau).exp(),
            ];
            for (j, (&d, &e)) in want.iter().zip(&exact).enumerate() {
                let w = if j == 0 { 1.0 } else { GL3_W[j - 1] };
                assert!((d / w - e).abs() <= 4.0 * Real::EPSILON * e, "rate {r}, node {j}: {d} vs {w} x {e}");
            }
        }
    }

    #[test]
    fn the_fixed_size_modal_step_gives_the_loops_bits() {
        // Arbitrary modes and states (the step does not need V orthogonal), signed zeros
        // among them, for every size `modal_zeta` unrolls and the first one it does not.
        let mut next = crate::tests::draws(0x2545_F491_4F6C_DD1D, 7, 2.0);
        for n in 2..=7 {
            let modes = Modes {
                rate: (0..n).map(|_| next().abs() * 30.0).collect(),
                v: (0..n * n).map(|_| next()).collect(),
                vt: (0..n * n).map(|_| next()).collect(),
            };
            let mut pts = || (0..n).map(|_| Vec2::new(next(), next())).collect::<Vec<_>>();
            let (z0, fa, fm, fb) = (pts(), pts(), pts(), pts());
            for forced in [false, true] {
                let f = Some([&fa[..], &fm[..], &fb[..]]).filter(|_| forced);
                let (mut a, mut b, mut q) = (z0.clone(), z0.clone(), vec![Vec2::zeros(); n]);
                modal_zeta(&modes, &mut a, f, 1.25e-3, &mut q);
                modal_zeta_any(&modes, &mut b, f, 1.25e-3, &mut q);
                let bits = |z: &[Vec2]| z.iter().flat_map(|p| [p.x.to_bits(), p.y.to_bits()]).collect::<Vec<_>>();
                assert_eq!(bits(&a), bits(&b), "n = {n}, forced = {forced}");
            }
        }
    }

    #[test]
    fn a_modal_step_is_the_diffusion_exactly_and_gauss_legendre_in_the_forcing() {
        // Unforced: e^{-c_zeta L tau} z by nalgebra's matrix exponential. Forced (a constant
        // forcing): RK4 on eq. (10) at 10^4 steps, within three-point Gauss-Legendre's bound on
        // the integral of e^{-rate (tau - s)}, tau (rate tau)^6 / 2016000 per unit of forcing.
        let sc = crate::scenario::builtin::load("paper_fig1_v0").unwrap();
        let n = sc.num_agents();
        let modes = Modes::of(&sc).unwrap();
        let z0: Vec<Vec2> = (0..n).map(|i| Vec2::new(0.3 * i as Real - 0.5, 1.0 / (1.0 + i as Real))).collect();
        // The longest piece: a whole env step.
        let tau = sc.sim().dt;
        let mut q = vec![Vec2::zeros(); n];
        let mut z = z0.clone();
        modal_zeta(&modes, &mut z, None, tau, &mut q);
        let l = nalgebra::DMatrix::from_row_slice(n, n, &sc.graph.laplacian());
        let e = (l * (-sc.gains.c_zeta * tau)).exp();
        for i in 0..n {
            let want = (0..n).fold(Vec2::zeros(), |acc, j| acc + e[(i, j)] * z0[j]);
            assert!((z[i] - want).norm() < 1e-14, "robot {i}: {} vs {want}", z[i]);
        }
        let f: Vec<Vec2> = (0..n).map(|i| Vec2::new(1.0, -0.5 * i as Real)).collect();
        let mut z = z0.clone();
        modal_zeta(&modes, &mut z, Some([&f, &f, &f]), tau, &mut q);
        let (steps, mut r) = (10_000, z0.clone());
        let h = tau / steps as Real;
        let (mut k, mut t) = (vec![vec![Vec2::zeros(); n]; 4], vec![Vec2::zeros(); n]);
        for _ in 0..steps {
            zeta_rates(&sc, &r, Some(&f), &mut k[0]);
            for (c, w) in [(1, 0.5), (2, 0.5), (3, 1.0)] {
                for i in 0..n {
                    t[i] = r[i] + (w * h) * k[c - 1][i];
                }
                zeta_rates(&sc, &t, Some(&f), &mut k[c]);
            }
            for i in 0..n {
                r[i] += (h / 6.0) * (k[0][i] + 2.0 * k[1][i] + 2.0 * k[2][i] + k[3][i]);
            }
        }
        let rmax = modes.rate.iter().fold(0.0, |a: Real, &b| a.max(b));
        let fsum: Real = f.iter().map(|x| x.norm()).sum();
        // |v_ik| <= 1: a mode's forcing is at most fsum, and a robot sums N modes.
        let bound = n as Real * fsum * tau * (rmax * tau).powi(6) / 2_016_000.0;
        for i in 0..n {
            assert!((z[i] - r[i]).norm() < bound, "robot {i}: {} vs {} (bound {bound:e})", z[i], r[i]);
        }
        // Sum of zeta over the robots: the diffusion keeps it, the forcing adds N f tau.
        let sum = |v: &[Vec2]| v.iter().fold(Vec2::zeros(), |a, &x| a + x);
        assert!((sum(&z) - sum(&z0) - tau * sum(&f)).norm() < 1e-14);
    }

    #[test]
    fn a_segment_through_an_annulus_toggles_at_its_entry_and_exit() {
        // The annulus of radius 1 + 0.5 around (0, 0); a robot from (-3, 0) at 10 m/s along x
        // enters at x = -1.5 (t = 0.15) and leaves at x = 1.5 (t = 0.45).
        let o = disc(0.0, 0.0, 1.0);
        let (p0, v) = (Vec2::new(-3.0, 0.0), Vec2::new(10.0, 0.0));
        let (t, n) = toggles(p0, v, &o, 0.5, false, 1.0);
        assert_eq!(n, 2);
        assert!((t[0] - 0.15).abs() < 1e-15 && (t[1] - 0.45).abs() < 1e-15, "{t:?}");
        // Only the entry within a shorter step, nothing within a step that ends before it.
        assert_eq!(toggles(p0, v, &o, 0.5, false, 0.3).1, 1);
        assert_eq!(toggles(p0, v, &o, 0.5, false, 0.1).1, 0);
        // Moving away, or passing by at 1.6 from the centre: no toggle.
        assert_eq!(toggles(p0, -v, &o, 0.5, false, 1.0).1, 0);
        assert_eq!(toggles(Vec2::new(-3.0, 1.6), v, &o, 0.5, false, 1.0).1, 0);
        // A switch that disagrees with the position toggles at once.
        let (t, n) = toggles(Vec2::new(-1.0, 0.0), v, &o, 0.5, false, 1.0);
        assert_eq!(n, 2);
        assert!(t[0] == 0.0 && (t[1] - 0.25).abs() < 1e-15, "{t:?}");
        assert_eq!(toggles(Vec2::new(-3.0, 0.0), Vec2::zeros(), &o, 0.5, true, 1.0), ([0.0; 3], 1));
    }

    #[test]
    fn a_robot_on_the_rim_keeps_its_switch_by_its_direction_of_motion() {
        // On the rim to rounding, just entered (moving in, switch on) or just left (moving out,
        // switch off): no toggle at once, and the exit across the annulus or nothing ahead.
        let o = disc(2.0, -1.0, 1.0);
        let p0 = o.center + Vec2::new(-1.5, 0.0) * (1.0 + 1e-16);
        let v = Vec2::new(1.0, 0.0);
        let (t, n) = toggles(p0, v, &o, 0.5, true, 5.0);
        assert_eq!(n, 1);
        assert!((t[0] - 3.0).abs() < 1e-12, "{t:?}");
        assert_eq!(toggles(p0, -v, &o, 0.5, false, 5.0).1, 0);
        // A tangent graze on the rim itself: outside.
        assert_eq!(toggles(o.center + Vec2::new(0.0, 1.5), v, &o, 0.5, false, 5.0).1, 0);
    }
}

#[cfg(test)]
mod against_dopri5 {
    use crate::integrate::{Crossing, Integrator, Observer, WorldState};
    use crate::model::dynamics::AgentInput;
    use crate::scenario::{builtin, Method, Scenario};
    use crate::{Real, Vec2};

    #[derive(Default)]
    struct Log(Vec<Crossing>);
    impl Observer for Log {
        fn point(&mut self, _: Real, _: &[Real], _: &[bool]) {}
        fn crossing(&mut self, c: Crossing) {
            self.0.push(c);
        }
    }

    fn with(sc: &Scenario, f: impl FnOnce(&mut crate::scenario::SimSpec)) -> Scenario {
        let mut spec = sc.spec().clone();
        f(&mut spec.sim);
        Scenario::new(spec).unwrap()
    }

    /// Replace-mode inputs that send each robot back and forth through the annulus of obstacle
    /// i mod m, clear of the obstacle itself: towards a point 2.5 m on one side of it, then on
    /// the other (every 0.6 s), at 6 m/s, turned by a pseudo-random angle each step.
    fn run(sc: &Scenario, steps: u64) -> (WorldState, Vec<Crossing>, crate::integrate::Stats) {
        run_with(sc, steps, 0.3)
    }

    /// [`run`] with the paths `lateral` R_safe off the obstacles' centre line plus their
    /// radius (negative: through the obstacles).
    fn run_with(sc: &Scenario, steps: u64, lateral: Real) -> (WorldState, Vec<Crossing>, crate::integrate::Stats) {
        let mut integ = Integrator::new(sc);
        let mut state = WorldState::initial(sc);
        let mut log = Log::default();
        let (n, m) = (sc.num_agents(), sc.num_obstacles());
        for k in 0..steps {
            let p = crate::model::dynamics::Layout { n }.p(&state.y).to_vec();
            let inputs: Vec<AgentInput> = (0..n)
                .map(|i| {
                    let side = if (k / 60) % 2 == 0 { 1.0 } else { -1.0 };
                    let o = &sc.obstacles[i % m];
                    let off = if lateral < 0.0 { 0.0 } else { o.radius + lateral * sc.r_safe };
                    let target = o.center + Vec2::new(side * 2.5, off);
                    let d = (target - p[i]).normalize();
                    let th = 0.1 * (((k * 7919 + i as u64 * 104729) % 1000) as Real / 1000.0 - 0.5);
                    let (c, s) = (th.cos(), th.sin());
                    AgentInput::Replace(6.0 * Vec2::new(c * d.x - s * d.y, s * d.x + c * d.y))
                })
                .collect();
            // New inputs: the cached derivative is stale (as `Env::step` does).
            integ.invalidate();
            integ.advance(sc, &mut state, &inputs, &mut log).unwrap();
        }
        (state, log.0, integ.stats)
    }

    /// The reference: dopri5 at rtol 1e-12 with the exact and straight steps off.
    fn converged(base: &Scenario) -> Scenario {
        with(base, |s| {
            s.integrator = Method::Dopri5;
            s.rtol = 1e-12;
            s.atol = 1e-12;
            s.exact_free_space = false;
            s.max_events = 1000;
        })
    }

    /// The worst of |a - b| / (1 + |b|).
    fn worst(a: &[Real], b: &[Real]) -> Real {
        a.iter().zip(b).map(|(a, b)| (a - b).abs() / (1.0 + b.abs())).fold(0.0, Real::max)
    }

    #[test]
    fn zeta_stays_accurate_when_a_robot_drives_through_an_obstacle() {
        // Through the obstacles (near their centres): eq. (8)'s alpha peaks at 1.5 /
        // MIN_DISTANCE on each boundary and its normal turns at the centre. RK4 in one step
        // per substep is 14% off in zeta here after 4 s; the refined pieces follow the
        // converged reference.
        let base = builtin::load("paper_fig1_v0").unwrap();
        let (ours, _, st) = run_with(&base, 400, -1.0);
        let refsc = converged(&base);
        let (reference, _, _) = run_with(&refsc, 400, -1.0);
        assert!(st.straight_steps > 100, "{st:?}");
        let err = worst(&ours.y, &reference.y);
        // 1.7e-7 at STEPS_PER_SCALE = 8 (8.4e-7 with Simpson's rule per refined RK4 substep).
        assert!(err < 1e-6, "worst relative error {err:e}: {:?} vs {:?}", ours.y, reference.y);
    }

    #[test]
    fn without_the_modes_rk4_on_zeta_follows_the_converged_reference_too() {
        // The fallback of a system whose eigensolver fails: forced here on a scenario that has
        // modes. Its own bits (so it ran), within the same bound of the reference.
        let base = builtin::load("paper_fig1_v0").unwrap();
        let (modal, _, _) = run_with(&base, 400, -1.0);
        super::RK4_ON_ZETA.with(|c| c.set(true));
        let (rk4, _, st) = run_with(&base, 400, -1.0);
        super::RK4_ON_ZETA.with(|c| c.set(false));
        let (reference, _, _) = run_with(&converged(&base), 400, -1.0);
        assert!(st.straight_steps > 100, "{st:?}");
        assert_ne!(rk4.y, modal.y, "the fallback took the modal path");
        let err = worst(&rk4.y, &reference.y);
        // 8.41e-7 (RK4's fourth-order forcing quadrature; the modal step's Gauss-Legendre 1.7e-7).
        assert!(err < 2e-6, "worst relative error {err:e}");
    }

    #[test]
    fn the_straight_step_matches_a_converged_dopri5_on_paths_through_the_annuli() {
        let base = builtin::load("paper_fig1_v0").unwrap();
        let (ours, ours_x, st) = run(&base, 400);
        let refsc = converged(&base);
        let (reference, ref_x, _) = run(&refsc, 400);
        // RK4 (the default) and dopri5 at its default tolerances, both on the straight step.
        let dp = with(&base, |s| s.integrator = Method::Dopri5);
        let (ours_dp, ours_dp_x, st_dp) = run(&dp, 400);
        for (name, (y, xs, st), tol) in
            [("rk4", (&ours, &ours_x, &st), 1e-10), ("dopri5", (&ours_dp, &ours_dp_x, &st_dp), 1e-8)]
        {
            assert!(st.straight_steps > 20 && xs.len() > 20, "{name}: {st:?}, {} crossings", xs.len());
            assert_eq!(st.fallback_steps, 0, "{name}");
            assert_eq!(xs.len(), ref_x.len(), "{name}");
            for (a, b) in xs.iter().zip(&ref_x) {
                assert!(a.agent == b.agent && a.obstacle == b.obstacle && a.entering == b.entering, "{a:?} vs {b:?}");
                // The reference locates to 1e-12 s (`events::EVENT_TIME_TOL`).
                assert!((a.time - b.time).abs() < 1e-11, "{name}: {a:?} vs {b:?}");
            }
            let err = worst(&y.y, &reference.y);
            // Positions to rounding; zeta within the modal steps' error (1.1e-11 here, the
            // forcing by Gauss-Legendre over each piece between crossings; 4.4e-10 by Simpson's
            // rule per substep), or dopri5's tolerance (1.2e-10).
            assert!(err < tol, "{name}: worst relative error {err:e}");
            assert_eq!(y.active, reference.active, "{name}");
        }
    }
}

#[cfg(test)]
mod free_space {
    use crate::integrate::{Integrator, NoObserver, WorldState};
    use crate::model::dynamics::AgentInput;
    use crate::scenario::{builtin, Method, Scenario};
    use crate::{Real, Vec2};

    fn far(method: Method, exact: bool) -> Scenario {
        let mut spec = builtin::load("paper_fig1_v0").unwrap().spec().clone();
        for o in &mut spec.obstacles {
            o.center = [o.center[0] - 100.0, o.center[1] - 100.0];
        }
        spec.sim.integrator = method;
        spec.sim.exact_free_space = exact;
        spec.sim.rtol = 1e-13;
        spec.sim.atol = 1e-15;
        Scenario::new(spec).unwrap()
    }

    #[test]
    fn a_straight_step_that_meets_no_annulus_is_exact() {
        // Mode replace under RK4, no annulus within reach: every step closed form (zeta from
        // e^{Ah}), equal to dopri5 at rtol 1e-13 with the exact step off.
        let (ours, reference) = (far(Method::Rk4, true), far(Method::Dopri5, false));
        let inputs: Vec<AgentInput> =
            (0..3).map(|i| AgentInput::Replace(Vec2::new(1.5 - i as Real, 0.5 * i as Real - 2.0))).collect();
        let (mut io, mut ir) = (Integrator::new(&ours), Integrator::new(&reference));
        let mut yo = WorldState::initial(&ours);
        for (k, x) in yo.y[6..14].iter_mut().enumerate() {
            *x = 0.3 * k as Real - 1.0;
        }
        let mut yr = yo.clone();
        for _ in 0..200 {
            io.advance(&ours, &mut yo, &inputs, &mut NoObserver).unwrap();
            ir.advance(&reference, &mut yr, &inputs, &mut NoObserver).unwrap();
        }
        assert_eq!((io.stats.exact_steps, io.stats.straight_steps, io.stats.rhs_evals), (200, 0, 0), "{:?}", io.stats);
        for (k, (a, b)) in yo.y.iter().zip(&yr.y).enumerate() {
            assert!((a - b).abs() < 1e-10 * (1.0 + b.abs()), "y[{k}] = {a} vs dopri5 {b}");
        }
    }

    /// Counts the points; wants the inner ones.
    #[derive(Default)]
    struct Points(usize);
    impl crate::integrate::Observer for Points {
        fn point(&mut self, _: Real, _: &[Real], _: &[bool]) {
            self.0 += 1;
        }
        fn crossing(&mut self, _: crate::integrate::Crossing) {}
        fn wants_substep_points(&self) -> bool {
            true
        }
    }

    #[test]
    fn the_trajectory_does_not_depend_on_whether_the_observer_wants_the_inner_points() {
        // paper_fig1 with the robots driven through the obstacles and out (exact steps far
        // off, straight pieces near): the same bits with and without the inner points, and
        // the observer sees every substep's end.
        let sc = builtin::load("paper_fig1_v0").unwrap();
        let (mut a, mut b) = (Integrator::new(&sc), Integrator::new(&sc));
        let (mut ya, mut yb) = (WorldState::initial(&sc), WorldState::initial(&sc));
        let mut pts = Points::default();
        for k in 0..300 {
            let v = Vec2::new(0.0, if k < 150 { -2.0 } else { 2.0 });
            let inputs = [AgentInput::Replace(v), AgentInput::Replace(0.5 * v), AgentInput::Replace(-v)];
            a.invalidate();
            b.invalidate();
            a.advance(&sc, &mut ya, &inputs, &mut NoObserver).unwrap();
            b.advance(&sc, &mut yb, &inputs, &mut pts).unwrap();
            assert_eq!(ya, yb, "step {k}");
        }
        assert!(a.stats.exact_steps > 50 && a.stats.straight_steps > 50 && a.stats.crossings > 0, "{:?}", a.stats);
        assert!(pts.0 as u64 >= 300 * sc.sim().substeps as u64, "{} points", pts.0);
    }
}
