//! The RL environment: any subset of robots driven by a policy, the others by the paper's law.
//!
//! All dynamics, observations, rewards, costs and shields live here; the Python PettingZoo and
//! Gymnasium classes only translate. Actions are in [-1, 1]^2 per controlled agent (clipped,
//! after a non-finite check), scaled by `u_max`.
//!
//! | file | what |
//! |---|---|
//! | `options.rs` | the options and their validation |
//! | `spec.rs` | [`EnvSpec`]: agent names, observation blocks, array specs, reward terms |
//! | `outputs.rs` | the one output schema ([`Outputs`]), with a leading batch axis |
//! | `observe.rs` | the observation, written block by block from the spec |
//! | `batch.rs` | B envs stepped together |

pub mod batch;
mod observe;
pub mod options;
pub mod outputs;
pub mod spec;

use std::sync::Arc;

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

pub use self::options::{EnvOptions, Mode, ObsPreset, Shield};
pub use self::outputs::{OutputBuffers, Outputs, CLEARANCE_NONE};
pub use self::spec::{ArraySpec, EnvSpec, ObsBlock, Term, OBS_BOUND};
use crate::error::{Error, Result};
use crate::integrate::{Crossing, Integrator, Observer, Scratch, WorldState};
use crate::model::avoidance::boundary_distance;
use crate::model::dynamics::{AgentInput, Layout};
use crate::model::group::{centroid, u_group};
use crate::model::shield::cbf_filter;
use crate::run::metrics::{Metrics, Observing, Recorder, SafeLimits};
use crate::scenario::family::Family;
use crate::scenario::Scenario;
use crate::{Real, Vec2};

/// One environment: scenario, options, state; it writes its outputs into an [`Outputs`] of one
/// env (its own, or a batch's slice).
#[derive(Clone, Debug)]
pub struct Env {
    /// Shared by the envs of a batch: read-only, so B envs read one copy (cache-friendly).
    sc: Arc<Scenario>,
    /// Shared by the envs of a batch, like the scenario (144 bytes that every step reads).
    opts: Arc<EnvOptions>,
    /// Shared by the envs of a batch.
    spec: Arc<EnvSpec>,
    max_cycles: usize,
    state: WorldState,
    integ: Integrator,
    /// What a step does not touch, boxed: a batch steps B of these structs, and the hot
    /// fields then share a few cache lines (`size_of::<Env>()` 2,384 -> 848 bytes; 600 with
    /// the options and the integrator's settings shared).
    cold: Box<Cold>,
    /// Metrics of the episode (`record_metrics`); checked at every step, so not in `cold`.
    recorder: Option<Box<Recorder>>,
    /// |u applied - u requested| / u_max per agent at the last step.
    correction: Vec<Real>,
    cbf_feasible: Vec<bool>,
    /// Return of the episode so far, per agent.
    ep_return: Vec<Real>,
    /// Minimum clearance of any robot over the episode so far.
    ep_min_clearance: Real,
    /// Peak formation error over the episode so far, and the layout's `safe_success` limits.
    ep_peak_formation_error: Real,
    safe: SafeLimits,
    /// Mode `brace`'s largest stiffness on this layout ([`stiffness_limit`]).
    stiffness_limit: Real,
    cycles: usize,
    prev_centroid_dist: Real,
    /// Episode ended by collision or success.
    pub terminated: bool,
    /// Episode ended by max_cycles.
    pub truncated: bool,
    /// Formation error and centroid distance are below `success_tol` now.
    pub success: bool,
    /// Some robot was inside an obstacle during the last step.
    pub collision: bool,
    /// Set for an env that draws a new layout from a family at each reset.
    family: Option<Arc<Family>>,
    /// Seed and draws of the current layout (family envs).
    layout: (u64, u32),
}

/// The env's fields that a batch step leaves alone (or that only some options use).
#[derive(Clone, Debug)]
struct Cold {
    /// The layout's start positions and initial state (a reset's).
    p0: Vec<Vec2>,
    init: WorldState,
    rng: ChaCha8Rng,
    /// Sums and extremes over the inner steps of one `action_repeat` step (empty without).
    repeat: OutputBuffers,
    /// Outputs of an env stepped on its own ([`Env::step`]); empty in a batch.
    own: OutputBuffers,
}

struct StepWatch<'a> {
    sc: &'a Scenario,
    min_d: &'a mut [Real],
    rec: Option<&'a mut Recorder>,
}

impl Observer for StepWatch<'_> {
    fn point(&mut self, t: Real, y: &[Real], active: &[bool]) {
        if let Some(r) = self.rec.as_deref_mut() {
            Observing { sc: self.sc, rec: r }.point(t, y, active);
        }
        self.positions(t, Layout { n: self.sc.num_agents() }.p(y));
    }
    /// The least boundary distances over the step's points, these positions among them.
    fn positions(&mut self, _t: Real, p: &[Vec2]) {
        for (pi, min_d) in p.iter().zip(self.min_d.iter_mut()) {
            for o in &self.sc.obstacles {
                // min, not a branch on d (a mispredicted one waited for the square root); the
                // same value (min keeps the number against a NaN, as `d < min_d` did; d is
                // never -0: ||p - c|| - R with R > 0).
                *min_d = min_d.min(boundary_distance(*pi, o));
            }
        }
    }
    fn crossing(&mut self, c: Crossing) {
        if let Some(r) = self.rec.as_deref_mut() {
            Observing { sc: self.sc, rec: r }.crossing(c);
        }
    }
    fn rim(&mut self, agent: usize, obstacle: usize, time: Real, riding: bool) {
        if let Some(r) = self.rec.as_deref_mut() {
            Observing { sc: self.sc, rec: r }.rim(agent, obstacle, time, riding);
        }
    }
    /// A recording env's metrics see the points `simulate`'s do (inside exact steps too).
    fn wants_substep_points(&self) -> bool {
        self.rec.is_some()
    }
}

