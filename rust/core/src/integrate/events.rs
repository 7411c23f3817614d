//! Crossings of the safe-annulus boundaries (the switch of eq. (8)): detection on the cubic
//! Hermite interpolant of a step, location by Illinois iteration on real partial steps, and the
//! handler both methods share once a crossing is found.

use super::{Crossing, Observer, Stepper, WorldState};
use crate::error::{Error, Result};
use crate::model::avoidance::annulus_switch;
use crate::model::dynamics::{active_from_positions, rhs_pair_off, sliding_lambda};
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

/// When an entry starts a sliding mode (second-order: the switch acts on d2s/dt2 through
/// zeta): the pair's equivalent control lies strictly inside [0, 1], and either it left the
/// annulus less than SLIDE_GAP ago (a spiral of narrowing gaps toward the accumulation point),
/// or it entered less than BOUNCE_PERIOD ago with an inward speed below BOUNCE_SPEED (the
/// rim's steady chatter: an entry every 0.1 to 0.6 ms, each inside for about 1e-7 s). A robot
/// that crosses an annulus or grazes it once re-enters tens of milliseconds later, if at all.
/// Entering earlier along a spiral costs accuracy (measured: 1e-3 transient position error
/// entering at 1 mm/s), later costs located crossings.
pub(crate) const SLIDE_GAP: Real = 2e-4;
/// See [`SLIDE_GAP`], seconds.
pub(crate) const BOUNCE_PERIOD: Real = 1e-3;
/// See [`SLIDE_GAP`], m/s.
pub(crate) const BOUNCE_SPEED: Real = 1e-4;
/// Distance off the rim, metres, at which a sliding robot whose equivalent control left
/// [0, 1] is counted as gone (`Stepper::check_sliding`).
pub(crate) const LEAVE_DISTANCE: Real = 1e-7;

/// Width of the bracket at which a crossing time is accepted, seconds.
pub(crate) const EVENT_TIME_TOL: Real = 1e-12;

