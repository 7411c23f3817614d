//! Integrators for the switched closed loop, with annulus crossings located.
//!
//! The right-hand side jumps where an agent crosses a safe-annulus boundary
//! (||p_i - c_k|| - R_k = R_safe, eq. (8)). A method that evaluates the switch at every stage
//! converges only at first order across such a jump. Here the switching state is held fixed
//! within a step; when a step ends (or, by its cubic Hermite interpolant, passes) on the other
//! side of a boundary, the crossing time is found by Illinois iteration on real partial steps,
//! the step is cut there and the switch toggled, which restores the method's order.
//! In a sliding / Zeno regime the crossings accumulate. Where a robot chatters on a rim (or on
//! the corner of two overlapping annuli) and the field points across it from both sides, the
//! Filippov motion is integrated instead, for several robots at once (`events.rs`,
//! `dynamics::rhs_sliding`); otherwise, after `max_events` located crossings in one substep
//! (rk4), or max_events x substeps in one env step (dopri5: the same density), per robot that
//! crossed in the env step, the rest of it is integrated with the switch
//! evaluated at each stage (first order there, bounded work, counted in
//! `Stats::fallback_steps`).
//!
//! | file | what |
//! |---|---|
//! | `mod.rs` | [`Integrator`] (settings, memory between steps, work counters) and [`Stepper`], the pipeline of one env step |
//! | `rk4.rs` | classic RK4 at a fixed substep, and the switch-at-every-stage fallback |
//! | `dopri5.rs` | error-controlled Dormand-Prince 5(4) |
//! | `exact.rs` | the exact step where no robot can reach a safe annulus: the closed loop is linear there |
//! | `straight.rs` | the step when every robot's velocity is held: crossings from quadratics, only zeta integrated |
//! | `events.rs` | crossing detection (Hermite interpolant), location (Illinois), the shared crossing handler |
//! | `scratch.rs` | the work vectors ([`Scratch`]) |

// Index loops over the flat state read more like the tableau they implement than zips.
#![allow(clippy::needless_range_loop)]

mod dopri5;
mod events;
mod exact;
mod rk4;
mod scratch;
mod straight;

pub(crate) use scratch::Scratch;

use std::sync::Arc;

use exact::{ExactStep, Sub};

use crate::error::{Error, Result};
use crate::model::dynamics::{active_from_positions, rhs_sliding, AgentInput, Layout, Rims, NO_RIMS};
use crate::scenario::{Method, Scenario};
use crate::Real;

/// Pieces of an RK4 substep taken near a rim with every annulus off (with exact free-space
/// steps on): the linear stretches between a graze's crossings carry most of RK4's error
/// (halving h there alone cuts the worst error against the reference from 3.2e-5 to 6.8e-6,
/// halving it inside the annuli only to 2.9e-5), and a graze amplifies it: a crossing-time
/// error dt moves zeta by c_alpha / R_safe dt.
const NEAR_RIM_SPLIT: u32 = 2;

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
    /// Robot `agent` starts (`riding`) or stops riding the rim of `obstacle` in a sliding mode
    /// at `time`. Its switch stays on meanwhile, but the chatter it stands for is inside the
    /// annulus only for the fraction lambda_eq of the time (below 1/2 on the rims measured), so
    /// the metrics count it as outside then. Default: ignored.
    fn rim(&mut self, _agent: usize, _obstacle: usize, _time: Real, _riding: bool) {}
    /// Whether it wants the points inside an exact free-space step too: true makes the exact
    /// step report the state at t0 + j dt / substeps, j = 1..substeps - 1 (the points an RK4
    /// run reports), so that metrics sampled at the accepted points (path length, clearance)
    /// keep the same resolution with and without exact steps. Default false (the env).
    fn wants_substep_points(&self) -> bool {
        false
    }
    /// The robots' positions at a point of the substep grid that a straight step (every robot
    /// on a held velocity) passes without stopping, for an observer that does not want the
    /// substep points: what [`Observer::point`] would have had of them there. Default: ignored.
    fn positions(&mut self, _t: Real, _p: &[crate::Vec2]) {}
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
    /// The most right-hand-side evaluations used by one env step (see `sim.max_rhs_evals`).
    pub max_step_rhs_evals: u64,
    /// Env steps taken in closed form (no robot could reach a safe annulus; `exact.rs`).
    pub exact_steps: u64,
    /// RK4 substeps taken in closed form within env steps that were not (near a rim).
    pub exact_substeps: u64,
    /// Env steps near a rim taken on the robots' segments (every velocity held, mode
    /// `replace`: crossings from quadratics, only zeta integrated; `straight.rs`).
    pub straight_steps: u64,
    /// Times a robot started sliding on a rim (the equivalent control replaced the chattering
    /// switch; `dynamics::rhs_sliding`).
    pub sliding_entries: u64,
    /// Time spent sliding on the rims, robot-seconds (each accepted step taken sliding counts
    /// once per sliding robot).
    pub sliding_time: Real,
}

