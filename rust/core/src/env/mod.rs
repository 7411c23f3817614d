//! The RL environment: any subset of robots driven by a policy, the others by the paper's law.
//!
//! All dynamics, observations, rewards, costs and shields live here; the Python PettingZoo and
//! Gymnasium classes only translate. Actions are in [-1, 1]^2 per controlled agent (clipped,
//! after a non-finite check), scaled by `u_max`.

pub mod batch;

use std::sync::Arc;

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::integrate::{Crossing, Integrator, Observer, Scratch, WorldState};
use crate::model::avoidance::{boundary_distance, nearest_boundary_point};
use crate::model::dynamics::{AgentInput, Layout};
use crate::model::group::{centroid, u_group};
use crate::model::shield::cbf_filter;
use crate::run::metrics::{Metrics, Observing, Recorder};
use crate::scenario::family::Family;
use crate::scenario::Scenario;
use crate::{Real, Vec2};

/// How a controlled agent's action becomes u_i.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Mode {
    /// u_i = u_max * action.
    #[default]
    Replace,
    /// u_i = the paper's u_i (eq. (2)) + u_max * action.
    Residual,
}

/// Safety layer on top of the mode.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Shield {
    #[default]
    None,
    /// Adds the paper's avoidance term zeta_i (eqs. (10), (11)) to the policy's u_i (replace only).
    Paper,
    /// CBF-QP filter of u_i ([`crate::model::shield`]); u_i is then held over the env step.
    Cbf,
}

/// Observation preset.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum ObsPreset {
    /// The paper's information structure (relative, neighbours only).
    #[default]
    Local,
    /// Local plus absolute positions of all robots and all obstacles.
    Global,
}

/// Env options (the keyword arguments of `parallel_env`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EnvOptions {
    /// Robots driven by the policy (indices); default all.
    pub controlled: Option<Vec<usize>>,
    pub mode: Mode,
    pub shield: Shield,
    /// Speed of a unit action, m/s.
    pub u_max: Real,
    pub observation: ObsPreset,
    /// Obstacles observed per agent (nearest first, within `sensing_radius`).
    pub k_obstacles: usize,
    /// Range of the obstacle sensor, metres from the boundary.
    pub sensing_radius: Real,
    /// Truncation after this many steps; default the scenario's t_final / dt.
    pub max_cycles: Option<usize>,
    /// End the episode when any robot is inside an obstacle.
    pub terminate_on_collision: bool,
    /// Success (termination) when formation error and centroid distance are below this.
    pub success_tol: Real,
    /// Safety cost 1 when an agent's clearance is below this (or it is inside an obstacle).
    pub cost_margin: Real,
    /// Margin of the CBF barrier h = ||p - c|| - R - margin.
    pub cbf_margin: Real,
    /// CBF class-K gain kappa, 1/s (kappa dt <= 1).
    pub cbf_kappa: Real,
    /// Std. dev. of a Gaussian jitter of the initial positions at reset, metres (seeded).
    pub reset_noise: Real,
    /// End the episode (terminated) on success; off, episodes run to `max_cycles`.
    pub terminate_on_success: bool,
    /// Keep the run's metrics ([`Metrics`], as `simulate` reports them) for `episode_metrics`.
    pub record_metrics: bool,
}

impl Default for EnvOptions {
    fn default() -> Self {
        EnvOptions {
            controlled: None,
            mode: Mode::Replace,
            shield: Shield::None,
            u_max: 10.0,
            observation: ObsPreset::Local,
            k_obstacles: 2,
            sensing_radius: 3.0,
            max_cycles: None,
            terminate_on_collision: true,
            success_tol: 1e-2,
            cost_margin: 0.05,
            cbf_margin: 0.1,
            cbf_kappa: 20.0,
            reset_noise: 0.0,
            terminate_on_success: true,
            record_metrics: false,
        }
    }
}

/// Per-agent outputs of a step or reset: the env's own buffers, or a batch's slices of its
/// (B, ...) buffers (`obs` (k, obs_dim), `rewards`, `costs`, `clearance` (k), `reference_action` (k, 2)).
pub struct AgentOutputs<'a> {
    pub obs: &'a mut [f32],
    pub rewards: &'a mut [Real],
    pub costs: &'a mut [Real],
    pub clearance: &'a mut [Real],
    pub reference_action: &'a mut [Real],
}

