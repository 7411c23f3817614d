//! Integrators for the switched closed loop, with annulus crossings located.
//!
//! The right-hand side jumps where an agent crosses a safe-annulus boundary
//! (||p_i - c_k|| - R_k = R_safe, eq. (8)). A method that evaluates the switch at every stage
//! converges only at first order across such a jump. Here the switching state is held fixed
//! within a step; when a step ends (or, by its cubic Hermite interpolant, passes) on the other
//! side of a boundary, the crossing time is found by Illinois iteration on real partial steps,
//! the step is cut there and the switch toggled, which restores the method's order.
//! In a sliding / Zeno regime the crossings accumulate; after `max_events` located crossings in
//! one substep (rk4) or env step (dopri5), the rest of it is integrated with the switch
//! evaluated at each stage (first order there, bounded work, counted in `Stats::fallback_steps`).

// Index loops over the flat state read more like the tableau they implement than zips.
#![allow(clippy::needless_range_loop)]

use crate::error::{Error, Result};
use crate::model::avoidance::annulus_switch;
use crate::model::dynamics::{active_from_positions, rhs, AgentInput, Layout};
use crate::scenario::{Method, Scenario};
use crate::{Real, Vec2};

/// One crossing of a safe-annulus boundary.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct Crossing {
    pub time: Real,
    pub agent: usize,
    pub obstacle: usize,
    /// true on entry into the annulus (the term switches on).
    pub entering: bool,
}

/// Receives every accepted point and every crossing, for the metrics.
pub trait Observer {
    /// State at an accepted point (end of a substep, step or partial step).
    fn point(&mut self, t: Real, y: &[Real], active: &[bool]);
    /// A located (or, in the fallback, detected) crossing.
    fn crossing(&mut self, c: Crossing);
}

/// An observer that ignores everything.
pub struct NoObserver;
impl Observer for NoObserver {
    fn point(&mut self, _: Real, _: &[Real], _: &[bool]) {}
    fn crossing(&mut self, _: Crossing) {}
}

/// The mutable state of one env: time, continuous state y, switching state.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct WorldState {
    /// Env steps taken; time is `step * dt` exactly.
    pub step: u64,
    /// Flat state, see [`Layout`].
    pub y: Vec<Real>,
    /// Switching state of eq. (8), `active[i * m + k]`.
    pub active: Vec<bool>,
}

impl WorldState {
    /// The initial state of a scenario (switching state from the positions).
    pub fn initial(sc: &Scenario) -> Self {
        let y = crate::model::dynamics::initial_state(sc);
        let mut active = vec![false; sc.num_agents() * sc.num_obstacles()];
        active_from_positions(sc, &y, &mut active);
        WorldState { step: 0, y, active }
    }
}

/// Work counters.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct Stats {
    pub rhs_evals: u64,
    pub steps: u64,
    pub rejected: u64,
    pub crossings: u64,
    pub fallback_steps: u64,
}

// Dormand-Prince 5(4) tableau (nodes c_i are implicit: the system is autonomous).
const A: [[Real; 6]; 7] = [
    [0.0; 6],
    [1.0 / 5.0, 0.0, 0.0, 0.0, 0.0, 0.0],
    [3.0 / 40.0, 9.0 / 40.0, 0.0, 0.0, 0.0, 0.0],
    [44.0 / 45.0, -56.0 / 15.0, 32.0 / 9.0, 0.0, 0.0, 0.0],
    [19372.0 / 6561.0, -25360.0 / 2187.0, 64448.0 / 6561.0, -212.0 / 729.0, 0.0, 0.0],
    [9017.0 / 3168.0, -355.0 / 33.0, 46732.0 / 5247.0, 49.0 / 176.0, -5103.0 / 18656.0, 0.0],
    [35.0 / 384.0, 0.0, 500.0 / 1113.0, 125.0 / 192.0, -2187.0 / 6784.0, 11.0 / 84.0],
];
const E: [Real; 7] =
    [71.0 / 57600.0, 0.0, -71.0 / 16695.0, 71.0 / 1920.0, -17253.0 / 339200.0, 22.0 / 525.0, -1.0 / 40.0];

