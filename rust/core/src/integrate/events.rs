//! Crossings of the safe-annulus boundaries (the switch of eq. (8)): detection on the cubic
//! Hermite interpolant of a step, location by Illinois iteration on real partial steps, and the
//! handler both methods share once a crossing is found.

use super::{Bounces, Crossing, Observer, Stepper, WorldState};
use crate::error::{Error, Result};
use crate::model::avoidance::{alpha_active, annulus_switch};
use crate::model::dynamics::{
    active_from_positions, rhs_pair_off, rhs_sliding_off, rim_lambdas, rim_terms, AgentInput, Rims, NO_RIMS,
};
use crate::{Real, Vec2};

/// Which side of its boundary an agent-obstacle pair must stay on under the current switch:
/// g = s for an inactive pair (crossing when s drops to <= 0), g = -s for an active one.
#[inline]
pub(crate) fn g_of(active: bool, s: Real) -> Real {
    if active {
        -s
    } else {
        s
    }
}

/// The cubic Hermite interpolant at s in [0, 1] of a step of size h from (p0, v0) to (p1, v1).
#[inline]
pub(crate) fn hermite(s: Real, h: Real, p0: Vec2, v0: Vec2, p1: Vec2, v1: Vec2) -> Vec2 {
    let s2 = s * s;
    let s3 = s2 * s;
    let h00 = 2.0 * s3 - 3.0 * s2 + 1.0;
    let h10 = s3 - 2.0 * s2 + s;
    let h01 = -2.0 * s3 + 3.0 * s2;
    let h11 = s3 - s2;
    h00 * p0 + (h10 * h) * v0 + h01 * p1 + (h11 * h) * v1
}

/// Points at which the interpolant is sampled for a sign change.
const HERMITE_SAMPLES: usize = 8;

/// Hysteresis of the pair just toggled, metres: just above the rounding noise of s at |p| ~ 10.
/// Kept this small on purpose: near a tangential graze a threshold shift e moves the crossing
/// time by e / |ds/dt|, and the graze's impulse on zeta is c_alpha / R_safe times its length.
pub(crate) const HYSTERESIS: Real = 2e-14;

/// When an entry starts a sliding mode (second-order: the switch acts on d2s/dt2 = a0 + lambda b
/// through zeta). Where the equivalent control lambda_eq = -a0 / b lies strictly inside [0, 1],
/// a robot entering at inward speed v bounces: inside the annulus d2s/dt2 = a0 + b > 0 turns it
/// back within 2 v / (a0 + b), outside a0 < 0 brings it back within 2 v / |a0|, at most
/// v^2 / (2 |a0|) off the rim. The switch averages to lambda_eq over that orbit (its time inside
/// is the fraction |a0| / b of the period), so the Filippov motion is the chatter's mean, within
/// the orbit's size. The core slides once the orbit predicted at an entry is smaller than
/// SLIDE_AMPLITUDE and shorter than CHATTER_PERIOD, over which a0 and b barely change, and the
/// ride is predicted to outlast its orbit ([`EXIT_ACTION`]).
pub(crate) const SLIDE_AMPLITUDE: Real = 5e-6;
/// See [`SLIDE_AMPLITUDE`], seconds.
pub(crate) const CHATTER_PERIOD: Real = 5e-3;
/// The chatter orbit's action, m^2/s, that a ride may still have where it is predicted to end
/// for the core to slide on it. The Filippov motion leaves the rim at rest, where the chatter
/// leaves with its last bounce's speed (zeta_i off by that much), and that speed grows with the
/// action J = loop integral of ds/dt ds = (2/3) v^3 (1 / |a0| + 1 / (a0 + b)). Over a ride J decays
/// at the rate at which the robot's input damps ds/dt ([`Stepper::chatter_damping`]: 40.25/s
/// predicted, 39.6/s measured on `graze_hundreds_a` of tests/data/grazing.json), so a ride that
/// lambda_eq's trend over the pair's streak of bounces says lasts T is slid when
/// J e^(-rate T) <= EXIT_ACTION, however short T (an orbit of nanometres chattering at kHz,
/// which would exhaust RK4's crossing budget, slides at once). Measured on that file's rides of
/// 137 to 150 ms, slid from SLIDE_AMPLITUDE, the position error against scipy's solution by the
/// action left at their end: 5.5e-10, 9.6e-5; 1.6e-10, 1.4e-5; 4.5e-11, 1.4e-6; 1e-13, none of
/// its own (1.7e-7). At 1e-12 those three are followed crossing by crossing, and the rides of
/// seconds on the families slide.
pub(crate) const EXIT_ACTION: Real = 1e-12;
/// Bounces in a streak before its trend is trusted (lambda_eq varies from bounce to bounce).
pub(crate) const SLIDE_BOUNCES: u32 = 8;
/// Distance off the rim, metres, at which a sliding robot whose equivalent control left
/// [0, 1] is counted as gone (`Stepper::check_sliding`).
pub(crate) const LEAVE_DISTANCE: Real = 1e-7;