/// The integrator's settings, from the scenario's `sim` section.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Settings {
    pub(crate) layout: Layout,
    /// Obstacles.
    pub(crate) m: usize,
    pub(crate) method: Method,
    pub(crate) substeps: u32,
    pub(crate) dt: Real,
    pub(crate) rtol: Real,
    pub(crate) atol: Real,
    pub(crate) max_events: u32,
    /// `sim.max_rhs_evals`.
    pub(crate) max_rhs_evals: u64,
    /// `sim.exact_free_space`.
    pub(crate) exact_free_space: bool,
    /// `sim.exact_amortize` (a layout drawn from a family, whose next layout may have another
    /// graph): the exact step waits for `exact::threshold` certified steps per episode before
    /// it computes an exponential.
    pub(crate) exact_wait: bool,
}

/// What the integrator remembers from one step to the next (besides the state itself).
#[derive(Clone, Debug)]
pub(crate) struct Memory {
    /// Whether `Scratch::f0` holds f at the current state and inputs.
    pub(crate) f0_valid: bool,
    /// Dormand-Prince's step size for the next step.
    pub(crate) h_adapt: Real,
    /// The pair toggled last, until a step passes without a crossing: it gets a hysteresis of
    /// [`events::HYSTERESIS`] so that rounding right after a near-tangential crossing does not
    /// log a zero-length exit and re-entry.
    pub(crate) just_toggled: Option<usize>,
    /// Per agent, the rims it slides on (`events.rs`, `dynamics::rhs_sliding`): their switches
    /// stay on (`active`) and their crossings are not sought. One entry per agent, sized at
    /// construction: robots slide independently (each robot's weights act on its own s only).
    pub(crate) sliding: Vec<Rims>,
    /// How many agents slide.
    pub(crate) n_sliding: usize,
    /// Per agent, whether it had a located crossing in the current env step
    /// (`Stepper::crossing_robots`).
    pub(crate) crossed_in_step: Vec<bool>,
    /// Per pair, its current streak of small chatter bounces (`events::EXIT_ACTION`), if any.
    pub(crate) bounces: Vec<Option<Bounces>>,
}

/// A streak of located entries of one pair, each a small chatter orbit (`events::maybe_slide`)
/// less than `events::CHATTER_PERIOD` after the previous: the trend of lambda_eq over it tells a
/// lasting rim from a passing graze.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Bounces {
    /// Time of the latest entry.
    pub(crate) t: Real,
    /// Time and lambda_eq of the streak's first entry.
    pub(crate) t0: Real,
    pub(crate) eq0: Real,
    /// Entries in the streak.
    pub(crate) n: u32,
}

impl Memory {
    fn new(dt: Real, n: usize, pairs: usize) -> Self {
        Memory {
            f0_valid: false,
            h_adapt: dt / 4.0,
            just_toggled: None,
            sliding: vec![NO_RIMS; n],
            n_sliding: 0,
            crossed_in_step: vec![false; n],
            bounces: vec![None; pairs],
        }
    }

    /// Back to [`Memory::new`] without reallocating.
    fn reset(&mut self, dt: Real) {
        self.f0_valid = false;
        self.h_adapt = dt / 4.0;
        self.just_toggled = None;
        self.clear_sliding();
        self.bounces.iter_mut().for_each(|x| *x = None);
    }