/// The integrator's work vectors: stage derivatives, trial states, the stage switching state.
/// Nothing in them outlives a call of `advance` except f0 (see `f0_valid`), so the envs of a
/// batch share one per thread instead of carrying 12 vectors each ([`Integrator::lend_scratch`]).
#[derive(Clone, Debug, Default)]
pub struct Scratch {
    k: [Vec<Real>; 7],
    ytmp: Vec<Real>,
    y1: Vec<Real>,
    yp: Vec<Real>,
    f0: Vec<Real>,
    f1: Vec<Real>,
    stage_active: Vec<bool>,
}

impl Scratch {
    fn sized(len: usize, pairs: usize) -> Self {
        let z = || vec![0.0; len];
        Scratch {
            k: [z(), z(), z(), z(), z(), z(), z()],
            ytmp: z(),
            y1: z(),
            yp: z(),
            f0: z(),
            f1: z(),
            stage_active: vec![false; pairs],
        }
    }

    /// Whether it fits a state of length `len` with `pairs` agent-obstacle pairs.
    pub fn fits(&self, len: usize, pairs: usize) -> bool {
        self.f0.len() == len && self.stage_active.len() == pairs
    }
}

/// Stepper with its scratch buffers; one per env, never serialised.
#[derive(Clone, Debug)]
pub struct Integrator {
    layout: Layout,
    m: usize,
    method: Method,
    substeps: u32,
    dt: Real,
    rtol: Real,
    atol: Real,
    max_events: u32,
    /// Boxed, so that lending it to a batch env swaps a pointer, not 13 vectors.
    s: Box<Scratch>,
    f0_valid: bool,
    h_adapt: Real,
    /// The pair toggled last, until a step passes without a crossing: it gets a hysteresis of
    /// [`HYSTERESIS`] so that rounding right after a near-tangential crossing does not log a
    /// zero-length exit and re-entry.
    just_toggled: Option<usize>,
    /// Work done so far.
    pub stats: Stats,
}

/// Which side of its boundary an agent-obstacle pair must stay on under the current switch:
/// g = s for an inactive pair (crossing when s drops to <= 0), g = -s for an active one.
#[inline]
fn g_of(active: bool, s: Real) -> Real {
    if active {
        -s
    } else {
        s
    }
}

#[inline]
fn hermite(s: Real, h: Real, p0: Vec2, v0: Vec2, p1: Vec2, v1: Vec2) -> Vec2 {
    let s2 = s * s;
    let s3 = s2 * s;
    let h00 = 2.0 * s3 - 3.0 * s2 + 1.0;
    let h10 = s3 - 2.0 * s2 + s;
    let h01 = -2.0 * s3 + 3.0 * s2;
    let h11 = s3 - s2;
    h00 * p0 + (h10 * h) * v0 + h01 * p1 + (h11 * h) * v1
}

const HERMITE_SAMPLES: usize = 8;

/// Hysteresis of the pair just toggled, metres: just above the rounding noise of s at |p| ~ 10.
/// Kept this small on purpose: near a tangential graze a threshold shift e moves the crossing
/// time by e / |ds/dt|, and the graze's impulse on zeta is c_alpha / R_safe times its length.
const HYSTERESIS: Real = 2e-14;

/// Width of the bracket at which a crossing time is accepted, seconds.
const EVENT_TIME_TOL: Real = 1e-12;

impl Integrator {
    /// Scratch sized for the scenario; settings from its `sim` section.
    pub fn new(sc: &Scenario) -> Self {
        let layout = Layout { n: sc.num_agents() };
        let len = layout.len();
        let s = sc.sim();
        Integrator {
            layout,
            m: sc.num_obstacles(),
            method: s.integrator,
            substeps: s.substeps,
            dt: s.dt,
            rtol: s.rtol,
            atol: s.atol,
            max_events: s.max_events,
            s: Box::new(Scratch::sized(len, layout.n * sc.num_obstacles())),
            f0_valid: false,
            h_adapt: s.dt / 4.0,
            just_toggled: None,
            stats: Stats::default(),
        }
    }

