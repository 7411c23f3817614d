//! Scenario files (`envs/*.json`): the public format, parsed and validated here only.
//!
//! Flow: JSON text (or any serde source) -> [`ScenarioSpec`] (serde, unknown fields are errors)
//! -> [`Scenario::new`] (validation; messages name the field path and the value).

pub mod builtin;
pub mod family;

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::model::graph::Graph;
use crate::{Real, Vec2};

/// One robot's initial state.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AgentSpec {
    /// Initial position p_i(0).
    pub position: [Real; 2],
    /// Initial avoidance state zeta_i(0) of eq. (10); default zero.
    #[serde(default)]
    pub zeta: [Real; 2],
}

/// Desired formation p*: one offset per agent; only differences p*_j - p*_i matter.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FormationSpec {
    /// Desired position p*_i of each agent, one per agent; only the differences p*_j - p*_i matter.
    pub offsets: Vec<[Real; 2]>,
}

/// Undirected formation graph; `weights` default to 1.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GraphSpec {
    /// Undirected edges [i, j] between agent indices: connected, no self-loops or duplicates.
    pub edges: Vec<[usize; 2]>,
    /// Weight w_ij of each edge in eq. (3), in the order of `edges`; default 1 each.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub weights: Option<Vec<Real>>,
}

/// A circular obstacle O_k: centre c_k (the paper's p^obs_k) and radius R_k.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ObstacleSpec {
    /// Centre c_k, metres.
    pub center: [Real; 2],
    /// Radius R_k, metres.
    pub radius: Real,
}

/// Gains of the combined law, with the paper's symbols.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Gains {
    /// Formation gain c_f of eq. (3), > 0.
    pub c_f: Real,
    /// Proportional group gain c_P of eq. (6), > 0.
    pub c_p: Real,
    /// Integral group gain c_I of eq. (6), >= 0 (0 switches the integral action off).
    pub c_i: Real,
    /// Barrier gain c_alpha of eq. (8), > 0.
    pub c_alpha: Real,
    /// Diffusion gain c_zeta of eq. (10), > 0.
    pub c_zeta: Real,
}

/// Which integrator steps the closed loop.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Method {
    /// Classic RK4 at a fixed substep dt / substeps, with annulus crossings located.
    #[default]
    Rk4,
    /// Dormand-Prince 5(4), error-controlled, with annulus crossings located (reference quality).
    Dopri5,
}

/// Time stepping. Defaults: dt 0.01 s, t_final 30 s, rk4 with 8 substeps (h = 1.25 ms: error
/// < 1e-5, the docs' Accuracy page).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SimSpec {
    /// Env step / output sample period, seconds.
    pub dt: Real,
    /// Horizon, seconds; a multiple of dt.
    pub t_final: Real,
    /// Integrator.
    pub integrator: Method,
    /// RK4 substeps per env step (rk4 only).
    pub substeps: u32,
    /// Relative tolerance (dopri5 only).
    pub rtol: Real,
    /// Absolute tolerance (dopri5 only).
    pub atol: Real,
    /// Crossings located per substep (rk4) or per env step (dopri5) before the rest of it is
    /// integrated with the switch evaluated at each stage: bounds the work in a sliding mode.
    pub max_events: u32,
    /// How `simulate` applies the law: `continuous` (the paper's ODE) or `zero_order_hold`
    /// (u_i computed at each env step and held over it, as a digital controller or an env
    /// policy that returns the reference action does).
    pub law_sampling: LawSampling,
    /// Work budget: right-hand-side evaluations allowed in one env step, by either integrator
    /// (default 200,000, over 20x the most any shipped scenario or family layout uses, 8,743,
    /// `dev/rust/src/bin/work_per_step.rs`). A step that needs more fails with a `Diverged` error
    /// naming this setting: a stiff or ill-posed setting (e.g. `gains.c_f = 1e9` under dopri5)
    /// fails in well under a second instead of running for hours.
    pub max_rhs_evals: u64,
    /// Take an env step in closed form when no robot can reach a safe annulus within it (the
    /// closed loop is linear there; default true), integrate sliding motion on a rim as its
    /// Filippov solution, and give dopri5 twice RK4's crossing budget per substep. Off, every step
    /// is integrated by `integrator` with crossings located one by one (the setting the accuracy
    /// cases are selected with).
    pub exact_free_space: bool,
    /// Set on the layouts a family draws (never needed by hand): each episode then integrates
    /// its first free steps (`integrate::exact::threshold`: 10 at N = 3, 270 at N = 10) with
    /// `integrator` before the exact step computes its matrix exponential, since the next
    /// layout's graph, and so its exponential, may be new. Written to JSON only when true.
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    pub exact_amortize: bool,
}