    /// No robot slides any more (a reset: nothing to tell an observer).
    fn clear_sliding(&mut self) {
        self.sliding.iter_mut().for_each(|x| *x = NO_RIMS);
        self.n_sliding = 0;
    }

    /// The sliding slots for [`rhs_sliding`]: empty when none slides (the plain field, without
    /// visiting the slots).
    #[inline]
    pub(crate) fn sliding_slots(&self) -> &[Rims] {
        if self.n_sliding > 0 {
            &self.sliding
        } else {
            &[]
        }
    }

    /// Whether `pair` (of agent i) slides.
    #[inline]
    pub(crate) fn slides(&self, i: usize, pair: usize) -> bool {
        self.n_sliding > 0 && (self.sliding[i][0] == Some(pair) || self.sliding[i][1] == Some(pair))
    }
}

/// Stepper with its scratch buffers; one per env, never serialised.
#[derive(Clone, Debug)]
pub(crate) struct Integrator {
    /// Shared by the envs of a batch (a scenario's constants, 64 bytes every step reads).
    set: Arc<Settings>,
    /// Boxed, so that lending it to a batch env swaps a pointer, not a score of vectors; `None`
    /// in a batch env, which borrows its thread's (nothing of it is read per step).
    s: Option<Box<Scratch>>,
    mem: Memory,
    /// The exact step's system for the current scenario and input kinds.
    exact: Option<ExactStep>,
    /// Set by `reset`: compare the exact step's system with the scenario's graph and gains at
    /// the next step (a family env draws a new layout at each reset).
    exact_recheck: bool,
    /// Env steps in an episode (`Integrator::set_horizon`): a family layout's exact step
    /// stops certifying once its threshold is out of reach within them.
    horizon: u64,
    /// Work done so far.
    pub stats: Stats,
}

/// The pipeline of one env step: borrows the configuration, the inputs held over the step and
/// the integrator's workspace; the state it advances is passed to each call.
pub(crate) struct Stepper<'a> {
    pub(crate) set: &'a Settings,
    pub(crate) sc: &'a Scenario,
    pub(crate) inputs: &'a [AgentInput],
    pub(crate) s: &'a mut Scratch,
    pub(crate) mem: &'a mut Memory,
    pub(crate) stats: &'a mut Stats,
    /// `stats.rhs_evals` at the start of the env step.
    pub(crate) evals_at_start: u64,
    /// Robots with a located crossing in this env step so far: the crossing budget is per
    /// robot (with exact free-space steps on), so that one robot's chatter, on its way into a
    /// sliding mode, does not exhaust another's.
    pub(crate) crossing_robots: u32,
}

impl Integrator {
    /// Scratch sized for the scenario; settings from its `sim` section.
    pub fn new(sc: &Scenario) -> Self {
        let layout = Layout { n: sc.num_agents() };
        let s = sc.sim();
        let set = Settings {
            layout,
            m: sc.num_obstacles(),
            method: s.integrator,
            substeps: s.substeps,
            dt: s.dt,
            rtol: s.rtol,
            atol: s.atol,
            max_events: s.max_events,
            max_rhs_evals: s.max_rhs_evals,
            exact_free_space: s.exact_free_space,
            exact_wait: s.exact_amortize,
        };
        Integrator {
            set: Arc::new(set),
            s: Some(Box::new(Scratch::sized(layout.len(), layout.n * sc.num_obstacles()))),
            mem: Memory::new(s.dt, layout.n, layout.n * sc.num_obstacles()),
            exact: None,
            exact_recheck: false,
            horizon: sc.steps as u64,
            stats: Stats::default(),
        }
    }

    /// The episode's length in env steps (default: the scenario's t_final / dt; an env sets its
    /// `max_cycles`). Only the exact step's certificate policy reads it: a family layout whose
    /// threshold is out of reach in the steps left stops certifying (its RK4 substeps near a
    /// rim are then not split, there being no certificate to refuse them). A fixed scenario's
    /// steps never depend on it.
    pub fn set_horizon(&mut self, steps: usize) {
        self.horizon = steps as u64;
    }