/// Number of reward terms, in the order of [`REWARD_TERMS`].
pub const N_TERMS: usize = 5;
/// Names of the reward terms (infos carry them as `reward/<name>`).
pub const REWARD_TERMS: [&str; N_TERMS] = ["formation", "centroid", "progress", "effort", "collision"];
/// Observations are clipped to [-OBS_BOUND, OBS_BOUND] (the Box bounds).
pub const OBS_BOUND: f32 = 1e4;

/// One environment: scenario, options, state, and its output buffers.
#[derive(Clone, Debug)]
pub struct Env {
    /// Shared by the envs of a batch: read-only, so B envs read one copy (cache-friendly).
    sc: Arc<Scenario>,
    opts: EnvOptions,
    controlled: Vec<usize>,
    max_degree: usize,
    max_cycles: usize,
    p0: Vec<Vec2>,
    init: WorldState,
    state: WorldState,
    integ: Integrator,
    rng: ChaCha8Rng,
    scratch_effort: Vec<Real>,
    scratch_min_d: Vec<Real>,
    scratch_near: Vec<(Real, usize)>,
    inputs: Vec<AgentInput>,
    cycles: usize,
    prev_centroid_dist: Real,
    /// Observations, (n_controlled, obs_dim), row-major.
    pub obs: Vec<f32>,
    /// Rewards per controlled agent.
    pub rewards: Vec<Real>,
    /// Reward terms per controlled agent, (n_controlled, N_TERMS), weighted.
    pub terms: Vec<Real>,
    /// Safety cost per controlled agent (0 or 1).
    pub costs: Vec<Real>,
    /// Clearance (min distance to any obstacle boundary over the step) per controlled agent.
    pub clearance: Vec<Real>,
    /// The paper's u_i at the current state, in action units, (n_controlled, 2).
    pub reference_action: Vec<Real>,
    /// Whether the CBF problem was feasible for each controlled agent at the last step.
    pub cbf_feasible: Vec<bool>,
    /// Episode ended by collision or success.
    pub terminated: bool,
    /// Episode ended by max_cycles.
    pub truncated: bool,
    /// The episode ended in success.
    pub success: bool,
    /// Some robot was inside an obstacle during the last step.
    pub collision: bool,
    recorder: Option<Recorder>,
    /// Set for an env that draws a new layout from a family at each reset.
    family: Option<Arc<Family>>,
    /// Seed and draws of the current layout (family envs).
    layout: (u64, u32),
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
        let p = Layout { n: self.sc.num_agents() }.p(y);
        for (i, pi) in p.iter().enumerate() {
            for o in &self.sc.obstacles {
                let d = boundary_distance(*pi, o);
                if d < self.min_d[i] {
                    self.min_d[i] = d;
                }
            }
        }
    }
    fn crossing(&mut self, c: Crossing) {
        if let Some(r) = self.rec.as_deref_mut() {
            Observing { sc: self.sc, rec: r }.crossing(c);
        }
    }
}

thread_local! {
    /// Integrator work vectors of this thread, lent to the batch envs it steps.
    static SCRATCH: std::cell::RefCell<Box<Scratch>> = std::cell::RefCell::new(Box::default());
}

fn opt_err(path: &str, msg: String) -> Error {
    Error::Invalid { path: format!("options.{path}"), message: msg }
}

impl Env {
    /// Builds an env; option errors name the option (`options.u_max: ...`).
    pub fn new(sc: Scenario, opts: EnvOptions) -> Result<Self> {
        Env::shared(Arc::new(sc), opts)
    }