    /// Back to the state of a new integrator (work counters, step-size memory), without
    /// reallocating.
    pub fn reset(&mut self) {
        self.f0_valid = false;
        self.h_adapt = self.dt / 4.0;
        self.just_toggled = None;
        self.stats = Stats::default();
    }

    /// Swaps the work vectors with `other` (a thread's scratch, see [`Scratch`]): an env of a
    /// batch keeps none of its own and borrows its thread's for each step. The cached
    /// derivative is dropped, since the vectors now come from elsewhere. `other` is resized
    /// if it does not fit (the first time only, per thread and shape).
    pub fn lend_scratch(&mut self, other: &mut Box<Scratch>) {
        let (len, pairs) = (self.layout.len(), self.layout.n * self.m);
        std::mem::swap(&mut self.s, other);
        if !self.s.fits(len, pairs) {
            *self.s = Scratch::sized(len, pairs);
        }
        self.f0_valid = false;
    }

    /// Hands the work vectors back (after [`Integrator::lend_scratch`]).
    pub fn return_scratch(&mut self, other: &mut Box<Scratch>) {
        std::mem::swap(&mut self.s, other);
        self.f0_valid = false;
    }

    /// Gives up the work vectors (a batch env borrows its thread's instead).
    pub fn drop_scratch(&mut self) {
        *self.s = Scratch::default();
        self.f0_valid = false;
    }

    /// Bytes of the work vectors held.
    pub fn memory_bytes(&self) -> usize {
        let s = &self.s;
        8 * (s.k.iter().map(Vec::capacity).sum::<usize>()
            + s.ytmp.capacity()
            + s.y1.capacity()
            + s.yp.capacity()
            + s.f0.capacity()
            + s.f1.capacity())
            + s.stage_active.capacity()
    }

    /// Whether the integrator holds its own work vectors.
    pub fn has_scratch(&self) -> bool {
        self.s.fits(self.layout.len(), self.layout.n * self.m)
    }

    /// Forget the cached derivative (call when the state or the inputs change from outside).
    pub fn invalidate(&mut self) {
        self.f0_valid = false;
    }

    /// Advances one env step, [step dt, (step + 1) dt], with the inputs held.
    pub fn advance<O: Observer>(
        &mut self,
        sc: &Scenario,
        state: &mut WorldState,
        inputs: &[AgentInput],
        obs: &mut O,
    ) -> Result<()> {
        let t0 = state.step as Real * self.dt;
        let t1 = (state.step + 1) as Real * self.dt;
        if !self.f0_valid {
            self.eval_f0(sc, &state.y, &state.active, inputs);
        }
        match self.method {
            Method::Rk4 => {
                let h = self.dt / self.substeps as Real;
                for j in 0..self.substeps {
                    let ta = t0 + j as Real * h;
                    let tb = if j + 1 == self.substeps { t1 } else { t0 + (j + 1) as Real * h };
                    self.rk4_segment(sc, state, inputs, ta, tb, t1, obs)?;
                }
            }
            Method::Dopri5 => self.dopri_segment(sc, state, inputs, t0, t1, obs)?,
        }
        state.step += 1;
        Ok(())
    }

    fn eval_f0(&mut self, sc: &Scenario, y: &[Real], active: &[bool], inputs: &[AgentInput]) {
        self.stats.rhs_evals += 1;
        rhs(sc, y, active, inputs, &mut self.s.f0);
        self.f0_valid = true;
    }