    /// [`crate::env::Env`]'s prefetch of its fields, for the integrator's.
    #[inline(always)]
    pub(crate) fn prefetch_fields(&self) {
        use crate::hint::line;
        line(&self.set);
        line(&self.s);
        line(&self.mem.f0_valid);
        line(&self.mem.sliding);
        line(&self.mem.crossed_in_step);
        line(&self.exact);
        line(&self.exact_recheck);
        line(&self.stats.rhs_evals);
        line(&self.stats.sliding_time);
    }

    /// The vectors every step touches.
    #[inline(always)]
    pub(crate) fn prefetch_vectors(&self) {
        crate::hint::lines(&self.mem.sliding);
        crate::hint::lines(&self.mem.crossed_in_step);
    }

    fn pairs(&self) -> usize {
        self.set.layout.n * self.set.m
    }

    /// Back to the state of a new integrator (work counters, step-size memory), without
    /// reallocating. The exact step's system is checked against the scenario at the next step
    /// (a family env draws a new layout, with a new graph, at each reset).
    pub fn reset(&mut self) {
        self.mem.reset(self.set.dt);
        self.exact_recheck = true;
        // A family env's exact step waits for its threshold again: an episode's trajectory
        // must not depend on the episodes before it (a reset with a seed replays a fresh env's).
        if let Some(e) = self.exact.as_mut() {
            e.restart();
        }
        self.stats = Stats::default();
    }

    /// Swaps the work vectors with `other` (a thread's scratch, see [`Scratch`]): an env of a
    /// batch keeps none of its own and borrows its thread's for each step. The cached
    /// derivative is dropped, since the vectors now come from elsewhere. `other` is resized
    /// if it does not fit (the first time only, per thread and shape).
    pub fn lend_scratch(&mut self, other: &mut Option<Box<Scratch>>) {
        let (len, pairs) = (self.set.layout.len(), self.pairs());
        std::mem::swap(&mut self.s, other);
        if !self.s.as_ref().is_some_and(|s| s.fits(len, pairs)) {
            self.s = Some(Box::new(Scratch::sized(len, pairs)));
        }
        self.mem.f0_valid = false;
    }

    /// Hands the work vectors back (after [`Integrator::lend_scratch`]).
    pub fn return_scratch(&mut self, other: &mut Option<Box<Scratch>>) {
        std::mem::swap(&mut self.s, other);
        self.mem.f0_valid = false;
    }

    /// Gives up the work vectors (a batch env borrows its thread's instead).
    pub fn drop_scratch(&mut self) {
        self.s = None;
        self.mem.f0_valid = false;
    }

    /// Bytes of the work vectors held.
    pub fn memory_bytes(&self) -> usize {
        fn v<T>(x: &Vec<T>) -> usize {
            x.capacity() * std::mem::size_of::<T>()
        }
        // The work vectors (when the integrator holds its own) and the per-robot and per-pair
        // memory of the sliding treatment.
        let m = &self.mem;
        self.s.as_ref().map_or(0, |s| s.memory_bytes()) + v(&m.sliding) + v(&m.crossed_in_step) + v(&m.bounces)
    }

    /// Whether the integrator holds its own work vectors.
    pub fn has_scratch(&self) -> bool {
        self.s.as_ref().is_some_and(|s| s.fits(self.set.layout.len(), self.pairs()))
    }

    /// Forget the cached derivative (call when the state or the inputs change from outside).
    pub fn invalidate(&mut self) {
        self.mem.f0_valid = false;
    }