/// Width of the bracket at which a crossing time is accepted, seconds.
pub(crate) const EVENT_TIME_TOL: Real = 1e-12;

/// Secant steps from the interpolant's root before [`Stepper::locate`] falls back to Illinois
/// iteration on the bracket (two or three suffice on a transversal crossing).
const SECANT_STEPS: u32 = 4;

/// Where a step's interpolant crosses a boundary, in step time: the sample bracket [a, b] of the
/// first sign change, the root of the cubic in it and the cubic's slope dg/dt there.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct Bracket {
    pub(crate) a: Real,
    pub(crate) b: Real,
    pub(crate) est: Real,
    pub(crate) slope: Real,
}

impl Bracket {
    /// A pair already on the wrong side at the start of the step.
    pub(crate) const AT_START: Bracket = Bracket { a: 0.0, b: 0.0, est: 0.0, slope: 0.0 };
}

impl Stepper<'_> {
    /// The earliest crossing between y0 (derivative f0) and `y1` (derivative `f1`) over a step h:
    /// its pair index and [`Bracket`] in step time, or a zero bracket ([`Bracket::AT_START`]) for a
    /// pair already on the wrong side at the start.
    pub(crate) fn find_crossing(&self, y0: &[Real], h: Real, active: &[bool]) -> Option<(usize, Bracket)> {
        let (sc, m) = (self.sc, self.set.m);
        if m == 0 {
            return None;
        }
        let l = self.set.layout;
        let y1 = &self.s.y1;
        let (p0s, p1s) = (l.p(y0), l.p(y1));
        let (v0s, v1s) = (l.p(&self.s.f0), l.p(&self.s.f1));
        let mut best: Option<(usize, Bracket)> = None;
        for i in 0..l.n {
            let (p0, p1, v0, v1) = (p0s[i], p1s[i], v0s[i], v1s[i]);
            // Bound on how far the Hermite cubic strays from p0 over the step.
            let reach = (p1 - p0).norm() + 4.0 / 27.0 * h * (v0.norm() + v1.norm());
            for (k, o) in sc.obstacles.iter().enumerate() {
                let pair = i * m + k;
                if self.mem.slides(i, pair) {
                    continue;
                }
                let act = active[pair];
                let mg = self.margin(pair);
                let g0 = g_of(act, annulus_switch(p0, o, sc.r_safe)) + mg;
                if g0 < 0.0 {
                    return Some((pair, Bracket::AT_START));
                }
                let g1 = g_of(act, annulus_switch(p1, o, sc.r_safe)) + mg;
                if g1 >= 0.0 && g0.min(g1) > reach {
                    continue;
                }
                // Sample the cubic for the first sign change.
                let g_at = |s: Real| g_of(act, annulus_switch(hermite(s, h, p0, v0, p1, v1), o, sc.r_safe)) + mg;
                let mut lo = 0.0;
                let mut hi = None;
                for j in 1..=HERMITE_SAMPLES {
                    let s = j as Real / HERMITE_SAMPLES as Real;
                    let g = if j == HERMITE_SAMPLES { g1 } else { g_at(s) };
                    if g < 0.0 {
                        hi = Some(s);
                        break;
                    }
                    lo = s;
                }
                let Some(mut hi) = hi else { continue };
                let (a0, b0) = (lo, hi);
                let mut lo_b = lo;
                for _ in 0..40 {
                    let mid = 0.5 * (lo_b + hi);
                    if g_at(mid) < 0.0 {
                        hi = mid;
                    } else {
                        lo_b = mid;
                    }
                }
                let est = hi * h;
                if best.is_none_or(|(_, b)| est < b.est) {
                    // The cubic's slope at its root, per second (a central difference on it).
                    let d = 1e-6;
                    let slope = (g_at(hi + d) - g_at(hi - d)) / (2.0 * d * h);
                    best = Some((pair, Bracket { a: a0 * h, b: b0 * h, est, slope }));
                }
            }
        }
        best
    }

    #[inline]
    fn margin(&self, pair: usize) -> Real {
        if self.mem.just_toggled == Some(pair) {
            HYSTERESIS
        } else {
            0.0
        }
    }

    fn g_pair(&self, y: &[Real], pair: usize, active: &[bool]) -> Real {
        let m = self.set.m;
        let (i, k) = (pair / m, pair % m);
        let p = self.set.layout.p(y)[i];
        g_of(active[pair], annulus_switch(p, &self.sc.obstacles[k], self.sc.r_safe)) + self.margin(pair)
    }

    /// The crossing time of `pair` on real partial steps (the method's own step of that size
    /// from y0): secant steps from the interpolant's root, each aimed EVENT_TIME_TOL / 2 past the
    /// boundary, then, if they left the bracket or did not converge, Illinois iteration on the
    /// tightest bracket they found. Leaves the state just past the boundary in `yp` and returns
    /// the step time and whether the boundary was really crossed (false: `yp` is a plain partial
    /// step, no toggle).
    fn locate(&mut self, y0: &[Real], h: Real, pair: usize, br: Bracket, active: &[bool]) -> (Real, bool) {
        let g0 = self.g_pair(y0, pair, active);
        let g1 = self.g_pair(&self.s.y1, pair, active);
        let eval = |this: &mut Self, th: Real| {
            this.partial(y0, th, active);
            this.g_pair(&this.s.yp, pair, active)
        };
        // The latest point past the boundary keeps its state in `yb` (at b = h: in `y1`), so that
        // the answer is not stepped to again.
        let mut yb_t = Real::NAN;
        let keep = |this: &mut Self, yb_t: &mut Real, t: Real| {
            std::mem::swap(&mut this.s.yp, &mut this.s.yb);
            *yb_t = t;
        };
        let tol = EVENT_TIME_TOL;
        // Real points either side: (time, g), g >= 0 before the boundary and g < 0 past it.
        let mut lo = (0.0, g0);
        let mut hi = (g1 < 0.0).then_some((h, g1));
        // 1e-12 s: the jump in zeta's rate is c_alpha / R_safe, so a crossing-time error dt moves
        // zeta by about 1e-9 at most, far below either method's local error. A point past the
        // boundary is accepted once the time to the root that its residual stands for, at the
        // secant's slope, is within it: a residual in metres (a fixed 1e-13 m) is worth
        // 1e-13 / |ds/dt| seconds, which on a near-tangential graze is many times EVENT_TIME_TOL
        // (measured: such a bias over a thousand crossings moved positions by 2e-6 against
        // scipy's solution).
        let done = |lo: (Real, Real), hi: (Real, Real), slope: Real| hi.0 - lo.0 <= tol || -hi.1 <= tol * -slope;
        let mut slope = br.slope;
        let mut x = br.est;
        let mut last: Option<(Real, Real)> = None;
        if slope < 0.0 && slope.is_finite() && x > 0.0 && x <= h {
            for _ in 0..SECANT_STEPS {
                let gx = eval(self, x);
                if gx < 0.0 {
                    keep(self, &mut yb_t, x);
                    hi = Some((x, gx));
                } else if x > lo.0 {
                    lo = (x, gx);
                }
                if let Some((xl, gl)) = last {
                    let sl = (gx - gl) / (x - xl);
                    if sl < 0.0 && sl.is_finite() {
                        slope = sl;
                    }
                }
                last = Some((x, gx));
                if let Some(b) = hi {
                    if done(lo, b, slope) {
                        self.past(y0, h, b.0, yb_t, active);
                        return (b.0, true);
                    }
                }
                // Within the real bracket, and short of the interpolant's bracket's end while no
                // point past the boundary is known (beyond it, a point before the boundary may
                // be past a graze's entry and exit).
                let next = x - gx / slope + 0.5 * tol;
                let upper = match hi {
                    Some(b) if b.0 < h => b.0,
                    _ => br.b,
                };
                if !(next > lo.0 && next < upper) {
                    break;
                }
                x = next;
            }
        }
        // Illinois iteration on a real bracket: the points found above, else the interpolant's
        // bracket, else the whole step.
        let (mut a, mut ga) = if lo.0 >= br.a || br.a == 0.0 { lo } else { (br.a, eval(self, br.a)) };
        let (mut b, mut gb) = match hi {
            Some(b) if b.0 < h || br.b == h => b,
            None if br.b == h => (h, g1),
            _ => {
                let gb = eval(self, br.b);
                if gb < 0.0 {
                    keep(self, &mut yb_t, br.b);
                }
                (br.b, gb)
            }
        };
        if !(ga >= 0.0 && gb < 0.0) {
            if g1 < 0.0 {
                (a, ga, b, gb) = (0.0, g0, h, g1);
            } else {
                // The interpolant dipped across but the real step does not: no crossing here.
                // Advance to the middle of the bracket without toggling; the shorter rest of the
                // step is then checked again with a more accurate interpolant.
                let th = 0.5 * (br.a + br.b);
                self.partial(y0, th, active);
                return (th, false);
            }
        }
        let mut side = 0i8;
        for _ in 0..60 {
            if done((a, ga), (b, gb), (ga - gb) / (a - b)) {
                break;
            }
            let mut c = b - gb * (b - a) / (gb - ga);
            if !(c > a && c < b) {
                c = 0.5 * (a + b);
            }
            let gc = eval(self, c);
            if gc < 0.0 {
                keep(self, &mut yb_t, c);
                b = c;
                gb = gc;
                if side == -1 {
                    ga *= 0.5;
                }
                side = -1;
            } else {
                a = c;
                ga = gc;
                if side == 1 {
                    gb *= 0.5;
                }
                side = 1;
            }
        }
        self.past(y0, h, b, yb_t, active);
        (b, true)
    }

    /// The state at step time b, past the boundary, into `yp`: the one `locate` kept in `yb`
    /// (`yb_t`), at b = h the step's end, else (never on the paths above) a partial step.
    fn past(&mut self, y0: &[Real], h: Real, b: Real, yb_t: Real, active: &[bool]) {
        if yb_t == b {
            std::mem::swap(&mut self.s.yp, &mut self.s.yb);
        } else if b == h {
            self.s.yp.copy_from_slice(&self.s.y1);
        } else {
            self.partial(y0, b, active);
        }
    }

    /// Cuts the current step at the crossing of `pair` (or at once for a pair already on the
    /// wrong side, `bracket.b == 0`): moves the state there, returns (time taken, crossed).
    fn cut(&mut self, state: &mut WorldState, h: Real, pair: usize, bracket: Bracket) -> (Real, bool) {
        if bracket.b == 0.0 {
            return (0.0, true);
        }
        let r = self.locate(&state.y, h, pair, bracket, &state.active);
        std::mem::swap(&mut state.y, &mut self.s.yp);
        r
    }

    /// The crossing handler of both methods: cuts the step of size h from t (env step end tb)
    /// at the crossing of `pair`, toggles its switch if it was really crossed, reports the point;
    /// returns the new time.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn on_crossing<O: Observer>(
        &mut self,
        state: &mut WorldState,
        t: Real,
        tb: Real,
        h: Real,
        pair: usize,
        bracket: Bracket,
        obs: &mut O,
    ) -> Result<Real> {
        let (theta, crossed) = self.cut(state, h, pair, bracket);
        let mut t = if theta >= tb - t { tb } else { t + theta };
        Self::check_finite(&state.y, t)?;
        if crossed {
            self.toggle(state, pair, t, obs);
            let i = pair / self.set.m;
            if !self.mem.crossed_in_step[i] {
                self.mem.crossed_in_step[i] = true;
                self.crossing_robots += 1;
            }
        }
        self.mem.f0_valid = false;
        obs.point(t, &state.y, &state.active);
        if crossed && state.active[pair] {
            t = self.maybe_slide(state, pair, t, tb, obs)?;
        }
        Ok(t)
    }

    pub(crate) fn toggle<O: Observer>(&mut self, state: &mut WorldState, pair: usize, t: Real, obs: &mut O) {
        let m = self.set.m;
        state.active[pair] = !state.active[pair];
        self.mem.just_toggled = Some(pair);
        self.stats.crossings += 1;
        obs.crossing(Crossing { time: t, agent: pair / m, obstacle: pair % m, entering: state.active[pair] });
    }

    /// After a located entry of `pair` at t (segment end tb): if the robot has no other annulus
    /// on and the bounce it starts is a small, fast chatter orbit ([`SLIDE_AMPLITUDE`]), moves on
    /// to the orbit's inner turning point (ds/dt = 0, the orbit's mean normal speed, about
    /// v / (a0 + b) later: a partial step with the switch on) and slides from there, so that the
    /// Filippov motion starts on the sliding set s = ds/dt = 0 instead of pulling an inward speed
    /// back to it. Returns the time reached.
    fn maybe_slide<O: Observer>(
        &mut self,
        state: &mut WorldState,
        pair: usize,
        t: Real,
        tb: Real,
        obs: &mut O,
    ) -> Result<Real> {
        let m = self.set.m;
        let i = pair / m;
        // `sim.exact_free_space = false`: the located-crossing integrators alone.
        if !self.set.exact_free_space || self.mem.sliding[i][1].is_some() {
            return Ok(t);
        }
        if let Some(p1) = self.mem.sliding[i][0] {
            self.maybe_corner(state, p1, pair, t, obs);
            return Ok(t);
        }
        if (0..m).any(|k| k != pair % m && state.active[i * m + k]) {
            return Ok(t);
        }
        rhs_pair_off(self.sc, &state.y, &state.active, self.inputs, Some(pair), &mut self.s.k[6]);
        self.stats.rhs_evals += 1;
        let Some(rt) = rim_terms(self.sc, &state.y, self.inputs, pair, &self.s.k[6]) else { return Ok(t) };
        let eq = rt.lambda_eq();
        if !(eq > 0.0 && eq < 1.0) {
            return Ok(t);
        }
        if rt.first_order {
            // `LawNoDiffusion`: the switch acts on ds/dt itself. With the field pointing at the
            // rim from both sides there is no orbit: the located crossings would chatter with a
            // width set by the step alone, and the Filippov motion is their limit.
            self.start_sliding(i, [Some(pair), None], t, obs);
            return Ok(t);
        }
        // The orbit (a0 < 0 < a0 + b here): its size and period from the inward speed v.
        let (v, out, inn) = ((-rt.sd).max(0.0), -rt.a0, rt.a0 + rt.b);
        if v * v / (2.0 * out) > SLIDE_AMPLITUDE || 2.0 * v * (1.0 / out + 1.0 / inn) > CHATTER_PERIOD {
            self.mem.bounces[pair] = None;
            return Ok(t);
        }
        // A lasting rim, not a passing graze: over a streak of SLIDE_BOUNCES bounces or more,
        // lambda_eq's trend keeps it inside (0, 1) for long enough that the orbit dies out first
        // (EXIT_ACTION).
        let b = match self.mem.bounces[pair] {
            Some(b) if t - b.t < CHATTER_PERIOD => Bounces { t, n: b.n + 1, ..b },
            _ => Bounces { t, t0: t, eq0: eq, n: 1 },
        };
        self.mem.bounces[pair] = Some(b);
        if b.n < SLIDE_BOUNCES {
            return Ok(t);
        }
        let rate = (eq - b.eq0) / (t - b.t0);
        let horizon = if rate < 0.0 { eq / -rate } else { (1.0 - eq) / rate };
        // The time the orbit needs to die out (EXIT_ACTION) before the ride ends.
        let action = 2.0 / 3.0 * v * v * v * (1.0 / out + 1.0 / inn);
        let damping = self.chatter_damping(i);
        let outlast = if action <= EXIT_ACTION {
            0.0
        } else if damping > 0.0 {
            (action / EXIT_ACTION).ln() / damping
        } else {
            Real::INFINITY
        };
        if horizon < outlast {
            return Ok(t);
        }
        let tau = v / inn;
        let mut t = t;
        if tau > 0.0 {
            if t + tau >= tb {
                return Ok(t); // the next bounce, in the next segment
            }
            if !self.mem.f0_valid {
                self.eval_f0(state);
            }
            self.partial(&state.y, tau, &state.active);
            // No other pair may change sides on the way (it would be a crossing missed).
            let l = self.set.layout;
            let (p0s, p1s) = (l.p(&state.y), l.p(&self.s.yp));
            for (q, &act) in state.active.iter().enumerate() {
                let (j, k) = (q / m, q % m);
                let o = &self.sc.obstacles[k];
                if q != pair
                    && !self.mem.slides(j, q)
                    && g_of(act, annulus_switch(p0s[j], o, self.sc.r_safe)) >= 0.0
                    && g_of(act, annulus_switch(p1s[j], o, self.sc.r_safe)) < 0.0
                {
                    return Ok(t);
                }
            }
            std::mem::swap(&mut state.y, &mut self.s.yp);
            t += tau;
            self.mem.f0_valid = false;
            Self::check_finite(&state.y, t)?;
            obs.point(t, &state.y, &state.active);
        }
        self.start_sliding(i, [Some(pair), None], t, obs);
        Ok(t)
    }

    /// Eqs. (3), (6), (10), (11): the rate at which robot i's input damps ds/dt on a rim, 1/s. With
    /// the pair's switch held, d(ds/dt)/dt takes -c_f deg_i ds/dt from the formation term (3),
    /// -c_zeta deg_i from the diffusion (10) of zeta_i (whose fast part is ds/dt's: u_i = ... +
    /// zeta_i, eq. (11)) and -c_p / N from the centroid term (6); deg_i is the sum of the robot's
    /// edge weights. A policy's input in place of uf + ug (`ReplacePlusZeta`) leaves the
    /// diffusion alone.
    fn chatter_damping(&self, i: usize) -> Real {
        let g = &self.sc.gains;
        let deg: Real = self.sc.graph.neighbours(i).map(|(_, w)| w).sum();
        match self.inputs.get(i).copied().unwrap_or_default() {
            AgentInput::ReplacePlusZeta(_) => g.c_zeta * deg,
            _ => (g.c_f + g.c_zeta) * deg + g.c_p / self.set.layout.n as Real,
        }
    }

    /// A robot sliding on the rim of `p1` enters the annulus of `pair` (overlapping annuli): it
    /// slides on both at once (a corner, where it stops) if both equivalent controls of the
    /// 2 x 2 system lie strictly inside (0, 1) and no third annulus of it is on. The drift of its
    /// entry speed off the corner decays at the sliding rate.
    fn maybe_corner<O: Observer>(&mut self, state: &WorldState, p1: usize, pair: usize, t: Real, obs: &mut O) {
        let m = self.set.m;
        let i = pair / m;
        if (0..m).any(|k| i * m + k != p1 && i * m + k != pair && state.active[i * m + k]) {
            return;
        }
        let rims = [Some(p1), Some(pair)];
        // The field with both pairs of robot i off (the other robots' sliding pairs too: they do
        // not enter robot i's derivatives).
        let held = std::mem::replace(&mut self.mem.sliding[i], rims);
        rhs_sliding_off(self.sc, &state.y, &state.active, self.inputs, &self.mem.sliding, &mut self.s.k[6]);
        self.mem.sliding[i] = held;
        self.stats.rhs_evals += 1;
        let Some((l1, l2, _)) = rim_lambdas(self.sc, &state.y, self.inputs, rims, &self.s.k[6], true) else { return };
        if l1 > 0.0 && l1 < 1.0 && l2 > 0.0 && l2 < 1.0 {
            self.start_sliding(i, rims, t, obs);
            return;
        }
        // Else the robot may pass from the rim of p1 onto the new one: sliding on it alone, with
        // p1 off, is Filippov's motion if its equivalent control lies in (0, 1) and the field
        // then carries the robot off p1's rim (into free space). p1's switch is left on for the
        // crossing that follows to turn off.
        let (Some(r1), Some(r2)) = (
            rim_terms(self.sc, &state.y, self.inputs, p1, &self.s.k[6]),
            rim_terms(self.sc, &state.y, self.inputs, pair, &self.s.k[6]),
        ) else {
            return;
        };
        let l2 = r2.lambda_eq();
        let p = self.set.layout.p(&state.y)[i];
        let n1 = (p - self.sc.obstacles[p1 % m].center).normalize();
        let b12 = self.sc.gains.c_alpha * n1.dot(&alpha_active(p, &self.sc.obstacles[pair % m]));
        if l2 > 0.0 && l2 < 1.0 && r1.a0 + l2 * b12 > 0.0 {
            self.start_sliding(i, [Some(pair), None], t, obs);
        }
    }

    fn start_sliding<O: Observer>(&mut self, i: usize, rims: Rims, t: Real, obs: &mut O) {
        self.set_rims(i, rims, t, obs);
        self.mem.just_toggled = None;
        self.stats.sliding_entries += 1;
    }

    /// Robot i now slides on `rims`: keeps the count and tells the observer which rims it
    /// started or stopped riding at t.
    pub(crate) fn set_rims<O: Observer>(&mut self, i: usize, rims: Rims, t: Real, obs: &mut O) {
        let (old, m) = (self.mem.sliding[i], self.set.m);
        for q in old.iter().flatten().filter(|q| !rims.contains(&Some(**q))) {
            obs.rim(i, q % m, t, false);
        }
        for q in rims.iter().flatten().filter(|q| !old.contains(&Some(**q))) {
            obs.rim(i, q % m, t, true);
        }
        self.mem.n_sliding = self.mem.n_sliding + usize::from(rims[0].is_some()) - usize::from(old[0].is_some());
        self.mem.sliding[i] = rims;
    }

    /// After an accepted step of size h ending at t while robots slide: counts the time, and
    /// ends each robot's sliding when its equivalent control leaves [0, 1] (below 0 the field
    /// carries the robot off the rim: the switch goes off, an exit at t; above 1 it stays on).
    /// One right-hand-side evaluation with every sliding pair off serves all of them (each
    /// lambda_i depends on its own switch only). True if a sliding ended (the cached derivative
    /// is then stale).
    pub(crate) fn check_sliding<O: Observer>(&mut self, state: &mut WorldState, h: Real, t: Real, obs: &mut O) -> bool {
        if self.mem.n_sliding == 0 {
            return false;
        }
        self.stats.sliding_time += h * self.mem.n_sliding as Real;
        rhs_sliding_off(self.sc, &state.y, &state.active, self.inputs, &self.mem.sliding, &mut self.s.k[6]);
        self.stats.rhs_evals += 1;
        let m = self.set.m;
        let mut ended = false;
        for i in 0..self.mem.sliding.len() {
            let rims = self.mem.sliding[i];
            let Some(p1) = rims[0] else { continue };
            let l = rim_lambdas(self.sc, &state.y, self.inputs, rims, &self.s.k[6], true);
            if let (Some(p2), Some((l1, l2, _))) = (rims[1], l) {
                // A corner: while both weights lie in [0, 1] the robot stays; a rim whose weight
                // left it is let go with its switch held on (the field then carries the robot off
                // that annulus, or into it, and the crossing is located), the robot sliding on
                // the other.
                let ok = |l: Real| (0.0..=1.0).contains(&l);
                let keep = match (ok(l1), ok(l2)) {
                    (true, true) => continue,
                    (true, false) => [Some(p1), None],
                    (false, true) => [Some(p2), None],
                    (false, false) => NO_RIMS,
                };
                self.set_rims(i, keep, t, obs);
                ended = true;
                continue;
            }
            let pair = p1;
            let p = self.set.layout.p(&state.y)[i];
            let s = annulus_switch(p, &self.sc.obstacles[pair % m], self.sc.r_safe);
            // Clamped at 0 (1), the sliding field is the switch-off (on) field itself, so leaving
            // late is harmless; leaving early would restart the chatter. A robot leaves once the
            // equivalent control is out of [0, 1] and it has moved LEAVE_DISTANCE off the rim.
            let (leave, toggle) = match l.map(|l| l.0) {
                Some(l) if l > 1.0 && s < -LEAVE_DISTANCE => (true, false),
                Some(l) if l < 0.0 && s > LEAVE_DISTANCE => (true, true),
                Some(_) => (false, false),
                // The mode changed (a policy's input kind), or the corner degenerated: the switches
                // as the position says.
                None => (true, s > 0.0),
            };
            if leave {
                self.set_rims(i, NO_RIMS, t, obs);
                if toggle {
                    self.toggle(state, pair, t, obs);
                }
                if let Some(p2) = rims[1] {
                    let s2 = annulus_switch(p, &self.sc.obstacles[p2 % m], self.sc.r_safe);
                    if s2 > 0.0 {
                        self.toggle(state, p2, t, obs);
                    }
                }
                ended = true;
            }
        }
        ended
    }

    /// After a fallback step: set the switch from the positions, reporting each change at t.
    pub(crate) fn resync<O: Observer>(&mut self, state: &mut WorldState, t: Real, obs: &mut O) {
        active_from_positions(self.sc, &state.y, &mut self.s.stage_active);
        for pair in 0..state.active.len() {
            if self.s.stage_active[pair] != state.active[pair] {
                self.toggle(state, pair, t, obs);
            }
        }
    }

    pub(crate) fn check_finite(y: &[Real], t: Real) -> Result<()> {
        if crate::all_finite(y) {
            Ok(())
        } else {
            Err(Error::Diverged { time: t, message: "the state became non-finite".into() })
        }
    }

    /// Conservative test, before f(`y1`) is known, of whether any pair may cross in the step:
    /// the RK4 stages bound the speed over the step by twice their largest value (a bound
    /// that holds by a wide margin for steps that resolve the dynamics); a sign change at the
    /// step's end is always caught.
    pub(crate) fn near_boundary(&self, y0: &[Real], h: Real, active: &[bool]) -> bool {
        let (sc, m) = (self.sc, self.set.m);
        if m == 0 {
            return false;
        }
        let l = self.set.layout;
        let y1 = &self.s.y1;
        let (p0s, p1s) = (l.p(y0), l.p(y1));
        let (v0s, v2s, v3s, v4s) = (l.p(&self.s.f0), l.p(&self.s.k[0]), l.p(&self.s.k[1]), l.p(&self.s.k[2]));
        for i in 0..l.n {
            let vmax = v0s[i].norm().max(v2s[i].norm()).max(v3s[i].norm()).max(v4s[i].norm());
            let reach = (p1s[i] - p0s[i]).norm() + 4.0 / 27.0 * h * 3.0 * vmax;
            for (k, o) in sc.obstacles.iter().enumerate() {
                let pair = i * m + k;
                if self.mem.slides(i, pair) {
                    continue;
                }
                let mg = self.margin(pair);
                let g0 = g_of(active[pair], annulus_switch(p0s[i], o, sc.r_safe)) + mg;
                let g1 = g_of(active[pair], annulus_switch(p1s[i], o, sc.r_safe)) + mg;
                if g1 < 0.0 || g0.min(g1) <= reach {
                    return true;
                }
            }
        }
        false
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hermite_interpolant_has_the_end_values_and_slopes() {
        let (h, p0, v0, p1, v1) =
            (0.3, Vec2::new(1.0, -2.0), Vec2::new(4.0, 0.5), Vec2::new(2.5, -1.0), Vec2::new(-3.0, 7.0));
        assert_eq!(hermite(0.0, h, p0, v0, p1, v1), p0);
        assert_eq!(hermite(1.0, h, p0, v0, p1, v1), p1);
        // dp/dt = (dp/ds) / h by central differences (the cubic makes them exact to O(eps^2)).
        let eps = 1e-6;
        let slope =
            |s: Real| (hermite(s + eps, h, p0, v0, p1, v1) - hermite(s - eps, h, p0, v0, p1, v1)) / (2.0 * eps * h);
        assert!((slope(0.0) - v0).norm() < 1e-7, "{:?} vs {v0:?}", slope(0.0));
        assert!((slope(1.0) - v1).norm() < 1e-7, "{:?} vs {v1:?}", slope(1.0));
        // It reproduces a cubic exactly.
        let q = |t: Real| Vec2::new(1.0 + 2.0 * t - t * t * t, 3.0 * t * t - 0.5);
        let dq = |t: Real| Vec2::new(2.0 - 3.0 * t * t, 6.0 * t);
        for s in [0.1, 0.25, 0.5, 0.9] {
            let got = hermite(s, h, q(0.0), dq(0.0), q(h), dq(h));
            assert!((got - q(s * h)).norm() < 1e-14, "s = {s}: {got:?} vs {:?}", q(s * h));
        }
    }

    #[test]
    fn g_is_positive_on_the_side_the_switch_holds() {
        assert_eq!(g_of(false, 0.3), 0.3);
        assert_eq!(g_of(true, 0.3), -0.3);
        assert_eq!(g_of(true, -0.2), 0.2);
    }
}