    /// One classic RK4 step of size h from y0 (derivative f0) with the switch held: writes `out`.
    #[allow(clippy::too_many_arguments)]
    fn rk4_step(
        sc: &Scenario,
        stats: &mut Stats,
        k: &mut [Vec<Real>; 7],
        ytmp: &mut [Real],
        y0: &[Real],
        f0: &[Real],
        h: Real,
        active: &[bool],
        inputs: &[AgentInput],
        out: &mut [Real],
    ) {
        let [k2, k3, k4, ..] = k;
        for i in 0..y0.len() {
            ytmp[i] = y0[i] + 0.5 * h * f0[i];
        }
        rhs(sc, ytmp, active, inputs, k2);
        for i in 0..y0.len() {
            ytmp[i] = y0[i] + 0.5 * h * k2[i];
        }
        rhs(sc, ytmp, active, inputs, k3);
        for i in 0..y0.len() {
            ytmp[i] = y0[i] + h * k3[i];
        }
        rhs(sc, ytmp, active, inputs, k4);
        for i in 0..y0.len() {
            out[i] = y0[i] + h / 6.0 * (f0[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
        }
        stats.rhs_evals += 3;
    }

    /// One Dormand-Prince step of size h from y0 with the switch held: writes `out`, returns the
    /// scaled error norm (<= 1 accepts).
    #[allow(clippy::too_many_arguments)]
    fn dopri_step(
        &mut self,
        sc: &Scenario,
        y0: &[Real],
        h: Real,
        active: &[bool],
        inputs: &[AgentInput],
        to_y1: bool,
        want_err: bool,
    ) -> Real {
        let len = y0.len();
        self.s.k[0].copy_from_slice(&self.s.f0);
        for s in 1..6 {
            for i in 0..len {
                let mut acc = 0.0;
                for (j, a) in A[s].iter().enumerate().take(s) {
                    acc += a * self.s.k[j][i];
                }
                self.s.ytmp[i] = y0[i] + h * acc;
            }
            let (_, tail) = self.s.k.split_at_mut(s);
            rhs(sc, &self.s.ytmp, active, inputs, &mut tail[0]);
        }
        self.stats.rhs_evals += 5;
        let out = if to_y1 { &mut self.s.y1 } else { &mut self.s.yp };
        for i in 0..len {
            let mut acc = 0.0;
            for j in 0..6 {
                acc += A[6][j] * self.s.k[j][i];
            }
            out[i] = y0[i] + h * acc;
        }
        if !want_err {
            return 0.0;
        }
        // k7 = f(y1) (first same as last).
        rhs(sc, &self.s.y1, active, inputs, &mut self.s.f1);
        self.stats.rhs_evals += 1;
        let mut sum = 0.0;
        for i in 0..len {
            let mut e = 0.0;
            for j in 0..6 {
                e += E[j] * self.s.k[j][i];
            }
            e += E[6] * self.s.f1[i];
            let sc_i = self.atol + self.rtol * y0[i].abs().max(self.s.y1[i].abs());
            let r = h * e / sc_i;
            sum += r * r;
        }
        (sum / len as Real).sqrt()
    }

    /// Partial step of size theta from y0 with the current method, into `yp`.
    fn partial(&mut self, sc: &Scenario, y0: &[Real], theta: Real, active: &[bool], inputs: &[AgentInput]) {
        match self.method {
            Method::Rk4 => {
                Self::rk4_step(
                    sc,
                    &mut self.stats,
                    &mut self.s.k,
                    &mut self.s.ytmp,
                    y0,
                    &self.s.f0,
                    theta,
                    active,
                    inputs,
                    &mut self.s.yp,
                );
            }
            Method::Dopri5 => {
                self.dopri_step(sc, y0, theta, active, inputs, false, false);
            }
        }
    }

    /// The earliest crossing between y0 (derivative f0) and y1 (derivative f1) over a step h:
    /// (pair index, bracket [a, b] in step time), or `Some((pair, 0, 0))` for a pair already on
    /// the wrong side at the start.
    fn find_crossing(
        &self,
        sc: &Scenario,
        y0: &[Real],
        y1: &[Real],
        h: Real,
        active: &[bool],
    ) -> Option<(usize, Real, Real)> {
        if self.m == 0 {
            return None;
        }
        let l = self.layout;
        let (p0s, p1s) = (l.p(y0), l.p(y1));
        let (v0s, v1s) = (l.p(&self.s.f0), l.p(&self.s.f1));
        let mut best: Option<(usize, Real, Real, Real)> = None; // pair, a, b, estimate
        for i in 0..l.n {
            let (p0, p1, v0, v1) = (p0s[i], p1s[i], v0s[i], v1s[i]);
            // Bound on how far the Hermite cubic strays from p0 over the step.
            let reach = (p1 - p0).norm() + 4.0 / 27.0 * h * (v0.norm() + v1.norm());
            for (k, o) in sc.obstacles.iter().enumerate() {
                let pair = i * self.m + k;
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
        if self.just_toggled == Some(pair) {
            HYSTERESIS
        } else {
            0.0
        }
    }

    fn g_pair(&self, sc: &Scenario, y: &[Real], pair: usize, active: &[bool]) -> Real {
        let (i, k) = (pair / self.m, pair % self.m);
        let p = self.layout.p(y)[i];
        g_of(active[pair], annulus_switch(p, &sc.obstacles[k], sc.r_safe)) + self.margin(pair)
    }

    /// Illinois iteration for the crossing time of `pair` on real partial steps; leaves the
    /// state just past the boundary in `yp` and returns the step time and whether the boundary
    /// was really crossed (false: `yp` is a plain partial step, no toggle).
    #[allow(clippy::too_many_arguments)]
    fn locate(
        &mut self,
        sc: &Scenario,
        y0: &[Real],
        h: Real,
        pair: usize,
        bracket: (Real, Real),
        active: &[bool],
        inputs: &[AgentInput],
    ) -> (Real, bool) {
        let g0 = self.g_pair(sc, y0, pair, active);
        let g1 = self.g_pair(sc, &self.s.y1, pair, active);
        let eval = |this: &mut Self, th: Real| {
            this.partial(sc, y0, th, active, inputs);
            this.g_pair(sc, &this.s.yp, pair, active)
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
                self.partial(sc, y0, th, active, inputs);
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
        self.partial(sc, y0, b, active, inputs);
        (b, true)
    }

    /// Cuts the current step at the crossing of `pair` (or at once for a pair already on the
    /// wrong side, `bracket.1 == 0`): moves the state there, returns (time taken, crossed).
    fn cut(
        &mut self,
        sc: &Scenario,
        state: &mut WorldState,
        h: Real,
        pair: usize,
        bracket: (Real, Real),
        inputs: &[AgentInput],
    ) -> (Real, bool) {
        if bracket.1 == 0.0 {
            return (0.0, true);
        }
        let y0 = std::mem::take(&mut state.y);
        let active = std::mem::take(&mut state.active);
        let r = self.locate(sc, &y0, h, pair, bracket, &active, inputs);
        state.y = y0;
        state.active = active;
        std::mem::swap(&mut state.y, &mut self.s.yp);
        r
    }

    fn toggle<O: Observer>(&mut self, state: &mut WorldState, pair: usize, t: Real, obs: &mut O) {
        state.active[pair] = !state.active[pair];
        self.just_toggled = Some(pair);
        self.stats.crossings += 1;
        obs.crossing(Crossing { time: t, agent: pair / self.m, obstacle: pair % self.m, entering: state.active[pair] });
    }

    /// After a fallback step: set the switch from the positions, reporting each change at t.
    fn resync<O: Observer>(&mut self, sc: &Scenario, state: &mut WorldState, t: Real, obs: &mut O) {
        active_from_positions(sc, &state.y, &mut self.s.stage_active);
        for pair in 0..state.active.len() {
            if self.s.stage_active[pair] != state.active[pair] {
                self.toggle(state, pair, t, obs);
            }
        }
    }

    /// RK4 with the switch evaluated at every stage (the bounded-work fallback).
    fn rk4_switching(&mut self, sc: &Scenario, y: &mut [Real], h: Real, inputs: &[AgentInput]) {
        let len = y.len();
        let mut sa = std::mem::take(&mut self.s.stage_active);
        active_from_positions(sc, y, &mut sa);
        rhs(sc, y, &sa, inputs, &mut self.s.k[0]);
        for s in 1..4 {
            let c = if s == 3 { 1.0 } else { 0.5 };
            for i in 0..len {
                self.s.ytmp[i] = y[i] + c * h * self.s.k[s - 1][i];
            }
            active_from_positions(sc, &self.s.ytmp, &mut sa);
            let (_, tail) = self.s.k.split_at_mut(s);
            rhs(sc, &self.s.ytmp, &sa, inputs, &mut tail[0]);
        }
        for i in 0..len {
            y[i] += h / 6.0 * (self.s.k[0][i] + 2.0 * self.s.k[1][i] + 2.0 * self.s.k[2][i] + self.s.k[3][i]);
        }
        self.s.stage_active = sa;
        self.stats.rhs_evals += 4;
        self.stats.fallback_steps += 1;
    }

    fn check_finite(y: &[Real], t: Real) -> Result<()> {
        if y.iter().all(|x| x.is_finite()) {
            Ok(())
        } else {
            Err(Error::Diverged { time: t, message: "the state became non-finite".into() })
        }
    }

    /// Conservative test, before f(y1) is known, of whether any pair may cross in the step:
    /// the RK4 stages bound the speed over the step by twice their largest value (a bound
    /// that holds by a wide margin for steps that resolve the dynamics); a sign change at the
    /// step's end is always caught.
    fn near_boundary(&self, sc: &Scenario, y0: &[Real], y1: &[Real], h: Real, active: &[bool]) -> bool {
        if self.m == 0 {
            return false;
        }
        let l = self.layout;
        let (p0s, p1s) = (l.p(y0), l.p(y1));
        let (v0s, v2s, v3s, v4s) = (l.p(&self.s.f0), l.p(&self.s.k[0]), l.p(&self.s.k[1]), l.p(&self.s.k[2]));
        for i in 0..l.n {
            let vmax = v0s[i].norm().max(v2s[i].norm()).max(v3s[i].norm()).max(v4s[i].norm());
            let reach = (p1s[i] - p0s[i]).norm() + 4.0 / 27.0 * h * 3.0 * vmax;
            for (k, o) in sc.obstacles.iter().enumerate() {
                let pair = i * self.m + k;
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

    /// Integrates [ta, tb] with RK4, locating crossings; `t_env_end` is the env step's end.
    #[allow(clippy::too_many_arguments)]
    fn rk4_segment<O: Observer>(
        &mut self,
        sc: &Scenario,
        state: &mut WorldState,
        inputs: &[AgentInput],
        ta: Real,
        tb: Real,
        t_env_end: Real,
        obs: &mut O,
    ) -> Result<()> {
        let mut t = ta;
        let mut events = 0;
        loop {
            let h = tb - t;
            if h <= 0.0 {
                break;
            }
            if !self.f0_valid {
                self.eval_f0(sc, &state.y, &state.active, inputs);
            }
            Self::rk4_step(
                sc,
                &mut self.stats,
                &mut self.s.k,
                &mut self.s.ytmp,
                &state.y,
                &self.s.f0,
                h,
                &state.active,
                inputs,
                &mut self.s.y1,
            );
            self.stats.steps += 1;
            // f(y1) is needed for the crossing check only near a boundary, and as the next f0
            // only within an env step (the inputs change between env steps).
            let last = tb >= t_env_end;
            let need_f1 = !last || self.near_boundary(sc, &state.y, &self.s.y1, h, &state.active);
            if need_f1 {
                rhs(sc, &self.s.y1, &state.active, inputs, &mut self.s.f1);
                self.stats.rhs_evals += 1;
            }
            let found = if need_f1 { self.find_crossing(sc, &state.y, &self.s.y1, h, &state.active) } else { None };
            match found {
                None => {
                    std::mem::swap(&mut state.y, &mut self.s.y1);
                    if need_f1 {
                        std::mem::swap(&mut self.s.f0, &mut self.s.f1);
                    } else {
                        self.f0_valid = false;
                    }
                    self.just_toggled = None;
                    t = tb;
                    Self::check_finite(&state.y, t)?;
                    obs.point(t, &state.y, &state.active);
                    break;
                }
                Some(_) if events >= self.max_events => {
                    let mut y = std::mem::take(&mut state.y);
                    self.rk4_switching(sc, &mut y, h, inputs);
                    state.y = y;
                    t = tb;
                    Self::check_finite(&state.y, t)?;
                    self.resync(sc, state, t, obs);
                    self.f0_valid = false;
                    obs.point(t, &state.y, &state.active);
                    break;
                }
                Some((pair, a, b)) => {
                    let (theta, crossed) = self.cut(sc, state, h, pair, (a, b), inputs);
                    t = if theta >= h { tb } else { t + theta };
                    Self::check_finite(&state.y, t)?;
                    if crossed {
                        self.toggle(state, pair, t, obs);
                    }
                    self.f0_valid = false;
                    obs.point(t, &state.y, &state.active);
                    events += 1;
                }
            }
        }
        Ok(())
    }

    /// Integrates [ta, tb] with error-controlled Dormand-Prince, locating crossings.
    fn dopri_segment<O: Observer>(
        &mut self,
        sc: &Scenario,
        state: &mut WorldState,
        inputs: &[AgentInput],
        ta: Real,
        tb: Real,
        obs: &mut O,
    ) -> Result<()> {
        let mut t = ta;
        let mut events = 0;
        while t < tb {
            if !self.f0_valid {
                self.eval_f0(sc, &state.y, &state.active, inputs);
            }
            let rest = tb - t;
            if events >= self.max_events {
                // Bounded work: the rest of the env step with the switch at every stage.
                let nsub = (rest / 1e-4).ceil().max(1.0) as usize;
                let hs = rest / nsub as Real;
                let mut y = std::mem::take(&mut state.y);
                for j in 0..nsub {
                    self.rk4_switching(sc, &mut y, hs, inputs);
                    let tj = if j + 1 == nsub { tb } else { t + (j + 1) as Real * hs };
                    Self::check_finite(&y, tj)?;
                    state.y = y;
                    self.resync(sc, state, tj, obs);
                    obs.point(tj, &state.y, &state.active);
                    y = std::mem::take(&mut state.y);
                }
                state.y = y;
                self.f0_valid = false;
                break;
            }
            let mut h = self.h_adapt.min(rest);
            // Avoid a sliver step at the end of the env step.
            if rest - h < 1e-3 * h {
                h = rest;
            }
            if h <= 1e-13 * (1.0 + t.abs()) && h < rest {
                return Err(Error::Diverged { time: t, message: format!("step size underflow (h = {h:e})") });
            }
            let y0 = std::mem::take(&mut state.y);
            let active = std::mem::take(&mut state.active);
            let err = self.dopri_step(sc, &y0, h, &active, inputs, true, true);
            state.y = y0;
            state.active = active;
            if !err.is_finite() || err > 1.0 {
                self.stats.rejected += 1;
                let f = if err.is_finite() { (0.9 * err.powf(-0.2)).max(0.2) } else { 0.2 };
                self.h_adapt = h * f;
                continue;
            }
            self.stats.steps += 1;
            let found = self.find_crossing(sc, &state.y, &self.s.y1, h, &state.active);
            let grow = if err > 0.0 { (0.9 * err.powf(-0.2)).clamp(0.2, 5.0) } else { 5.0 };
            match found {
                None => {
                    std::mem::swap(&mut state.y, &mut self.s.y1);
                    std::mem::swap(&mut self.s.f0, &mut self.s.f1);
                    self.just_toggled = None;
                    t = if h == rest { tb } else { t + h };
                    if h < rest || grow < 1.0 {
                        self.h_adapt = h * grow;
                    }
                    Self::check_finite(&state.y, t)?;
                    obs.point(t, &state.y, &state.active);
                }
                Some((pair, a, b)) => {
                    let (theta, crossed) = self.cut(sc, state, h, pair, (a, b), inputs);
                    t = if theta >= rest { tb } else { t + theta };
                    Self::check_finite(&state.y, t)?;
                    if crossed {
                        self.toggle(state, pair, t, obs);
                    }
                    self.f0_valid = false;
                    obs.point(t, &state.y, &state.active);
                    events += 1;
                }
            }
        }
        Ok(())
    }
}