thread_local! {
    /// Integrator work vectors of this thread, lent to the batch envs it steps.
    static SCRATCH: std::cell::RefCell<Option<Box<Scratch>>> = const { std::cell::RefCell::new(None) };
    /// The work vectors of one env step, in the thread, not in each env, so that a batch of B
    /// envs does not carry B of them through the caches (see [`StepScratch`]).
    static STEP: std::cell::RefCell<StepScratch> = const { std::cell::RefCell::new(StepScratch::new()) };
}

/// What an env step needs only while it runs.
struct StepScratch {
    /// Each robot's input over the step (the law's for those no policy drives).
    inputs: Vec<AgentInput>,
    /// Each controlled agent's ||u||^2 over the step.
    effort: Vec<Real>,
    /// Each robot's least boundary distance over the step's points.
    min_d: Vec<Real>,
    /// The obstacle sensor's scratch.
    near: observe::Near,
}

impl StepScratch {
    const fn new() -> Self {
        StepScratch { inputs: Vec::new(), effort: Vec::new(), min_d: Vec::new(), near: Vec::new() }
    }

    /// Ready for a step of n robots, k of them controlled (no allocation once sized). The
    /// step writes every agent's input and effort, so those are filled only where they are
    /// not (a fill of a few zeros is a call to memset, measured: one per env step).
    fn start(&mut self, n: usize, k: usize) {
        // Sized where the length is wrong (a thread's first step for a shape).
        fn fit<T: Copy>(v: &mut Vec<T>, len: usize, x: T) {
            if v.len() != len {
                v.clear();
                v.resize(len, x);
            }
        }
        fit(&mut self.inputs, n, AgentInput::Law);
        if k < n {
            // The robots no policy drives follow the law.
            self.inputs.fill(AgentInput::Law);
        }
        fit(&mut self.effort, k, 0.0);
        fit(&mut self.min_d, n, Real::INFINITY);
        self.min_d.fill(Real::INFINITY);
    }
}

impl Env {
    /// Builds an env; option errors name the option (`options.u_max: ...`).
    pub fn new(sc: Scenario, opts: EnvOptions) -> Result<Self> {
        Env::shared(Arc::new(sc), opts)
    }

    /// An env on a scenario shared with other envs.
    pub fn shared(sc: Arc<Scenario>, opts: EnvOptions) -> Result<Self> {
        let max_degree = sc.graph.max_degree();
        Env::build(sc, opts, max_degree)
    }

    fn build(sc: Arc<Scenario>, opts: EnvOptions, max_degree: usize) -> Result<Self> {
        let r = opts.resolve(&sc)?;
        let spec = Arc::new(EnvSpec::build(&sc, &opts, &r, max_degree)?);
        let k = r.controlled.len();
        let state = WorldState::initial(&sc);
        let mut env = Env {
            cold: Box::new(Cold {
                p0: sc.initial_positions(),
                init: state.clone(),
                rng: ChaCha8Rng::seed_from_u64(0),
                repeat: if opts.action_repeat > 1 {
                    OutputBuffers::new(1, spec.dims())
                } else {
                    OutputBuffers::default()
                },
                own: OutputBuffers::new(1, spec.dims()),
            }),
            recorder: None,
            correction: vec![0.0; k],
            cbf_feasible: vec![true; k],
            ep_return: vec![0.0; k],
            ep_min_clearance: Real::INFINITY,
            ep_peak_formation_error: 0.0,
            safe: SafeLimits::of(&sc),
            stiffness_limit: stiffness_limit(&sc),
            cycles: 0,
            prev_centroid_dist: 0.0,
            terminated: false,
            truncated: false,
            success: false,
            collision: false,
            family: None,
            layout: (0, 0),
            max_cycles: r.max_cycles,
            integ: Integrator::new(&sc),
            state,
            spec,
            opts: Arc::new(opts),
            sc,
        };
        env.reset(None)?;
        Ok(env)
    }

    /// An env that draws a new layout from `family` at every reset: `reset(Some(seed))` uses
    /// `family.sample(seed)`, an unseeded reset the next seed of the env's ChaCha8 stream. The
    /// family must fix N and the obstacle count ([`Family::fixed_shape`]); the observation has
    /// as many neighbour slots as the family's graphs can need. A reset allocates the new
    /// layout's few vectors; steps stay allocation-free.
    pub fn from_family(family: Arc<Family>, opts: EnvOptions) -> Result<Self> {
        let (first, max_degree) = spec::family_layout(&family)?;
        let mut env = Env::build(Arc::new(first), opts, max_degree)?;
        env.family = Some(family);
        env.reset(Some(0))?;
        Ok(env)
    }