    /// An env on a scenario shared with other envs.
    pub fn shared(sc: Arc<Scenario>, opts: EnvOptions) -> Result<Self> {
        let n = sc.num_agents();
        let controlled = match &opts.controlled {
            None => (0..n).collect::<Vec<_>>(),
            Some(c) => {
                if c.is_empty() {
                    return Err(opt_err("controlled", "must name at least one agent".into()));
                }
                let mut seen = vec![false; n];
                for &i in c {
                    if i >= n {
                        return Err(opt_err("controlled", format!("agent {i} does not exist ({n} agents)")));
                    }
                    if seen[i] {
                        return Err(opt_err("controlled", format!("agent {i} listed twice")));
                    }
                    seen[i] = true;
                }
                let mut c = c.clone();
                c.sort_unstable();
                c
            }
        };
        let pos = |name: &str, x: Real| {
            if x.is_finite() && x > 0.0 {
                Ok(())
            } else {
                Err(opt_err(name, format!("must be finite and > 0, got {x}")))
            }
        };
        pos("u_max", opts.u_max)?;
        pos("sensing_radius", opts.sensing_radius)?;
        pos("success_tol", opts.success_tol)?;
        pos("cbf_kappa", opts.cbf_kappa)?;
        for (name, x) in
            [("cost_margin", opts.cost_margin), ("cbf_margin", opts.cbf_margin), ("reset_noise", opts.reset_noise)]
        {
            if !(x.is_finite() && x >= 0.0) {
                return Err(opt_err(name, format!("must be finite and >= 0, got {x}")));
            }
        }
        let dt = sc.sim().dt;
        if opts.cbf_kappa * dt > 1.0 {
            return Err(opt_err("cbf_kappa", format!("kappa * dt must be <= 1, got {} * {dt}", opts.cbf_kappa)));
        }
        if opts.shield == Shield::Paper && opts.mode == Mode::Residual {
            return Err(opt_err(
                "shield",
                "'paper' adds zeta_i to the policy's u_i, but mode 'residual' already contains it; use mode 'replace'"
                    .into(),
            ));
        }
        if opts.max_cycles == Some(0) {
            return Err(opt_err("max_cycles", "must be >= 1, got 0".into()));
        }
        let max_cycles = opts.max_cycles.unwrap_or(sc.steps);
        let k = controlled.len();
        let max_degree = sc.graph.max_degree();
        let state = WorldState::initial(&sc);
        let integ = Integrator::new(&sc);
        let p0 = sc.initial_positions();
        let mut env = Env {
            init: state.clone(),
            rng: ChaCha8Rng::seed_from_u64(0),
            scratch_effort: vec![0.0; k],
            scratch_min_d: vec![0.0; n],
            scratch_near: Vec::with_capacity(sc.num_obstacles()),
            obs: vec![],
            rewards: vec![0.0; k],
            terms: vec![0.0; k * N_TERMS],
            costs: vec![0.0; k],
            clearance: vec![0.0; k],
            reference_action: vec![0.0; 2 * k],
            cbf_feasible: vec![true; k],
            terminated: false,
            truncated: false,
            success: false,
            collision: false,
            recorder: None,
            family: None,
            layout: (0, 0),
            inputs: vec![AgentInput::Law; n],
            cycles: 0,
            prev_centroid_dist: 0.0,
            max_cycles,
            max_degree,
            p0,
            controlled,
            state,
            integ,
            opts,
            sc,
        };
        env.obs = vec![0.0; k * env.obs_dim()];
        env.reset(None)?;
        Ok(env)
    }

    /// An env that draws a new layout from `family` at every reset: `reset(Some(seed))` uses
    /// `family.sample(seed)`, an unseeded reset the next seed of the env's ChaCha8 stream. The
    /// family must fix N and the obstacle count ([`Family::fixed_shape`]); the observation has
    /// as many neighbour slots as the family's graphs can need. A reset allocates the new
    /// layout's few vectors; steps stay allocation-free.
    pub fn from_family(family: Arc<Family>, opts: EnvOptions) -> Result<Self> {
        let (_, _, deg) = family.fixed_shape()?;
        let first = family.sample(0)?;
        let mut env = Env::shared(Arc::new(first.scenario), opts)?;
        env.max_degree = env.max_degree.max(deg);
        env.obs = vec![0.0; env.controlled.len() * env.obs_dim()];
        env.family = Some(family);
        env.reset(Some(0))?;
        Ok(env)
    }

    /// Frees the integrator's work vectors: steps then borrow the stepping thread's (a batch
    /// does this for each env, so that B envs touch B times less memory).
    pub fn share_scratch(&mut self) {
        self.integ.drop_scratch();
    }