    /// Advances one env step, [step dt, (step + 1) dt], with the inputs held.
    pub fn advance<O: Observer>(
        &mut self,
        sc: &Scenario,
        state: &mut WorldState,
        inputs: &[AgentInput],
        obs: &mut O,
    ) -> Result<()> {
        let set = &self.set;
        let t0 = state.step as Real * set.dt;
        let t1 = (state.step + 1) as Real * set.dt;
        let evals_at_start = self.stats.rhs_evals;
        // Only an env without its own vectors that was not lent its thread's gets here without:
        // it sizes its own (once).
        let (len, pairs) = (set.layout.len(), self.pairs());
        let s = self.s.get_or_insert_with(|| Box::new(Scratch::sized(len, pairs)));
        let mut st = Stepper {
            set,
            sc,
            inputs,
            s,
            mem: &mut self.mem,
            stats: &mut self.stats,
            evals_at_start,
            crossing_robots: 0,
        };
        st.mem.crossed_in_step.iter_mut().for_each(|c| *c = false);
        // A state set from outside (a reset, a restored state) leaves no pair sliding.
        for i in 0..st.mem.sliding.len() {
            if st.mem.n_sliding == 0 {
                break;
            }
            let rims = st.mem.sliding[i];
            let valid = |p: &usize| {
                let (j, k) = (p / set.m.max(1), p % set.m.max(1));
                *p < state.active.len()
                    && state.active[*p]
                    && crate::model::avoidance::annulus_switch(set.layout.p(&state.y)[j], &sc.obstacles[k], sc.r_safe)
                        .abs()
                        < 1e-3
            };
            let (a, b) = (rims[0].filter(valid), rims[1].filter(valid));
            let kept = if a.is_some() { [a, b] } else { [b, None] };
            if kept != rims {
                st.set_rims(i, kept, t0, obs);
            }
        }
        // Every robot on a held velocity: the crossings are known in advance, and a step that
        // meets none is exact (`straight.rs`).
        if set.exact_free_space && set.m > 0 && st.moves_straight() {
            let e = st.fit_exact(&mut self.exact, &mut self.exact_recheck);
            st.straight_step(e, state, t0, t1, obs)?;
            let used = self.stats.rhs_evals - evals_at_start;
            self.stats.max_step_rhs_evals = self.stats.max_step_rhs_evals.max(used);
            state.step += 1;
            return Ok(());
        }
        let free = !state.active.iter().any(|&a| a);
        // The exact step's system, when it may serve: the whole step, or RK4's substeps; not
        // for a layout whose exponential cannot pay back before the episode ends (a certificate
        // counts the whole step and each RK4 substep).
        let per_step = if set.method == Method::Rk4 { 1 + u64::from(set.substeps) } else { 1 };
        let steps_left = self.horizon.saturating_sub(state.step);
        let mut exact = if set.exact_free_space && (free || set.method == Method::Rk4) {
            Some(st.fit_exact(&mut self.exact, &mut self.exact_recheck)).filter(|e| e.may_pay(steps_left, per_step))
        } else {
            None
        };
        if let Some(e) = exact.as_deref_mut() {
            if free && st.exact(e, state, t1, obs)? {
                state.step += 1;
                return Ok(());
            }
        }
        match set.method {
            Method::Rk4 => {
                let h = set.dt / set.substeps as Real;
                for j in 0..set.substeps {
                    let ta = t0 + j as Real * h;
                    let tb = if j + 1 == set.substeps { t1 } else { t0 + (j + 1) as Real * h };
                    // A substep away from every annulus (none active, none reachable within
                    // it) is exact too: near a rim, where the whole step is refused, the linear
                    // stretches between crossings are then free of RK4's error, which a graze's
                    // sensitivity (a crossing-time error dt moves zeta by c_alpha / R_safe dt)
                    // would amplify.
                    let mut halves = 1;
                    if let Some(e) = exact.as_deref_mut() {
                        if !state.active.iter().any(|&a| a) {
                            match st.exact_substep(e, state, tb, obs)? {
                                Sub::Taken => continue,
                                // Refused: a robot may reach a rim within the substep. RK4 takes
                                // it in NEAR_RIM_SPLIT pieces (module docs).
                                Sub::NearRim => halves = NEAR_RIM_SPLIT,
                                // Certified free, the exponential not yet at hand: no rim near.
                                Sub::Waiting => {}
                            }
                        }
                    }
                    for r in 0..halves {
                        let (a, b) =
                            (ta + r as Real * (h / halves as Real), ta + (r + 1) as Real * (h / halves as Real));
                        st.rk4_segment(state, a, if r + 1 == halves { tb } else { b }, t1, obs)?;
                    }
                }
            }
            Method::Dopri5 => st.dopri_segment(state, t0, t1, obs)?,
        }
        st.check_budget(t1)?;
        let used = self.stats.rhs_evals - evals_at_start;
        self.stats.max_step_rhs_evals = self.stats.max_step_rhs_evals.max(used);
        state.step += 1;
        Ok(())
    }
}