/// See [`SimSpec::law_sampling`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum LawSampling {
    #[default]
    Continuous,
    ZeroOrderHold,
}

impl Default for SimSpec {
    fn default() -> Self {
        SimSpec {
            dt: 0.01,
            t_final: 30.0,
            integrator: Method::Rk4,
            substeps: DEFAULT_SUBSTEPS,
            rtol: 1e-10,
            atol: 1e-12,
            max_events: 16,
            law_sampling: LawSampling::Continuous,
            max_rhs_evals: DEFAULT_MAX_RHS_EVALS,
            exact_free_space: true,
            exact_amortize: false,
        }
    }
}

/// Default of [`SimSpec::max_rhs_evals`].
pub const DEFAULT_MAX_RHS_EVALS: u64 = 200_000;

/// Default RK4 substeps per env step (see the docs' Accuracy page).
pub const DEFAULT_SUBSTEPS: u32 = 8;

/// Largest `safe_clearance_ratio` / `safe_formation_ratio` (far beyond any use).
pub const MAX_SAFE_RATIO: Real = 1e6;

/// Metric settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MetricsSpec {
    /// Converged when formation error and centroid distance are both below this, for good.
    pub converge_tol: Real,
    /// `safe_success` needs every robot's clearance to every obstacle >= this times r_safe.
    pub safe_clearance_ratio: Real,
    /// `safe_success` needs the peak formation error <= this times the formation's shortest
    /// edge (the least ||p*_j - p*_i|| over the graph's edges).
    pub safe_formation_ratio: Real,
}

impl Default for MetricsSpec {
    fn default() -> Self {
        MetricsSpec { converge_tol: 1e-3, safe_clearance_ratio: 0.5, safe_formation_ratio: 0.5 }
    }
}

/// The scenario file as written; `Serialize` gives the resolved form (defaults filled in).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScenarioSpec {
    /// Versioned name, e.g. `paper_fig1_v0`.
    pub name: String,
    /// Free text: where the numbers come from.
    #[serde(default, skip_serializing_if = "String::is_empty")]
    pub description: String,
    pub agents: Vec<AgentSpec>,
    pub formation: FormationSpec,
    pub graph: GraphSpec,
    #[serde(default)]
    pub obstacles: Vec<ObstacleSpec>,
    pub gains: Gains,
    /// Safe distance R_safe to any obstacle boundary, > 0.
    pub r_safe: Real,
    /// Where the centroid is driven (the paper's origin); default [0, 0].
    #[serde(default)]
    pub goal: [Real; 2],
    /// Initial integral state gamma(0) of eq. (6); default zero.
    #[serde(default)]
    pub gamma: [Real; 2],
    #[serde(default)]
    pub sim: SimSpec,
    #[serde(default)]
    pub metrics: MetricsSpec,
    #[serde(default)]
    pub reward: RewardSpec,
}

/// Weights of the per-agent reward terms of the env (`env.rs`); each term is reported alone.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RewardSpec {
    /// Times -sum over the agent's edges of ||(p_j - p_i) - (p*_j - p*_i)||.
    pub formation: Real,
    /// Times -||p_cen - g|| (shared).
    pub centroid: Real,
    /// Times the decrease of ||p_cen - g|| over the step (shared).
    pub progress: Real,
    /// Times -||u_i||^2 (u_i at the start of the step).
    pub effort: Real,
    /// Times -1 if the agent was inside an obstacle during the step.
    pub collision: Real,
    /// Times +1 on a step that ends in success (formation and centroid within `success_tol`).
    pub success: Real,
}

impl Default for RewardSpec {
    fn default() -> Self {
        // Chosen so that reaching the goal in formation is the best return, idling worse, and
        // crashing worst, on both paper scenarios and random_n4_v0 (tests/test_reward.py).
        RewardSpec { formation: 0.05, centroid: 0.001, progress: 1.0, effort: 1e-4, collision: 500.0, success: 50.0 }
    }
}