impl Stepper<'_> {
    /// The earliest crossing between y0 (derivative f0) and `y1` (derivative `f1`) over a step h:
    /// (pair index, bracket [a, b] in step time), or `Some((pair, 0, 0))` for a pair already on
    /// the wrong side at the start.
    pub(crate) fn find_crossing(&self, y0: &[Real], h: Real, active: &[bool]) -> Option<(usize, Real, Real)> {
        let (sc, m) = (self.sc, self.set.m);
        if m == 0 {
            return None;
        }
        let l = self.set.layout;
        let y1 = &self.s.y1;
        let (p0s, p1s) = (l.p(y0), l.p(y1));
        let (v0s, v1s) = (l.p(&self.s.f0), l.p(&self.s.f1));
        let mut best: Option<(usize, Real, Real, Real)> = None; // pair, a, b, estimate
        for i in 0..l.n {
            let (p0, p1, v0, v1) = (p0s[i], p1s[i], v0s[i], v1s[i]);
            // Bound on how far the Hermite cubic strays from p0 over the step.
            let reach = (p1 - p0).norm() + 4.0 / 27.0 * h * (v0.norm() + v1.norm());
            for (k, o) in sc.obstacles.iter().enumerate() {
                let pair = i * m + k;
                if self.mem.sliding == Some(pair) {
                    continue;
                }
                let act = active[pair];
                let mg = self.margin(pair);
                let g0 = g_of(act, annulus_switch(p0, o, sc.r_safe)) + mg;
                if g0 < 0.0 {
                    return Some((pair, 0.0, 0.0));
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
                if best.is_none_or(|b| est < b.3) {
                    best = Some((pair, a0 * h, b0 * h, est));
                }
            }
        }
        best.map(|(pair, a, b, _)| (pair, a, b))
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

    /// Illinois iteration for the crossing time of `pair` on real partial steps; leaves the
    /// state just past the boundary in `yp` and returns the step time and whether the boundary
    /// was really crossed (false: `yp` is a plain partial step, no toggle).
    fn locate(&mut self, y0: &[Real], h: Real, pair: usize, bracket: (Real, Real), active: &[bool]) -> (Real, bool) {
        let g0 = self.g_pair(y0, pair, active);
        let g1 = self.g_pair(&self.s.y1, pair, active);
        let eval = |this: &mut Self, th: Real| {
            this.partial(y0, th, active);
            this.g_pair(&this.s.yp, pair, active)
        };
        // Real bracket: try the Hermite one, else the whole step.
        let (mut a, mut b) = bracket;
        let mut ga = if a == 0.0 { g0 } else { eval(self, a) };
        let mut gb = if b == h { g1 } else { eval(self, b) };
        if !(ga >= 0.0 && gb < 0.0) {
            if g1 < 0.0 {
                a = 0.0;
                ga = g0;
                b = h;
                gb = g1;
            } else {
                // The interpolant dipped across but the real step does not: no crossing here.
                // Advance to the middle of the bracket without toggling; the shorter rest of the
                // step is then checked again with a more accurate interpolant.
                let th = 0.5 * (bracket.0 + bracket.1);
                self.partial(y0, th, active);
                return (th, false);
            }
        }
        let mut side = 0i8;
        for _ in 0..60 {
            // 1e-12 s: the jump in zeta's rate is c_alpha / R_safe, so a crossing-time error
            // dt moves zeta by about 1e-9 at most, far below either method's local error.
            if b - a <= EVENT_TIME_TOL || gb > -1e-13 {
                break;
            }
            let mut c = b - gb * (b - a) / (gb - ga);
            if !(c > a && c < b) {
                c = 0.5 * (a + b);
            }
            let gc = eval(self, c);
            if gc < 0.0 {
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
        self.partial(y0, b, active);
        (b, true)
    }

    /// Cuts the current step at the crossing of `pair` (or at once for a pair already on the
    /// wrong side, `bracket.1 == 0`): moves the state there, returns (time taken, crossed).
    fn cut(&mut self, state: &mut WorldState, h: Real, pair: usize, bracket: (Real, Real)) -> (Real, bool) {
        if bracket.1 == 0.0 {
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
        bracket: (Real, Real),
        obs: &mut O,
    ) -> Result<Real> {
        let (theta, crossed) = self.cut(state, h, pair, bracket);
        let t = if theta >= tb - t { tb } else { t + theta };
        Self::check_finite(&state.y, t)?;
        if crossed {
            self.toggle(state, pair, t, obs);
            if state.active[pair] {
                self.maybe_slide(state, pair, t);
            }
            let lc = if state.active[pair] { &mut self.mem.last_entry } else { &mut self.mem.last_exit };
            if lc[0].is_some_and(|(p, _)| p != pair) {
                lc[1] = lc[0];
            }
            lc[0] = Some((pair, t));
        }
        self.mem.f0_valid = false;
        obs.point(t, &state.y, &state.active);
        Ok(t)
    }

    fn toggle<O: Observer>(&mut self, state: &mut WorldState, pair: usize, t: Real, obs: &mut O) {
        let m = self.set.m;
        state.active[pair] = !state.active[pair];
        self.mem.just_toggled = Some(pair);
        self.stats.crossings += 1;
        obs.crossing(Crossing { time: t, agent: pair / m, obstacle: pair % m, entering: state.active[pair] });
    }

    /// The equivalent control lambda_eq of `pair` at the current state (one right-hand-side
    /// evaluation with the pair off, into `k[6]`), None where its mode does not slide.
    fn lambda_at(&mut self, state: &WorldState, pair: usize) -> Option<Real> {
        let s = &mut *self.s;
        rhs_pair_off(self.sc, &state.y, &state.active, self.inputs, Some(pair), &mut s.k[6]);
        self.stats.rhs_evals += 1;
        sliding_lambda(self.sc, &state.y, self.inputs, pair, &s.k[6]).map(|(_, eq)| eq)
    }

    /// After a located entry of `pair`: slide on its rim if the crossings accumulate there (its
    /// previous entry, among the last two pairs', was less than [`SLIDE_GAP`] ago), the robot has no other
    /// annulus on, and the equivalent control lies strictly inside [0, 1].
    fn maybe_slide(&mut self, state: &WorldState, pair: usize, t: Real) {
        // `sim.exact_free_space = false`: the located-crossing integrators alone, as before.
        if !self.set.exact_free_space || !state.active[pair] || self.mem.sliding.is_some() {
            return;
        }
        let since = |list: &[Option<(usize, Real)>; 2]| {
            list.iter().flatten().find(|(p, _)| *p == pair).map_or(Real::INFINITY, |(_, tl)| t - tl)
        };
        let (since_exit, since_entry) = (since(&self.mem.last_exit), since(&self.mem.last_entry));
        if since_exit >= SLIDE_GAP && since_entry >= BOUNCE_PERIOD {
            return;
        }
        let m = self.set.m;
        let i = pair / m;
        if (0..m).any(|k| k != pair % m && state.active[i * m + k]) {
            return;
        }
        if let Some(l) = self.lambda_at(state, pair) {
            // ds/dt at the entry, from the field just evaluated (u_i does not depend on the switch).
            let (k, l_) = (pair % m, self.set.layout);
            let rel = l_.p(&state.y)[i] - self.sc.obstacles[k].center;
            let sd = (rel / rel.norm()).dot(&l_.p(&self.s.k[6])[i]);
            let chattering = since_exit < SLIDE_GAP || sd.abs() < BOUNCE_SPEED;
            if l > 0.0 && l < 1.0 && chattering {
                self.mem.sliding = Some(pair);
                self.mem.just_toggled = None;
                self.stats.sliding_entries += 1;
            }
        }
    }

    /// After an accepted step of size h ending at t while a pair slides: counts the time, and
    /// ends the sliding when the equivalent control leaves [0, 1] (below 0 the field carries the
    /// robot off the rim: the switch goes off, an exit at t; above 1 it stays on). True if the
    /// sliding ended (the cached derivative is then stale).
    pub(crate) fn check_sliding<O: Observer>(&mut self, state: &mut WorldState, h: Real, t: Real, obs: &mut O) -> bool {
        let Some(pair) = self.mem.sliding else { return false };
        self.stats.sliding_time += h;
        let l = self.lambda_at(state, pair);
        let m = self.set.m;
        let p = self.set.layout.p(&state.y)[pair / m];
        let s = annulus_switch(p, &self.sc.obstacles[pair % m], self.sc.r_safe);
        // Clamped at 0 (1), the sliding field is the switch-off (on) field itself, so leaving
        // late is harmless; leaving early would restart the chatter. A robot leaves once the
        // equivalent control is out of [0, 1] and it has moved LEAVE_DISTANCE off the rim.
        match l {
            Some(l) if l > 1.0 && s < -LEAVE_DISTANCE => {
                self.mem.sliding = None;
                true
            }
            Some(l) if l < 0.0 && s > LEAVE_DISTANCE => {
                self.mem.sliding = None;
                self.toggle(state, pair, t, obs);
                true
            }
            Some(_) => false,
            None => {
                // The mode changed (a policy's input kind): the switch as the position says.
                self.mem.sliding = None;
                if s > 0.0 {
                    self.toggle(state, pair, t, obs);
                }
                true
            }
        }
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
        if y.iter().all(|x| x.is_finite()) {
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
                if self.mem.sliding == Some(pair) {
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