    /// Frees the integrator's work vectors: steps then borrow the stepping thread's (a batch
    /// does this for each env, so that B envs touch B times less memory).
    pub(crate) fn share_scratch(&mut self) {
        self.integ.drop_scratch();
    }

    /// Frees the env's own output buffers: a batch env writes into the batch's slices.
    pub(crate) fn drop_own_outputs(&mut self) {
        self.cold.own = OutputBuffers::default();
    }

    /// Asks for the lines of this struct that a step reads (the batch loop does so two envs
    /// ahead, see [`crate::hint`]; field by field, since the compiler orders the fields).
    #[inline(always)]
    fn prefetch_fields(&self) {
        use crate::hint::line;
        line(&self.sc);
        line(&self.opts);
        line(&self.spec);
        line(&self.max_cycles);
        line(&self.state.step);
        line(&self.state.y);
        line(&self.state.active);
        self.integ.prefetch_fields();
        line(&self.recorder);
        line(&self.correction);
        line(&self.cbf_feasible);
        line(&self.ep_return);
        line(&self.ep_min_clearance);
        line(&self.cycles);
        line(&self.prev_centroid_dist);
        line(&self.terminated);
        line(&self.family);
    }

    /// Asks for the vectors a step reads and writes (one env ahead: their pointers are in the
    /// lines [`Env::prefetch_fields`] asked for).
    #[inline(always)]
    fn prefetch_vectors(&self) {
        use crate::hint::lines;
        lines(&self.state.y);
        lines(&self.state.active);
        lines(&self.correction);
        lines(&self.cbf_feasible);
        lines(&self.ep_return);
        self.integ.prefetch_vectors();
    }

    /// Heap and inline bytes this env holds (its scenario and spec, shared in a batch, not
    /// counted).
    pub fn memory_bytes(&self) -> usize {
        fn v<T>(x: &Vec<T>) -> usize {
            x.capacity() * std::mem::size_of::<T>()
        }
        let o = &self.cold.own;
        std::mem::size_of::<Env>()
            + std::mem::size_of::<Cold>()
            + v(&self.cold.init.y)
            + v(&self.cold.init.active)
            + v(&self.state.y)
            + v(&self.state.active)
            + v(&self.cold.p0)
            + v(&self.correction)
            + v(&self.cbf_feasible)
            + v(&self.ep_return)
            + v(&o.obs)
            + v(&o.state)
            + v(&o.positions)
            + self.integ.memory_bytes()
    }

    /// Seed and number of draws of the current layout (family envs; (0, 0) otherwise).
    pub fn layout(&self) -> (u64, u32) {
        self.layout
    }

    fn draw_layout(&mut self, seed: u64) -> Result<()> {
        let Some(family) = self.family.clone() else { return Ok(()) };
        let s = family.sample(seed)?;
        let sc = s.scenario;
        debug_assert_eq!(sc.num_agents(), self.sc.num_agents());
        debug_assert_eq!(sc.num_obstacles(), self.sc.num_obstacles());
        self.cold.init = WorldState::initial(&sc);
        self.cold.p0 = sc.initial_positions();
        // The integrator's settings and sizes are the family's, the same for every draw.
        self.max_cycles = self.opts.max_cycles.unwrap_or(sc.steps);
        self.safe = SafeLimits::of(&sc);
        self.stiffness_limit = stiffness_limit(&sc);
        self.sc = Arc::new(sc);
        self.layout = (seed, s.draws);
        Ok(())
    }

    /// The scenario.
    pub fn scenario(&self) -> &Scenario {
        &self.sc
    }
    /// The options.
    pub fn options(&self) -> &EnvOptions {
        &self.opts
    }
    /// The spec: agents, observation layout, array specs, outputs.
    pub fn spec(&self) -> &EnvSpec {
        &self.spec
    }
    /// The spec, shared.
    pub fn spec_arc(&self) -> Arc<EnvSpec> {
        self.spec.clone()
    }
    /// Indices of the controlled robots, ascending.
    pub fn controlled(&self) -> &[usize] {
        &self.spec.controlled
    }
    /// Truncation horizon.
    pub fn max_cycles(&self) -> usize {
        self.max_cycles
    }
    /// Steps taken in this episode.
    pub fn cycles(&self) -> usize {
        self.cycles
    }
    /// Current world state.
    pub fn state(&self) -> &WorldState {
        &self.state
    }
    /// Length of one agent's observation.
    pub fn obs_dim(&self) -> usize {
        self.spec.obs_dim()
    }
    /// Length of the global state: p (2N), zeta (2N), gamma (2), goal (2), obstacles (3m).
    pub fn state_dim(&self) -> usize {
        self.spec.state_dim()
    }
    /// The outputs of the last [`Env::step`] or [`Env::reset`] (an env stepped on its own).
    pub fn outputs(&self) -> &OutputBuffers {
        &self.cold.own
    }

    /// Resets to the scenario's initial state, jittered by `reset_noise` with draws from a
    /// ChaCha8 stream: `Some(seed)` reseeds it, `None` continues it (as Gymnasium's autoreset
    /// expects). Allocation-free for a fixed scenario; fails only when a family cannot draw a
    /// layout.
    pub fn reset(&mut self, seed: Option<u64>) -> Result<()> {
        self.with_own_outputs(|env, out| env.reset_into(seed, out))
    }