/// A circle in the plane, validated.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Obstacle {
    pub center: Vec2,
    pub radius: Real,
}

/// A validated scenario: the spec plus the derived data the laws need.
#[derive(Clone, Debug)]
pub struct Scenario {
    spec: ScenarioSpec,
    pub graph: Graph,
    pub offsets: Vec<Vec2>,
    pub obstacles: Vec<Obstacle>,
    pub gains: Gains,
    pub r_safe: Real,
    pub goal: Vec2,
    /// Number of env steps, t_final / dt.
    pub steps: usize,
}

/// Largest number of env steps accepted (keeps a typo in t_final from exhausting memory).
pub const MAX_STEPS: usize = 20_000_000;

fn v(a: [Real; 2]) -> Vec2 {
    Vec2::new(a[0], a[1])
}

fn finite(path: &str, x: Real) -> Result<Real> {
    if x.is_finite() {
        Ok(x)
    } else {
        Err(Error::invalid(path, format!("must be a finite number, got {x}")))
    }
}

/// Largest coordinate, offset, length or zeta value a scenario may hold, metres (m/s for
/// zeta): far beyond any layout, and small enough that distances and their squares never
/// overflow.
pub const MAX_COORDINATE: Real = 1e6;

fn finite2(path: &str, a: [Real; 2]) -> Result<Vec2> {
    for (c, x) in a.iter().enumerate() {
        if !x.is_finite() {
            return Err(Error::invalid(format!("{path}[{c}]"), format!("must be a finite number, got {x}")));
        }
        if x.abs() > MAX_COORDINATE {
            return Err(Error::invalid(
                format!("{path}[{c}]"),
                format!("must be within +-{MAX_COORDINATE:e}, got {x:e}"),
            ));
        }
    }
    Ok(v(a))
}

/// Most edges a formation graph may have (a complete graph on about 1400 agents).
pub const MAX_EDGES: usize = 1_000_000;
/// Largest gain of the law: far above any tuning, and small enough that every term stays finite.
pub const MAX_GAIN: Real = 1e9;
/// Largest magnitude of a reward weight.
pub const MAX_REWARD_WEIGHT: Real = 1e6;

/// A positive length no larger than [`MAX_COORDINATE`].
fn length(path: &str, x: Real) -> Result<Real> {
    positive(path, x)?;
    if x > MAX_COORDINATE {
        return Err(Error::invalid(path, format!("must be <= {MAX_COORDINATE:e}, got {x:e}")));
    }
    Ok(x)
}

fn positive(path: &str, x: Real) -> Result<Real> {
    finite(path, x)?;
    if x > 0.0 {
        Ok(x)
    } else {
        Err(Error::invalid(path, format!("must be > 0, got {x}")))
    }
}

/// Most RK4 substeps per env step: far above any accuracy need (h = dt / 10^4), and one step
/// still costs at most 40,000 evaluations.
pub const MAX_SUBSTEPS: u32 = 10_000;

/// Right-hand-side evaluations of one RK4 step.
const RK4_STAGES: u64 = 4;

impl SimSpec {
    /// Checks the time stepping settings (shared by scenarios and families); returns the number
    /// of env steps, t_final / dt. A count that must be positive is refused here, where it is
    /// read, rather than at the first step that would use it.
    pub fn validate(&self) -> Result<usize> {
        let dt = positive("sim.dt", self.dt)?;
        let t_final = positive("sim.t_final", self.t_final)?;
        let ratio = t_final / dt;
        if ratio > MAX_STEPS as Real {
            return Err(Error::invalid(
                "sim.t_final",
                format!("t_final / dt = {ratio:.0} steps, more than the limit of {MAX_STEPS}"),
            ));
        }
        let steps = ratio.round() as usize;
        if steps == 0 || (steps as Real * dt - t_final).abs() > 1e-9 * t_final.max(1.0) {
            return Err(Error::invalid(
                "sim.t_final",
                format!("must be a positive multiple of sim.dt = {dt}, got {t_final}"),
            ));
        }
        if self.substeps == 0 || self.substeps > MAX_SUBSTEPS {
            return Err(Error::invalid(
                "sim.substeps",
                format!("must be in 1..={MAX_SUBSTEPS}, got {}", self.substeps),
            ));
        }
        positive("sim.rtol", self.rtol)?;
        positive("sim.atol", self.atol)?;
        if self.max_events == 0 {
            return Err(Error::invalid("sim.max_events", "must be >= 1, got 0"));
        }
        if self.max_rhs_evals == 0 {
            return Err(Error::invalid("sim.max_rhs_evals", "must be >= 1, got 0"));
        }
        // A budget below one RK4 env step fails at the first step that is not exact.
        let rk4_step = RK4_STAGES * self.substeps as u64;
        if self.integrator == Method::Rk4 && self.max_rhs_evals < rk4_step {
            return Err(Error::invalid(
                "sim.max_rhs_evals",
                format!(
                    "must be >= {rk4_step} (one env step of rk4 at sim.substeps = {}: {RK4_STAGES} evaluations \
                     per substep), got {}",
                    self.substeps, self.max_rhs_evals
                ),
            ));
        }
        Ok(steps)
    }
}