    /// Frees the env's own output buffers: a batch env writes into the batch's slices
    /// ([`Env::step_into`]); `step` and `reset` then reallocate them on first use.
    pub fn drop_own_outputs(&mut self) {
        self.obs = Vec::new();
        self.rewards = Vec::new();
        self.costs = Vec::new();
        self.clearance = Vec::new();
        self.reference_action = Vec::new();
    }

    /// Heap and inline bytes this env holds (its scenario, shared in a batch, not counted).
    pub fn memory_bytes(&self) -> usize {
        fn v<T>(x: &Vec<T>) -> usize {
            x.capacity() * std::mem::size_of::<T>()
        }
        std::mem::size_of::<Env>()
            + v(&self.init.y)
            + v(&self.init.active)
            + v(&self.state.y)
            + v(&self.state.active)
            + v(&self.p0)
            + v(&self.scratch_effort)
            + v(&self.scratch_min_d)
            + v(&self.scratch_near)
            + v(&self.inputs)
            + v(&self.obs)
            + v(&self.rewards)
            + v(&self.terms)
            + v(&self.costs)
            + v(&self.clearance)
            + v(&self.reference_action)
            + v(&self.cbf_feasible)
            + v(&self.controlled)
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
        debug_assert!(sc.graph.max_degree() <= self.max_degree);
        self.init = WorldState::initial(&sc);
        self.p0 = sc.initial_positions();
        // The integrator's settings and sizes are the family's, the same for every draw.
        self.max_cycles = self.opts.max_cycles.unwrap_or(sc.steps);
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
    /// Indices of the controlled robots, ascending.
    pub fn controlled(&self) -> &[usize] {
        &self.controlled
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
        let local = 2 + 2 + 7 * self.max_degree + 3 * self.opts.k_obstacles;
        match self.opts.observation {
            ObsPreset::Local => local,
            ObsPreset::Global => local + 2 * self.sc.num_agents() + 3 * self.sc.num_obstacles(),
        }
    }

    /// Length of the global state: p (2N), zeta (2N), gamma (2), goal (2), obstacles (3m).
    pub fn state_dim(&self) -> usize {
        4 * self.sc.num_agents() + 4 + 3 * self.sc.num_obstacles()
    }

    /// Resets to the scenario's initial state, jittered by `reset_noise` with draws from a
    /// ChaCha8 stream: `Some(seed)` reseeds it, `None` continues it (as Gymnasium's autoreset
    /// does). A family env first draws its new layout ([`Env::from_family`]). Allocation-free
    /// for a fixed scenario; fails only when a family cannot draw a layout.
    pub fn reset(&mut self, seed: Option<u64>) -> Result<()> {
        self.with_own_outputs(|env, out| env.reset_into(seed, out))
    }

    /// [`Env::reset`], writing the per-agent outputs into `out` (a batch's slices) instead of
    /// the env's own buffers.
    pub fn reset_into(&mut self, seed: Option<u64>, out: &mut AgentOutputs) -> Result<()> {
        if let Some(s) = seed {
            self.rng = ChaCha8Rng::seed_from_u64(s);
        }
        if self.family.is_some() {
            let layout_seed = match seed {
                Some(s) => s,
                None => self.rng.random::<u64>(),
            };
            self.draw_layout(layout_seed)?;
        }
        self.state.clone_from(&self.init);
        if self.opts.reset_noise > 0.0 {
            for i in 0..self.sc.num_agents() {
                // Redraw while inside an obstacle (bounded: keeps the nominal start after 100).
                for _ in 0..100 {
                    let q = self.p0[i] + self.opts.reset_noise * Vec2::new(gauss(&mut self.rng), gauss(&mut self.rng));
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
        self.cycles = 0;
        self.terminated = false;
        self.truncated = false;
        self.success = false;
        self.collision = false;
        self.terms.iter_mut().for_each(|r| *r = 0.0);
        let p = Layout { n: self.sc.num_agents() }.p(&self.state.y);
        self.prev_centroid_dist = (centroid(p) - self.sc.goal).norm();
        if self.opts.record_metrics {
            self.recorder = Some(Recorder::new(&self.sc, &self.state.y, &self.state.active));
            if let Some(r) = self.recorder.as_mut() {
                r.sample(&self.sc, 0.0, &self.state.y);
            }
        }
        let mut min_d = std::mem::take(&mut self.scratch_min_d);
        min_d.iter_mut().for_each(|d| *d = Real::INFINITY);
        StepWatch { sc: &self.sc, min_d: &mut min_d, rec: None }.point(0.0, &self.state.y, &self.state.active);
        self.finish_outputs(&min_d, false, out);
        self.scratch_min_d = min_d;
        self.cbf_feasible.iter_mut().for_each(|f| *f = true);
        Ok(())
    }

    /// One env step with `actions` (n_controlled x 2, action units, row-major).
    pub fn step(&mut self, actions: &[Real]) -> Result<()> {
        self.with_own_outputs(|env, out| env.step_into(actions, out))
    }

    /// [`Env::step`], writing the per-agent outputs into `out` (a batch's slices).
    pub fn step_into(&mut self, actions: &[Real], out: &mut AgentOutputs) -> Result<()> {
        let k = self.controlled.len();
        if actions.len() != 2 * k {
            return Err(Error::Action {
                path: "actions".into(),
                message: format!("expected {} values ({k} agents x 2), got {}", 2 * k, actions.len()),
            });
        }
        for (c, &i) in self.controlled.iter().enumerate() {
            let (ax, ay) = (actions[2 * c], actions[2 * c + 1]);
            if !ax.is_finite() || !ay.is_finite() {
                return Err(Error::Action {
                    path: format!("agent_{i}"),
                    message: format!("action must be finite, got [{ax}, {ay}]"),
                });
            }
        }
        let u_max = self.opts.u_max;
        let mut effort = std::mem::take(&mut self.scratch_effort);
        let l = Layout { n: self.sc.num_agents() };
        let (p, zeta) = (l.p(&self.state.y), l.zetas(&self.state.y));
        let g = &self.sc.gains;
        // Eq. (6) once for all agents; eq. (2) per agent only where the mode needs it.
        let ug = u_group(centroid(p), l.gamma_of(&self.state.y), self.sc.goal, g.c_p, g.c_i);
        let residual = self.opts.mode == Mode::Residual;
        for (c, &i) in self.controlled.iter().enumerate() {
            let a = u_max * Vec2::new(actions[2 * c].clamp(-1.0, 1.0), actions[2 * c + 1].clamp(-1.0, 1.0));
            let law = if residual {
                crate::model::formation::u_formation(i, p, &self.sc.offsets, &self.sc.graph, g.c_f) + ug + zeta[i]
            } else {
                Vec2::zeros()
            };
            let (input, u0) = match (self.opts.mode, self.opts.shield) {
                (Mode::Replace, Shield::None) => (AgentInput::Replace(a), a),
                (Mode::Residual, Shield::None) => (AgentInput::Residual(a), law + a),
                (Mode::Replace, Shield::Paper) => (AgentInput::ReplacePlusZeta(a), a + zeta[i]),
                (Mode::Residual, Shield::Paper) => unreachable!("rejected in Env::new"),
                (mode, Shield::Cbf) => {
                    let u_nom = if mode == Mode::Residual { law + a } else { a };
                    let f = cbf_filter(p[i], u_nom, &self.sc.obstacles, self.opts.cbf_margin, self.opts.cbf_kappa);
                    self.cbf_feasible[c] = f.feasible;
                    (AgentInput::Replace(f.u), f.u)
                }
            };
            effort[c] = u0.norm_squared();
            self.inputs[i] = input;
        }
        self.integ.invalidate();
        let mut min_d = std::mem::take(&mut self.scratch_min_d);
        min_d.iter_mut().for_each(|d| *d = Real::INFINITY);
        let mut watch = StepWatch { sc: &self.sc, min_d: &mut min_d, rec: self.recorder.as_mut() };
        let r = if self.integ.has_scratch() {
            self.integ.advance(&self.sc, &mut self.state, &self.inputs, &mut watch)
        } else {
            // A batch env: borrow this thread's work vectors (see `Scratch`).
            SCRATCH.with(|cell| {
                let mut s = cell.borrow_mut();
                self.integ.lend_scratch(&mut s);
                let r = self.integ.advance(&self.sc, &mut self.state, &self.inputs, &mut watch);
                self.integ.return_scratch(&mut s);
                r
            })
        };
        if r.is_ok() {
            self.cycles += 1;
            if let Some(rec) = self.recorder.as_mut() {
                rec.sample(&self.sc, self.state.step as Real * self.sc.sim().dt, &self.state.y);
            }
            for (c, e) in effort.iter().enumerate() {
                self.terms[c * N_TERMS + 3] = -self.sc.spec().reward.effort * e;
            }
            self.finish_outputs(&min_d, true, out);
        }
        self.scratch_min_d = min_d;
        self.scratch_effort = effort;
        r
    }

    /// Observations, rewards, costs, flags and reference actions at the current state.
    /// Runs `f` with the env's own output buffers as its outputs (moved out and back: no
    /// allocation).
    fn with_own_outputs<R>(&mut self, f: impl FnOnce(&mut Self, &mut AgentOutputs) -> R) -> R {
        let mut obs = std::mem::take(&mut self.obs);
        let mut rewards = std::mem::take(&mut self.rewards);
        let mut costs = std::mem::take(&mut self.costs);
        let mut clearance = std::mem::take(&mut self.clearance);
        let mut reference_action = std::mem::take(&mut self.reference_action);
        let k = self.controlled.len();
        if obs.is_empty() {
            // After `drop_own_outputs` (a batch env stepped on its own): allocate them again.
            obs = vec![0.0; k * self.obs_dim()];
            rewards = vec![0.0; k];
            costs = vec![0.0; k];
            clearance = vec![0.0; k];
            reference_action = vec![0.0; 2 * k];
        }
        let r = f(
            self,
            &mut AgentOutputs {
                obs: &mut obs,
                rewards: &mut rewards,
                costs: &mut costs,
                clearance: &mut clearance,
                reference_action: &mut reference_action,
            },
        );
        self.obs = obs;
        self.rewards = rewards;
        self.costs = costs;
        self.clearance = clearance;
        self.reference_action = reference_action;
        r
    }

    fn finish_outputs(&mut self, min_d: &[Real], stepped: bool, out: &mut AgentOutputs) {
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
        // Eq. (6) once for all agents; eq. (2) per agent below.
        let g = &self.sc.gains;
        let ug = u_group(p_cen, l.gamma_of(y), self.sc.goal, g.c_p, g.c_i);
        let zeta = l.zetas(y);
        // One pass over each agent's edges gives its formation reward, its eq. (3) term and
        // (when every agent is controlled) the formation error; same arithmetic as
        // `u_formation` and `formation_error`, so the same bits.
        let mut ferr_seen: Real = 0.0;
        for (c, &i) in self.controlled.iter().enumerate() {
            let mut fe = 0.0;
            let mut acc = Vec2::zeros();
            for (j, wij) in self.sc.graph.neighbours(i) {
                let e = (p[j] - p[i]) - (self.sc.offsets[j] - self.sc.offsets[i]);
                let en = e.norm();
                fe += en;
                ferr_seen = ferr_seen.max(en);
                acc += wij * e;
            }
            let t = &mut self.terms[c * N_TERMS..(c + 1) * N_TERMS];
            if stepped {
                t[0] = -w.formation * fe;
                t[1] = -w.centroid * cen_d;
                t[2] = w.progress * progress;
                t[4] = if min_d[i] < 0.0 { -w.collision } else { 0.0 };
            } else {
                t.iter_mut().for_each(|x| *x = 0.0);
            }
            out.rewards[c] = t.iter().sum();
            out.clearance[c] = min_d[i];
            out.costs[c] = if min_d[i] < self.opts.cost_margin { 1.0 } else { 0.0 };
            let law = g.c_f * acc + ug + zeta[i];
            let u = law / self.opts.u_max;
            out.reference_action[2 * c] = u.x;
            out.reference_action[2 * c + 1] = u.y;
        }
        let ferr = if self.controlled.len() == n {
            ferr_seen
        } else {
            crate::model::formation::formation_error(p, &self.sc.offsets, &self.sc.graph)
        };
        self.success = ferr < self.opts.success_tol && cen_d < self.opts.success_tol;
        if stepped {
            self.terminated = (self.opts.terminate_on_collision && self.collision)
                || (self.opts.terminate_on_success && self.success);
            self.truncated = !self.terminated && self.cycles >= self.max_cycles;
        }
        self.write_obs(out.obs);
    }

    fn write_obs(&mut self, obs: &mut [f32]) {
        let n = self.sc.num_agents();
        let l = Layout { n };
        let y = &self.state.y;
        let p = l.p(y);
        let zeta = l.zetas(y);
        let g = &self.sc.gains;
        let ug = u_group(centroid(p), l.gamma_of(y), self.sc.goal, g.c_p, g.c_i);
        let dim = self.obs_dim();
        let kobs = self.opts.k_obstacles;
        let mut near = std::mem::take(&mut self.scratch_near);
        for (c, &i) in self.controlled.iter().enumerate() {
            // Every slot is written below (debug-asserted), so no zeroing first.
            let o = &mut obs[c * dim..(c + 1) * dim];
            let mut w = 0;
            let mut put = |o: &mut [f32], v: Real| {
                o[w] = (v as f32).clamp(-OBS_BOUND, OBS_BOUND);
                w += 1;
            };
            put(o, zeta[i].x);
            put(o, zeta[i].y);
            put(o, ug.x);
            put(o, ug.y);
            let mut slots = 0;
            for (j, _) in self.sc.graph.neighbours(i) {
                let r = p[j] - p[i];
                let d = self.sc.offsets[j] - self.sc.offsets[i];
                for v in [r.x, r.y, d.x, d.y, zeta[j].x, zeta[j].y, 1.0] {
                    put(o, v);
                }
                slots += 1;
            }
            for _ in slots..self.max_degree {
                for _ in 0..7 {
                    put(o, 0.0);
                }
            }
            near.clear();
            for (k, ob) in self.sc.obstacles.iter().enumerate() {
                let d = boundary_distance(p[i], ob);
                if d <= self.opts.sensing_radius {
                    near.push((d, k));
                }
            }
            near.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
            for s in 0..kobs {
                match near.get(s) {
                    Some(&(_, k)) => {
                        let v = nearest_boundary_point(p[i], &self.sc.obstacles[k]) - p[i];
                        put(o, v.x);
                        put(o, v.y);
                        put(o, 1.0);
                    }
                    None => {
                        put(o, 0.0);
                        put(o, 0.0);
                        put(o, 0.0);
                    }
                }
            }
            if self.opts.observation == ObsPreset::Global {
                for q in p {
                    put(o, q.x);
                    put(o, q.y);
                }
                for ob in &self.sc.obstacles {
                    put(o, ob.center.x);
                    put(o, ob.center.y);
                    put(o, ob.radius);
                }
            }
            debug_assert_eq!(w, dim);
        }
        self.scratch_near = near;
    }

    /// Metrics of the episode so far, as `simulate` reports them (`record_metrics` must be on).
    pub fn episode_metrics(&self) -> Option<Metrics> {
        let t_end = self.state.step as Real * self.sc.sim().dt;
        self.recorder.as_ref().map(|r| r.clone().finish(&self.sc, t_end, &self.state.y, self.integ.stats))
    }

    /// Writes the global state into `out` (length `state_dim`).
    pub fn write_state(&self, out: &mut [f32]) {
        let n = self.sc.num_agents();
        let y = &self.state.y;
        let mut w = 0;
        for v in y.iter().take(4 * n + 2) {
            out[w] = (*v as f32).clamp(-OBS_BOUND, OBS_BOUND);
            w += 1;
        }
        for v in [self.sc.goal.x, self.sc.goal.y] {
            out[w] = v as f32;
            w += 1;
        }
        for ob in &self.sc.obstacles {
            for v in [ob.center.x, ob.center.y, ob.radius] {
                out[w] = v as f32;
                w += 1;
            }
        }
    }
}

fn gauss(rng: &mut ChaCha8Rng) -> Real {
    // Box-Muller from two uniforms in (0, 1]: portable, no distribution crate needed.
    let u1: Real = 1.0 - rng.random::<Real>();
    let u2: Real = rng.random::<Real>();
    (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
}