    /// One env step with `actions` (n_controlled x 2, action units, row-major); an error
    /// after the episode has ended.
    pub fn step(&mut self, actions: &[Real]) -> Result<()> {
        if self.terminated || self.truncated {
            return Err(Error::precondition("the episode has ended: call reset()"));
        }
        self.with_own_outputs(|env, out| env.step_into(actions, out))
    }

    fn with_own_outputs<R>(&mut self, f: impl FnOnce(&mut Self, &mut Outputs) -> R) -> R {
        let mut own = std::mem::take(&mut self.cold.own);
        if own.obs.is_empty() {
            // A batch env stepped on its own: allocate its buffers again.
            own = OutputBuffers::new(1, self.spec.dims());
        }
        let r = f(self, &mut own.outputs());
        self.cold.own = own;
        r
    }

    /// [`Env::reset`], writing the outputs into `out` (one env's: its own, or a batch's slice).
    pub fn reset_into(&mut self, seed: Option<u64>, out: &mut Outputs) -> Result<()> {
        if let Some(s) = seed {
            self.cold.rng = ChaCha8Rng::seed_from_u64(s);
        }
        if self.family.is_some() {
            let layout_seed = match seed {
                Some(s) => s,
                None => self.cold.rng.random::<u64>(),
            };
            self.draw_layout(layout_seed)?;
        }
        self.state.clone_from(&self.cold.init);
        if self.opts.reset_noise > 0.0 {
            for i in 0..self.sc.num_agents() {
                // Redraw while inside an obstacle (bounded: keeps the nominal start after 100).
                for _ in 0..100 {
                    let q = self.cold.p0[i]
                        + self.opts.reset_noise * Vec2::new(gauss(&mut self.cold.rng), gauss(&mut self.cold.rng));
                    if self.sc.obstacles.iter().all(|o| boundary_distance(q, o) > 0.0) {
                        self.state.y[2 * i] = q.x;
                        self.state.y[2 * i + 1] = q.y;
                        break;
                    }
                }
            }
            crate::model::dynamics::active_from_positions(&self.sc, &self.state.y, &mut self.state.active);
        }
        self.integ.reset();
        self.integ.set_horizon(self.max_cycles);
        self.cycles = 0;
        self.terminated = false;
        self.truncated = false;
        self.success = false;
        self.collision = false;
        self.correction.iter_mut().for_each(|r| *r = 0.0);
        self.cbf_feasible.iter_mut().for_each(|f| *f = true);
        self.ep_return.iter_mut().for_each(|r| *r = 0.0);
        self.ep_min_clearance = Real::INFINITY;
        self.ep_peak_formation_error = 0.0;
        let p = Layout { n: self.sc.num_agents() }.p(&self.state.y);
        self.prev_centroid_dist = (centroid(p) - self.sc.goal).norm();
        if self.opts.record_metrics {
            self.recorder = Some(Box::new(Recorder::new(&self.sc, &self.state.y, &self.state.active)));
            if let Some(r) = self.recorder.as_mut() {
                r.sample(&self.sc, 0.0, &self.state.y);
            }
        }
        STEP.with(|cell| {
            let s = &mut *cell.borrow_mut();
            s.start(self.sc.num_agents(), 0);
            StepWatch { sc: &self.sc, min_d: &mut s.min_d, rec: None }.point(0.0, &self.state.y, &self.state.active);
            self.finish_outputs(&s.min_d, &mut s.near, None, out);
        });
        Ok(())
    }

    /// [`Env::step`], writing the outputs into `out` (one env's: its own, or a batch's slice).
    /// With `action_repeat` > 1, that many env steps with the same action (see the option).
    pub fn step_into(&mut self, actions: &[Real], out: &mut Outputs) -> Result<()> {
        self.check_actions(actions)?;
        self.step_checked(actions, out)
    }

    /// The actions' length and finiteness; the error names the agent and the value.
    fn check_actions(&self, actions: &[Real]) -> Result<()> {
        let k = self.spec.controlled.len();
        if actions.len() != 2 * k {
            return Err(Error::Action {
                path: "actions".into(),
                message: format!("expected {} values ({k} agents x 2), got {}", 2 * k, actions.len()),
            });
        }
        for (c, &i) in self.spec.controlled.iter().enumerate() {
            let (ax, ay) = (actions[2 * c], actions[2 * c + 1]);
            if !ax.is_finite() || !ay.is_finite() {
                return Err(Error::Action {
                    path: format!("agent_{i}"),
                    message: format!("action must be finite, got [{ax}, {ay}]"),
                });
            }
        }
        Ok(())
    }