impl MetricsSpec {
    /// Checks the metric settings.
    pub fn validate(&self) -> Result<()> {
        positive("metrics.converge_tol", self.converge_tol)?;
        for (name, x) in [
            ("metrics.safe_clearance_ratio", self.safe_clearance_ratio),
            ("metrics.safe_formation_ratio", self.safe_formation_ratio),
        ] {
            if !(x.is_finite() && (0.0..=MAX_SAFE_RATIO).contains(&x)) {
                return Err(Error::invalid(name, format!("must be in [0, {MAX_SAFE_RATIO}], got {x}")));
            }
        }
        Ok(())
    }
}

impl RewardSpec {
    /// Checks the reward weights: finite and within [`MAX_REWARD_WEIGHT`].
    pub fn validate(&self) -> Result<()> {
        for (name, w) in [
            ("formation", self.formation),
            ("centroid", self.centroid),
            ("progress", self.progress),
            ("effort", self.effort),
            ("collision", self.collision),
            ("success", self.success),
        ] {
            finite(&format!("reward.{name}"), w)?;
            if w.abs() > MAX_REWARD_WEIGHT {
                return Err(Error::invalid(
                    format!("reward.{name}"),
                    format!("must be within +-{MAX_REWARD_WEIGHT:e}, got {w:e}"),
                ));
            }
        }
        Ok(())
    }
}

impl ScenarioSpec {
    /// Parses JSON text; errors name the JSON path of the field.
    pub fn from_json(text: &str) -> Result<Self> {
        crate::error::parse_json(text, "scenario")
    }
}

impl Scenario {
    /// Parses and validates JSON text.
    pub fn from_json(text: &str) -> Result<Self> {
        Scenario::new(ScenarioSpec::from_json(text)?)
    }