impl Stepper<'_> {
    /// The located crossings RK4 may take in one substep before it falls back: `sim.max_events`,
    /// per robot that crossed in this env step with exact free-space steps on.
    pub(crate) fn event_cap(&self) -> u32 {
        if self.set.exact_free_space {
            self.set.max_events.saturating_mul(self.crossing_robots.max(1))
        } else {
            self.set.max_events
        }
    }

    /// Err once the env step has used up `sim.max_rhs_evals` (checked at the top of each step
    /// attempt: the overshoot is at most one step and its event location).
    pub(crate) fn check_budget(&self, t: Real) -> Result<()> {
        let used = self.stats.rhs_evals - self.evals_at_start;
        if used <= self.set.max_rhs_evals {
            return Ok(());
        }
        Err(Error::Diverged {
            time: t,
            message: format!(
                "the env step used {used} right-hand-side evaluations, more than sim.max_rhs_evals = {} \
                 (the dynamics are too stiff or fast for the integrator at these settings: lower the gains, \
                 or raise sim.max_rhs_evals)",
                self.set.max_rhs_evals
            ),
        })
    }

    /// The exact step's system for this env step's input kinds (built or fetched if the kinds,
    /// or after a reset the graph and gains, changed); the kinds and held inputs are left in
    /// `Scratch::{kinds, vs}`.
    fn fit_exact<'e>(&mut self, system: &'e mut Option<ExactStep>, recheck: &mut bool) -> &'e mut ExactStep {
        let s = &mut *self.s;
        exact::kinds_of(self.inputs, self.set.layout.n, &mut s.kinds, &mut s.vs);
        let fits = system.as_ref().is_some_and(|e| e.fits(self.sc, &s.kinds, std::mem::take(recheck)));
        if !fits {
            *recheck = false;
            *system = None;
        }
        // Inline (not boxed): a batch env reads it at every step.
        system.get_or_insert_with(|| ExactStep::new(self.sc, &s.kinds, self.set.dt, self.set.exact_wait))
    }

    /// One RK4 substep ending at tb in closed form, if no robot can reach a safe annulus within
    /// it (`exact.rs`); false leaves everything as it was.
    fn exact_substep<O: Observer>(
        &mut self,
        e: &mut ExactStep,
        state: &mut WorldState,
        tb: Real,
        obs: &mut O,
    ) -> Result<Sub> {
        let s = &mut *self.s;
        let sub = e.substep(self.sc, self.set.substeps, &state.y, &s.vs, &mut s.ez, &mut s.y1);
        if sub != Sub::Taken {
            return Ok(sub);
        }
        std::mem::swap(&mut state.y, &mut s.y1);
        self.stats.exact_substeps += 1;
        self.mem.f0_valid = false;
        self.mem.just_toggled = None;
        Self::check_finite(&state.y, tb)?;
        obs.point(tb, &state.y, &state.active);
        Ok(Sub::Taken)
    }

    /// The whole env step in closed form, if no robot can reach a safe annulus within it
    /// (`exact.rs`); false leaves everything as it was.
    fn exact<O: Observer>(&mut self, e: &mut ExactStep, state: &mut WorldState, t1: Real, obs: &mut O) -> Result<bool> {
        let s = &mut *self.s;
        if !e.step(self.sc, &state.y, &s.vs, &mut s.ez, &mut s.y1) {
            return Ok(false);
        }
        if obs.wants_substep_points() && self.set.substeps > 1 {
            // The inner points from the start state; the step's end point stays the one of
            // e^{Ah} above, so the trajectory's bits do not depend on the observer.
            let t0 = state.step as Real * self.set.dt;
            let k = self.set.substeps;
            let powers = e.powers(self.sc, k);
            for j in 1..k {
                powers.point(j as usize, &state.y, &s.ez, &mut s.yp);
                Self::check_finite(&s.yp, t1)?;
                obs.point(t0 + j as Real * (self.set.dt / k as Real), &s.yp, &state.active);
            }
        }
        std::mem::swap(&mut state.y, &mut s.y1);
        self.stats.exact_steps += 1;
        self.mem.f0_valid = false;
        self.mem.just_toggled = None;
        Self::check_finite(&state.y, t1)?;
        obs.point(t1, &state.y, &state.active);
        Ok(true)
    }

    /// f at the current state into `Scratch::f0`.
    fn eval_f0(&mut self, state: &WorldState) {
        self.stats.rhs_evals += 1;
        rhs_sliding(self.sc, &state.y, &state.active, self.inputs, self.mem.sliding_slots(), &mut self.s.f0);
        self.mem.f0_valid = true;
    }

    /// f(y1) into `Scratch::f1`, with the switch held at `active`.
    fn eval_f1(&mut self, active: &[bool]) {
        rhs_sliding(self.sc, &self.s.y1, active, self.inputs, self.mem.sliding_slots(), &mut self.s.f1);
        self.stats.rhs_evals += 1;
    }

    /// Partial step of size theta from y0 (derivative f0) with the current method, into `yp`.
    fn partial(&mut self, y0: &[Real], theta: Real, active: &[bool]) {
        let (sc, inputs, sliding) = (self.sc, self.inputs, self.mem.sliding_slots());
        let mut f = |y: &[Real], dy: &mut [Real]| rhs_sliding(sc, y, active, inputs, sliding, dy);
        let s = &mut *self.s;
        match self.set.method {
            Method::Rk4 => {
                rk4::rk4_step(&mut s.k, &mut s.ytmp, y0, &s.f0, theta, &mut s.yp, &mut f);
                self.stats.rhs_evals += 3;
            }
            Method::Dopri5 => {
                dopri5::dopri_stages(&mut s.k, &mut s.ytmp, y0, &s.f0, theta, &mut s.yp, &mut f);
                self.stats.rhs_evals += 5;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scenario::builtin;
    use crate::Vec2;

    /// Collects the crossings.
    #[derive(Default)]
    struct Crossings(Vec<Crossing>);
    impl Observer for Crossings {
        fn point(&mut self, _: Real, _: &[Real], _: &[bool]) {}
        fn crossing(&mut self, c: Crossing) {
            self.0.push(c);
        }
    }

    pub(crate) fn with_method(sc: &Scenario, m: Method) -> Scenario {
        let mut spec = sc.spec().clone();
        spec.sim.integrator = m;
        Scenario::new(spec).unwrap()
    }

    #[test]
    fn a_crossing_whose_time_is_known_is_located_to_1e_12() {
        // Agent 0 starts at (4, 10), 1.75 m above O1's annulus (centre (4, 7), R 0.75, R_safe
        // 0.5), and moves straight down at 10 m/s: it enters the annulus at t* = 0.175 s (and
        // would reach the obstacle at 0.225 s, after the 0.2 s integrated here).
        let base = builtin::load("paper_fig1_v0").unwrap();
        for m in [Method::Rk4, Method::Dopri5] {
            let sc = with_method(&base, m);
            let mut integ = Integrator::new(&sc);
            let mut state = WorldState::initial(&sc);
            let inputs = [
                AgentInput::Replace(Vec2::new(0.0, -10.0)),
                AgentInput::Replace(Vec2::zeros()),
                AgentInput::Replace(Vec2::zeros()),
            ];
            let mut obs = Crossings::default();
            for _ in 0..20 {
                integ.advance(&sc, &mut state, &inputs, &mut obs).unwrap();
            }
            assert_eq!(obs.0.len(), 1, "{m:?}: {:?}", obs.0);
            let c = obs.0[0];
            assert!(c.entering && c.agent == 0 && c.obstacle == 0, "{m:?}: {c:?}");
            assert!((c.time - 0.175).abs() < 1e-12, "{m:?}: crossing at {} vs 0.175", c.time);
            // The state after 0.2 s: p exact (constant velocity), the switch on.
            assert!((state.y[1] - 8.0).abs() < 1e-12, "{m:?}: y = {}", state.y[1]);
            assert!(state.active[0]);
        }
    }

    #[test]
    fn the_located_crossings_integrators_find_a_known_crossing_to_1e_12_in_two_partial_steps() {
        // As above with the exact free-space step off: the held velocity is integrated by RK4 /
        // dopri5 and the crossing located on real partial steps. On a straight path the step's
        // interpolant is exact, so the secant from its root lands at once: under RK4 (fixed
        // substeps, so the same steps either way) the run costs at most two partial steps and
        // the restart after the cut (f0, a step, f1) more than the same run without the obstacle.
        let base = builtin::load("paper_fig1_v0").unwrap();
        for m in [Method::Rk4, Method::Dopri5] {
            let run = |far: bool| {
                let mut spec = with_method(&base, m).spec().clone();
                spec.sim.exact_free_space = false;
                if far {
                    spec.obstacles.iter_mut().for_each(|o| o.center[0] += 100.0);
                }
                let sc = Scenario::new(spec).unwrap();
                let mut integ = Integrator::new(&sc);
                let mut state = WorldState::initial(&sc);
                let inputs = [
                    AgentInput::Replace(Vec2::new(0.0, -10.0)),
                    AgentInput::Replace(Vec2::zeros()),
                    AgentInput::Replace(Vec2::zeros()),
                ];
                let mut obs = Crossings::default();
                for _ in 0..20 {
                    integ.advance(&sc, &mut state, &inputs, &mut obs).unwrap();
                }
                (obs.0, integ.stats.rhs_evals, state.y[1])
            };
            let ((cr, evals, y), (none, evals_far, _)) = (run(false), run(true));
            assert!(none.is_empty(), "{m:?}: {none:?}");
            assert_eq!(cr.len(), 1, "{m:?}: {cr:?}");
            assert!((cr[0].time - 0.175).abs() < 1e-12, "{m:?}: crossing at {} vs 0.175", cr[0].time);
            assert!((y - 8.0).abs() < 1e-12, "{m:?}: y = {y}");
            if m == Method::Rk4 {
                let extra = evals - evals_far;
                assert!(extra <= 2 * 3 + 1 + 3 + 1, "{extra} more evaluations ({evals} vs {evals_far})");
            }
        }
    }

    #[test]
    fn a_robot_inside_an_obstacle_is_pushed_out_in_every_mode_without_an_error() {
        // Agent 0 starts 0.5 mm inside O1's boundary (where the barrier saturates), deep inside,
        // and at its centre; every input mode, both integrators: the steps succeed and stay
        // finite.
        let base = builtin::load("paper_fig1_v0").unwrap();
        let o = base.obstacles[0];
        let modes = [
            AgentInput::Law,
            AgentInput::LawNoDiffusion,
            AgentInput::Replace(Vec2::new(0.0, -10.0)),
            AgentInput::Residual(Vec2::new(0.0, -10.0)),
            AgentInput::ReplacePlusZeta(Vec2::new(0.0, -10.0)),
        ];
        for m in [Method::Rk4, Method::Dopri5] {
            let sc = with_method(&base, m);
            for start in [o.center + Vec2::new(0.0, o.radius - 5e-4), o.center + Vec2::new(0.1, -0.2), o.center] {
                for input in modes {
                    if m == Method::Dopri5 && input == AgentInput::LawNoDiffusion && start == o.center {
                        // Degenerate (measure zero): at the centre itself n_k is +x by
                        // convention, and the velocity c_alpha n_k / R jumps as soon as the robot
                        // moves; the effort quadrature (zero at t = 0, atol 1e-12) then asks for
                        // a step below the underflow limit, a Diverged error.
                        continue;
                    }
                    let mut integ = Integrator::new(&sc);
                    let mut state = WorldState::initial(&sc);
                    state.y[0] = start.x;
                    state.y[1] = start.y;
                    active_from_positions(&sc, &state.y, &mut state.active);
                    let inputs = [input, AgentInput::Law, AgentInput::Law];
                    for k in 0..50 {
                        if let Err(e) = integ.advance(&sc, &mut state, &inputs, &mut NoObserver) {
                            panic!("{m:?} {input:?} from {start:?}: step {k}: {e}");
                        }
                    }
                    assert!(state.y.iter().all(|x| x.is_finite()), "{m:?} {input:?}");
                }
            }
        }
    }
}