    /// [`Env::step_into`] with actions [`Env::check_actions`] passed (a batch checks all of
    /// its envs' at once, before any env steps).
    pub(crate) fn step_checked(&mut self, actions: &[Real], out: &mut Outputs) -> Result<()> {
        debug_assert!(self.check_actions(actions).is_ok());
        let rep = self.opts.action_repeat;
        if rep == 1 {
            return self.step_once(actions, out);
        }
        let mut acc = std::mem::take(&mut self.cold.repeat);
        let mut result = Ok(());
        for r in 0..rep {
            result = self.step_once(actions, out);
            if result.is_err() {
                break;
            }
            if r == 0 {
                acc.reward.copy_from_slice(out.reward);
                acc.reward_terms.copy_from_slice(out.reward_terms);
                acc.cost.copy_from_slice(out.cost);
                acc.clearance.copy_from_slice(out.clearance);
                acc.shield_correction.copy_from_slice(out.shield_correction);
                acc.cbf_feasible.copy_from_slice(out.cbf_feasible);
                acc.collision[0] = out.collision[0];
            } else {
                acc.reward.iter_mut().zip(out.reward.iter()).for_each(|(a, x)| *a += x);
                acc.reward_terms.iter_mut().zip(out.reward_terms.iter()).for_each(|(a, x)| *a += x);
                acc.cost.iter_mut().zip(out.cost.iter()).for_each(|(a, x)| *a = a.max(*x));
                acc.clearance.iter_mut().zip(out.clearance.iter()).for_each(|(a, x)| *a = a.min(*x));
                acc.shield_correction.iter_mut().zip(out.shield_correction.iter()).for_each(|(a, x)| *a = a.max(*x));
                acc.cbf_feasible.iter_mut().zip(out.cbf_feasible.iter()).for_each(|(a, x)| *a &= *x);
                acc.collision[0] |= out.collision[0];
            }
            if self.terminated || self.truncated {
                break;
            }
        }
        if result.is_ok() {
            out.reward.copy_from_slice(&acc.reward);
            out.reward_terms.copy_from_slice(&acc.reward_terms);
            out.cost.copy_from_slice(&acc.cost);
            out.clearance.copy_from_slice(&acc.clearance);
            out.shield_correction.copy_from_slice(&acc.shield_correction);
            out.cbf_feasible.copy_from_slice(&acc.cbf_feasible);
            out.collision[0] = acc.collision[0];
            self.collision = acc.collision[0];
        }
        self.cold.repeat = acc;
        result
    }

    /// One env step of dt, on checked actions.
    fn step_once(&mut self, actions: &[Real], out: &mut Outputs) -> Result<()> {
        STEP.with(|cell| self.step_with(&mut cell.borrow_mut(), actions, out))
    }

    /// [`Env::step_once`] after the actions' checks, with this thread's work vectors.
    fn step_with(&mut self, s: &mut StepScratch, actions: &[Real], out: &mut Outputs) -> Result<()> {
        let u_max = self.opts.u_max;
        let scale = if self.opts.mode == Mode::Residual { self.opts.residual_scale.unwrap_or(u_max) } else { u_max };
        s.start(self.sc.num_agents(), self.spec.controlled.len());
        let StepScratch { inputs, effort, min_d, near } = s;
        let l = Layout { n: self.sc.num_agents() };
        let (p, zeta) = (l.p(&self.state.y), l.zetas(&self.state.y));
        let g = &self.sc.gains;
        // Eq. (6) once for all agents and eq. (2) per agent, only where the mode needs them.
        let with_law = self.opts.mode != Mode::Replace;
        let ug = if with_law {
            u_group(centroid(p), l.gamma_of(&self.state.y), self.sc.goal, g.c_p, g.c_i)
        } else {
            Vec2::zeros()
        };
        // Mode brace: the group's one pace, the slowest any robot asks for.
        let pace = if self.opts.mode == Mode::Brace {
            actions.chunks_exact(2).fold(1.0, |s: Real, a| s.min(pace_of(a[1].clamp(-1.0, 1.0))))
        } else {
            1.0
        };
        for (c, &i) in self.spec.controlled.iter().enumerate() {
            let (a0, a1) = (actions[2 * c].clamp(-1.0, 1.0), actions[2 * c + 1].clamp(-1.0, 1.0));
            let uf = if with_law {
                crate::model::formation::u_formation(i, p, &self.sc.offsets, &self.sc.graph, g.c_f)
            } else {
                Vec2::zeros()
            };
            let law = if with_law { uf + ug + zeta[i] } else { Vec2::zeros() };
            // What the policy adds to u_i: its velocity, or (steer) zeta_i turned and scaled,
            // minus zeta_i. Held over the env step like every policy input.
            let a = match self.opts.mode {
                Mode::Steer => steer_zeta(zeta[i], a0, a1) - zeta[i],
                Mode::Saturate => {
                    // The policy's say holds within R_safe of an obstacle only (where eq. (8)
                    // acts); elsewhere, at the goal included, the cap at zeta_limit.
                    let near = self.sc.obstacles.iter().any(|o| boundary_distance(p[i], o) < self.sc.r_safe);
                    let (a0, a1) = if near { (a0, a1) } else { (0.0, 0.0) };
                    saturate_zeta(zeta[i], a0, a1, self.opts.zeta_limit) - zeta[i]
                }
                Mode::Brace => {
                    let z = saturate_zeta(zeta[i], 0.0, 0.0, self.opts.zeta_limit);
                    let k = stiffness_of(a0, self.stiffness_limit);
                    // At a zero action, saturate's arithmetic (the same bits).
                    if pace == 1.0 && k == 1.0 {
                        z - zeta[i]
                    } else {
                        (k - 1.0) * uf + pace * (ug + z) - ug - zeta[i]
                    }
                }
                _ => scale * Vec2::new(a0, a1),
            };
            // (input, u applied, u requested by the policy)
            let (input, u0, req) = match (self.opts.mode, self.opts.shield) {
                (Mode::Replace, Shield::None) => (AgentInput::Replace(a), a, a),
                (Mode::Residual | Mode::Steer | Mode::Saturate | Mode::Brace, Shield::None) => {
                    (AgentInput::Residual(a), law + a, law + a)
                }
                (Mode::Replace, Shield::Paper) => (AgentInput::ReplacePlusZeta(a), a + zeta[i], a),
                (Mode::Residual | Mode::Steer | Mode::Saturate | Mode::Brace, Shield::Paper) => {
                    unreachable!("rejected by EnvOptions::resolve")
                }
                (mode, Shield::Cbf) => {
                    let u_nom = if mode == Mode::Replace { a } else { law + a };
                    let f = cbf_filter(p[i], u_nom, &self.sc.obstacles, self.opts.cbf_margin, self.opts.cbf_kappa);
                    self.cbf_feasible[c] = f.feasible;
                    (AgentInput::Replace(f.u), f.u, u_nom)
                }
            };
            effort[c] = u0.norm_squared();
            // 0 without a shield (u0 == req), as the division would give, at no square root.
            self.correction[c] = if u0 == req { 0.0 } else { (u0 - req).norm() / u_max };
            inputs[i] = input;
        }
        self.integ.invalidate();
        let mut watch = StepWatch { sc: &self.sc, min_d, rec: self.recorder.as_deref_mut() };
        let r = if self.integ.has_scratch() {
            self.integ.advance(&self.sc, &mut self.state, inputs, &mut watch)
        } else {
            // A batch env: borrow this thread's work vectors (see `Scratch`).
            SCRATCH.with(|cell| {
                let mut s = cell.borrow_mut();
                self.integ.lend_scratch(&mut s);
                let r = self.integ.advance(&self.sc, &mut self.state, inputs, &mut watch);
                self.integ.return_scratch(&mut s);
                r
            })
        };
        if r.is_ok() {
            self.cycles += 1;
            if let Some(rec) = self.recorder.as_deref_mut() {
                rec.sample(&self.sc, self.state.step as Real * self.sc.sim().dt, &self.state.y);
            }
            self.finish_outputs(min_d, near, Some(effort), out);
        }
        r
    }