    /// Validates a spec. Each rule's message names the field and the value.
    pub fn new(mut spec: ScenarioSpec) -> Result<Self> {
        if spec.name.trim().is_empty() {
            return Err(Error::invalid("name", "must not be empty"));
        }
        let n = spec.agents.len();
        if n == 0 {
            return Err(Error::invalid("agents", "must list at least one agent"));
        }
        let mut p0 = Vec::with_capacity(n);
        for (i, a) in spec.agents.iter().enumerate() {
            p0.push(finite2(&format!("agents[{i}].position"), a.position)?);
            finite2(&format!("agents[{i}].zeta"), a.zeta)?;
        }
        if spec.formation.offsets.len() != n {
            return Err(Error::invalid(
                "formation.offsets",
                format!("expected {n} offsets (one per agent), got {}", spec.formation.offsets.len()),
            ));
        }
        let offsets = spec
            .formation
            .offsets
            .iter()
            .enumerate()
            .map(|(i, &o)| finite2(&format!("formation.offsets[{i}]"), o))
            .collect::<Result<Vec<_>>>()?;
        let weights = match &spec.graph.weights {
            Some(w) if w.len() != spec.graph.edges.len() => {
                return Err(Error::invalid(
                    "graph.weights",
                    format!("expected {} weights (one per edge), got {}", spec.graph.edges.len(), w.len()),
                ))
            }
            Some(w) => {
                // Bounded as the gains are: c_f w_ij e must stay finite.
                if let Some((e, x)) = w.iter().enumerate().find(|(_, x)| **x > MAX_GAIN) {
                    return Err(Error::invalid(
                        format!("graph.weights[{e}]"),
                        format!("must be <= {MAX_GAIN:e}, got {x:e}"),
                    ));
                }
                w.clone()
            }
            None => vec![1.0; spec.graph.edges.len()],
        };
        if spec.graph.edges.len() > MAX_EDGES {
            return Err(Error::invalid(
                "graph.edges",
                format!("{} edges is over the limit of {MAX_EDGES}", spec.graph.edges.len()),
            ));
        }
        if n > 1 && spec.graph.edges.is_empty() {
            return Err(Error::invalid("graph.edges", format!("is empty, but {n} agents need a connected graph")));
        }
        let graph = Graph::new(n, &spec.graph.edges, &weights)?;
        spec.graph.weights = Some(weights);

        let g = spec.gains;
        positive("gains.c_f", g.c_f)?;
        positive("gains.c_p", g.c_p)?;
        finite("gains.c_i", g.c_i)?;
        if g.c_i < 0.0 {
            return Err(Error::invalid("gains.c_i", format!("must be >= 0, got {}", g.c_i)));
        }
        positive("gains.c_alpha", g.c_alpha)?;
        positive("gains.c_zeta", g.c_zeta)?;
        for (name, x) in [("c_f", g.c_f), ("c_p", g.c_p), ("c_i", g.c_i), ("c_alpha", g.c_alpha), ("c_zeta", g.c_zeta)]
        {
            if x > MAX_GAIN {
                return Err(Error::invalid(format!("gains.{name}"), format!("must be <= {MAX_GAIN:e}, got {x:e}")));
            }
        }
        let r_safe = length("r_safe", spec.r_safe)?;
        let goal = finite2("goal", spec.goal)?;
        finite2("gamma", spec.gamma)?;

        let mut obstacles = Vec::with_capacity(spec.obstacles.len());
        for (k, o) in spec.obstacles.iter().enumerate() {
            let center = finite2(&format!("obstacles[{k}].center"), o.center)?;
            let radius = length(&format!("obstacles[{k}].radius"), o.radius)?;
            obstacles.push(Obstacle { center, radius });
        }
        for (i, p) in p0.iter().enumerate() {
            for (k, o) in obstacles.iter().enumerate() {
                let dist = (p - o.center).norm();
                if dist <= o.radius {
                    return Err(Error::invalid(
                        format!("agents[{i}].position"),
                        format!(
                            "agent {i} at [{}, {}] starts inside obstacles[{k}] (center [{}, {}], radius {}): \
                             distance to the centre {dist:.6} <= radius",
                            p.x, p.y, o.center.x, o.center.y, o.radius
                        ),
                    ));
                }
            }
        }

        let steps = spec.sim.validate()?;
        spec.metrics.validate()?;
        spec.reward.validate()?;

        Ok(Scenario { graph, offsets, obstacles, gains: g, r_safe, goal, steps, spec })
    }

    /// The resolved spec (defaults filled in), as stored next to every run.
    pub fn spec(&self) -> &ScenarioSpec {
        &self.spec
    }

    /// The resolved scenario as pretty JSON.
    pub fn to_json(&self) -> String {
        // Serialising plain data with finite floats cannot fail.
        serde_json::to_string_pretty(&self.spec).expect("validated spec serialises")
    }

    /// Number of agents N.
    pub fn num_agents(&self) -> usize {
        self.spec.agents.len()
    }

    /// Number of obstacles m.
    pub fn num_obstacles(&self) -> usize {
        self.obstacles.len()
    }

    /// Name of the scenario.
    pub fn name(&self) -> &str {
        &self.spec.name
    }

    /// Time stepping settings.
    pub fn sim(&self) -> &SimSpec {
        &self.spec.sim
    }

    /// Convergence tolerance of the metrics.
    pub fn converge_tol(&self) -> Real {
        self.spec.metrics.converge_tol
    }

    /// Initial positions.
    pub fn initial_positions(&self) -> Vec<Vec2> {
        self.spec.agents.iter().map(|a| v(a.position)).collect()
    }

    /// Initial zeta.
    pub fn initial_zeta(&self) -> Vec<Vec2> {
        self.spec.agents.iter().map(|a| v(a.zeta)).collect()
    }

    /// Initial gamma.
    pub fn initial_gamma(&self) -> Vec2 {
        v(self.spec.gamma)
    }
}