    /// Every output at the current state; `min_d` is each robot's least boundary distance over
    /// the step, `near` the obstacle sensor's scratch (both [`STEP`]'s), `effort` each agent's
    /// ||u||^2 over the step just taken, `None` after a reset (rewards 0).
    fn finish_outputs(&mut self, min_d: &[Real], near: &mut observe::Near, effort: Option<&[Real]>, out: &mut Outputs) {
        let stepped = effort.is_some();
        let n = self.sc.num_agents();
        let l = Layout { n };
        let y = &self.state.y;
        let p = l.p(y);
        let w = &self.sc.spec().reward;
        let p_cen = centroid(p);
        let cen_d = (p_cen - self.sc.goal).norm();
        let progress = self.prev_centroid_dist - cen_d;
        self.prev_centroid_dist = cen_d;
        self.collision = min_d.iter().any(|&d| d < 0.0);
        let no_obstacles = self.sc.obstacles.is_empty();
        // Eq. (6) once for all agents; eq. (2) per agent below.
        let g = &self.sc.gains;
        let ug = u_group(p_cen, l.gamma_of(y), self.sc.goal, g.c_p, g.c_i);
        let zeta = l.zetas(y);
        // One pass over each agent's edges gives its formation reward, its eq. (3) term and
        // (when every agent is controlled) the formation error; same arithmetic as
        // `u_formation` and `formation_error`, so the same bits.
        let mut ferr_seen: Real = 0.0;
        const T: usize = Term::COUNT;
        // Every per-agent slice cut to k up front: no index checks in the loop.
        let k = self.spec.controlled.len();
        let (clearance, cost) = (&mut out.clearance[..k], &mut out.cost[..k]);
        let reference = &mut out.reference_action[..2 * k];
        let (feasible, correction) = (&mut out.cbf_feasible[..k], &mut out.shield_correction[..k]);
        let (own_feasible, own_correction) = (&self.cbf_feasible[..k], &self.correction[..k]);
        let offsets = &self.sc.offsets[..n];
        let (u_max, cost_margin) = (self.opts.u_max, self.opts.cost_margin);
        // The terms go straight into the outputs (no per-env copy to keep in cache).
        let terms = out.reward_terms[..k * T].chunks_exact_mut(T);
        for (c, (&i, t)) in self.spec.controlled.iter().zip(terms).enumerate() {
            let (pi, di) = (p[i], min_d[i]);
            let mut fe = 0.0;
            let mut acc = Vec2::zeros();
            for (j, wij) in self.sc.graph.neighbours(i) {
                let e = (p[j] - pi) - (offsets[j] - offsets[i]);
                let en = e.norm();
                fe += en;
                ferr_seen = ferr_seen.max(en);
                acc += wij * e;
            }
            if let Some(effort) = effort {
                t[Term::Formation as usize] = -w.formation * fe;
                t[Term::Effort as usize] = -w.effort * effort[c];
                t[Term::Centroid as usize] = -w.centroid * cen_d;
                t[Term::Progress as usize] = w.progress * progress;
                t[Term::Collision as usize] = if di < 0.0 { -w.collision } else { 0.0 };
            } else {
                t.iter_mut().for_each(|x| *x = 0.0);
            }
            clearance[c] = if no_obstacles { CLEARANCE_NONE } else { di };
            cost[c] = if di < cost_margin { 1.0 } else { 0.0 };
            let law = g.c_f * acc + ug + zeta[i];
            let u = law / u_max;
            reference[2 * c] = u.x;
            reference[2 * c + 1] = u.y;
            feasible[c] = own_feasible[c];
            correction[c] = own_correction[c];
        }
        let ferr = if self.spec.controlled.len() == n {
            ferr_seen
        } else {
            crate::model::formation::formation_error(p, &self.sc.offsets, &self.sc.graph)
        };
        self.success = ferr < self.opts.success_tol && cen_d < self.opts.success_tol;
        // The success term needs the flag, which needs every agent's formation error.
        let bonus = if stepped && self.success { w.success } else { 0.0 };
        if stepped {
            self.terminated = (self.opts.terminate_on_collision && self.collision)
                || (self.opts.terminate_on_success && self.success);
            self.truncated = !self.terminated && self.cycles >= self.max_cycles;
            self.ep_min_clearance = min_d.iter().fold(self.ep_min_clearance, |a, &d| a.min(d));
        }
        // The episode's peak counts the reset's sample too, as the bench's metrics do.
        self.ep_peak_formation_error = self.ep_peak_formation_error.max(ferr);
        let safe = self.safe.admit(self.success, self.ep_min_clearance, self.ep_peak_formation_error);
        let ended = self.terminated || self.truncated;
        // Reward, return and the episode's return in one loop (a loop of zeros alone is a call
        // to memset, measured: one per env step).
        let rows = out.reward[..k].iter_mut().zip(out.reward_terms[..k * T].chunks_exact_mut(T));
        let returns = self.ep_return[..k].iter_mut().zip(&mut out.episode_return[..k]);
        for ((r, t), (ret, ep)) in rows.zip(returns) {
            t[Term::Success as usize] = bonus;
            *r = t.iter().sum();
            if stepped {
                *ret += *r;
            }
            *ep = if ended { *ret } else { 0.0 };
        }
        out.terminated[0] = self.terminated;
        out.truncated[0] = self.truncated;
        out.success[0] = self.success;
        out.safe_success[0] = safe;
        out.collision[0] = self.collision;
        if ended {
            out.episode_length[0] = self.cycles as u32;
            out.episode_formation_error[0] = ferr;
            out.episode_centroid_error[0] = cen_d;
            out.episode_min_clearance[0] = if no_obstacles { CLEARANCE_NONE } else { self.ep_min_clearance };
            out.episode_formation_error_peak[0] = self.ep_peak_formation_error;
        } else {
            out.episode_length[0] = 0;
            out.episode_formation_error[0] = 0.0;
            out.episode_centroid_error[0] = 0.0;
            out.episode_min_clearance[0] = 0.0;
            out.episode_formation_error_peak[0] = 0.0;
        }
        out.positions.copy_from_slice(&y[..2 * n]);
        self.write_state(out.state);
        observe::write_obs(self, ug, out.obs, near);
    }

    /// Metrics of the episode so far, as `simulate` reports them (`record_metrics` must be on).
    pub fn episode_metrics(&self) -> Option<Metrics> {
        let t_end = self.state.step as Real * self.sc.sim().dt;
        self.recorder.as_ref().map(|r| r.clone().finish(&self.sc, t_end, &self.state.y, self.integ.stats))
    }

    /// Writes the global state into `out` (length `state_dim`).
    pub fn write_state(&self, out: &mut [f32]) {
        let n = self.sc.num_agents();
        let (dynamic, rest) = out.split_at_mut(4 * n + 2);
        for (o, v) in dynamic.iter_mut().zip(&self.state.y[..4 * n + 2]) {
            *o = (*v as f32).clamp(-OBS_BOUND, OBS_BOUND);
        }
        let (goal, obstacles) = rest.split_at_mut(2);
        goal[0] = self.sc.goal.x as f32;
        goal[1] = self.sc.goal.y as f32;
        for (o, ob) in obstacles.chunks_exact_mut(3).zip(&self.sc.obstacles) {
            o[0] = ob.center.x as f32;
            o[1] = ob.center.y as f32;
            o[2] = ob.radius as f32;
        }
    }
}

fn gauss(rng: &mut ChaCha8Rng) -> Real {
    // Box-Muller from two uniforms in (0, 1]: portable, no distribution crate needed.
    let u1: Real = 1.0 - rng.random::<Real>();
    let u2: Real = rng.random::<Real>();
    (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
}

/// Mode `steer`: the avoidance term of eq. (11), u_o = zeta_i, turned by `a0` quarter turns
/// (counter-clockwise) and scaled by 1 + `a1` (0 drops it, 2 doubles it). (0, 0) returns zeta_i
/// bit for bit.
pub(crate) fn steer_zeta(zeta: Vec2, a0: Real, a1: Real) -> Vec2 {
    if a0 == 0.0 && a1 == 0.0 {
        return zeta;
    }
    let (s, c) = (a0 * std::f64::consts::FRAC_PI_2).sin_cos();
    let k = 1.0 + a1;
    k * Vec2::new(c * zeta.x - s * zeta.y, s * zeta.x + c * zeta.y)
}

/// Mode `saturate`: the avoidance term of eq. (11), u_o = zeta_i, capped in length at
/// `limit` x 4^`a1` and turned by `a0` quarter turns (counter-clockwise). Below the cap and
/// unturned it is zeta_i bit for bit.
pub(crate) fn saturate_zeta(zeta: Vec2, a0: Real, a1: Real, limit: Real) -> Vec2 {
    let cap = if a1 == 0.0 { limit } else { limit * (4.0 as Real).powf(a1) };
    let len = zeta.norm();
    let z = if len > cap { zeta * (cap / len) } else { zeta };
    if a0 == 0.0 {
        return z;
    }
    let (s, c) = (a0 * std::f64::consts::FRAC_PI_2).sin_cos();
    Vec2::new(c * z.x - s * z.y, s * z.x + c * z.y)
}

/// Mode `brace`: the pace one robot asks for, 4^min(0, `a1`) in [1/4, 1] (a1 >= 0: full pace).
pub(crate) fn pace_of(a1: Real) -> Real {
    if a1 >= 0.0 {
        1.0
    } else {
        (4.0 as Real).powf(a1)
    }
}

/// Mode `brace`: the stiffness of a robot's formation term, 4^`a0` in [1/4, 4], at most `limit`.
pub(crate) fn stiffness_of(a0: Real, limit: Real) -> Real {
    if a0 == 0.0 {
        1.0
    } else {
        (4.0 as Real).powf(a0).min(limit)
    }
}

/// Largest stiffness of mode `brace`: 4, or less where the formation loop held over an env
/// step would overshoot. Held over dt (as a shield or the residual holds u_i), eq. (4) with
/// each u_i's formation term times k_i <= k steps e -> (I - dt c_f K L) e, whose eigenvalues
/// dt c_f lambda(K L) <= dt c_f k lambda_max(L) must stay below 2; the limit keeps them at
/// 1.5 or less (lambda_max of the weighted Laplacian, eq. (4)). At least 1 (the law's own).
pub(crate) fn stiffness_limit(sc: &Scenario) -> Real {
    let n = sc.num_agents();
    let mut lap = nalgebra::DMatrix::<Real>::zeros(n, n);
    for i in 0..n {
        for (j, w) in sc.graph.neighbours(i) {
            lap[(i, j)] -= w;
            lap[(i, i)] += w;
        }
    }
    let lambda = if n == 0 { 0.0 } else { lap.symmetric_eigenvalues().max() };
    let room = 1.5 / (sc.sim().dt * sc.gains.c_f * lambda);
    if room.is_finite() {
        room.clamp(1.0, 4.0)
    } else {
        4.0
    }
}

#[cfg(test)]
mod saturate_tests {
    use super::*;

    #[test]
    fn saturate_caps_the_length_keeps_the_direction_and_turns() {
        let z = Vec2::new(30.0, -40.0); // length 50
        assert_eq!(saturate_zeta(z, 0.0, 0.0, 100.0), z, "below the cap: zeta itself");
        let c = saturate_zeta(z, 0.0, 0.0, 16.0);
        assert!((c.norm() - 16.0).abs() < 1e-12 && (c.normalize() - z.normalize()).norm() < 1e-15);
        assert!((saturate_zeta(z, 0.0, 1.0, 4.0).norm() - 16.0).abs() < 1e-12, "a1 = 1: four times the cap");
        assert!((saturate_zeta(z, 0.0, -1.0, 64.0).norm() - 16.0).abs() < 1e-12, "a1 = -1: a quarter");
        assert!((saturate_zeta(z, 0.0, 0.5, 8.0).norm() - 16.0).abs() < 1e-12, "a1 = 1/2: twice the cap");
        let t = saturate_zeta(z, 1.0, 0.0, 100.0);
        assert!((t - Vec2::new(40.0, 30.0)).norm() < 1e-12, "a quarter turn counter-clockwise: {t:?}");
        assert_eq!(saturate_zeta(Vec2::zeros(), 0.5, 0.3, 16.0), Vec2::zeros());
    }
}

#[cfg(test)]
mod brace_tests {
    use super::*;

    #[test]
    fn the_stiffness_limit_keeps_the_held_formation_loop_stable() {
        // paper_fig1_v0: a triangle of unit weights, lambda_max(L) = 3, dt c_f = 0.1.
        let mut sc = crate::scenario::builtin::load("paper_fig1_v0").unwrap();
        assert_eq!(stiffness_limit(&sc), 4.0, "1.5 / 0.3 = 5: the action's own bound, 4");
        sc.gains.c_f = 25.0; // dt c_f lambda = 0.75
        assert!((stiffness_limit(&sc) - 2.0).abs() < 1e-12, "{}", stiffness_limit(&sc));
        sc.gains.c_f = 100.0; // 3: even the law's own stiffness is past 1.5; never below 1
        assert_eq!(stiffness_limit(&sc), 1.0);
        assert_eq!(stiffness_of(1.0, 2.0), 2.0);
        assert_eq!(stiffness_of(-1.0, 2.0), 0.25);
        assert_eq!(stiffness_of(0.0, 1.0), 1.0);
        assert_eq!((pace_of(0.7), pace_of(-1.0), pace_of(-0.5)), (1.0, 0.25, 0.5));
    }
}
