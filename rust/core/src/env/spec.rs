//! The env's spec: agent names, the observation layout (named blocks with offsets), the array
//! specs of observation, action and state, the reward terms and the outputs. Computed once from
//! scenario and options; every face (PettingZoo, Gymnasium, the vector env, the server, trainer
//! adapters) builds its spaces from it and from nothing else.

use serde::Serialize;

use crate::env::options::{EnvOptions, Mode, ObsPreset, Resolved, MAX_NEIGHBOUR_SLOTS};
use crate::env::outputs::{DType, Dims, FIELDS, MAX_ENV_OUTPUT_BYTES};
use crate::error::{Error, Result};
use crate::scenario::family::Family;
use crate::scenario::Scenario;

/// Observations are clipped to [-OBS_BOUND, OBS_BOUND] (the Box bounds).
pub const OBS_BOUND: f32 = 1e4;

/// A reward term; each agent's reward is the sum of the weighted terms.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Term {
    /// -sum over the agent's edges of the formation error.
    Formation,
    /// -||p_cen - goal|| (shared).
    Centroid,
    /// The decrease of that distance over the step (shared).
    Progress,
    /// -||u_i||^2.
    Effort,
    /// -1 when the agent was inside an obstacle during the step.
    Collision,
    /// +1 on a step that ends in success (shared).
    Success,
}

impl Term {
    /// All terms, in column order.
    pub const ALL: [Term; 6] =
        [Term::Formation, Term::Centroid, Term::Progress, Term::Effort, Term::Collision, Term::Success];
    /// Number of terms.
    pub const COUNT: usize = Term::ALL.len();

    /// Name in infos (`reward/<name>`) and in the scenario's `reward` section.
    pub fn name(self) -> &'static str {
        match self {
            Term::Formation => "formation",
            Term::Centroid => "centroid",
            Term::Progress => "progress",
            Term::Effort => "effort",
            Term::Collision => "collision",
            Term::Success => "success",
        }
    }
}

/// Shape, type and bounds of one array (per env, per agent where it says so).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ArraySpec {
    pub name: String,
    pub shape: Vec<usize>,
    /// NumPy's name of the element type.
    pub dtype: &'static str,
    /// Elementwise bounds (None: unbounded).
    pub low: Option<f64>,
    pub high: Option<f64>,
    /// Whether the first axis is the controlled agents (an output per agent).
    pub per_agent: bool,
    pub doc: String,
}

/// What a block of the observation holds.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BlockKind {
    Zeta,
    UGroup,
    Neighbours,
    Obstacles,
    Positions,
    ObstacleGeometry,
}

impl BlockKind {
    /// The block's name in the spec.
    pub fn name(self) -> &'static str {
        match self {
            BlockKind::Zeta => "zeta",
            BlockKind::UGroup => "u_group",
            BlockKind::Neighbours => "neighbours",
            BlockKind::Obstacles => "obstacles",
            BlockKind::Positions => "positions",
            BlockKind::ObstacleGeometry => "obstacle_geometry",
        }
    }
}

/// One named block of an agent's observation.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ObsBlock {
    #[serde(skip)]
    pub kind: BlockKind,
    pub name: &'static str,
    /// Index of its first value in the observation.
    pub offset: usize,
    /// Repeated slots (1 for a plain block).
    pub slots: usize,
    /// The values of one slot, with their lengths.
    pub slot: &'static [(&'static str, usize)],
    pub doc: &'static str,
}

impl ObsBlock {
    /// Values in one slot.
    pub fn slot_len(&self) -> usize {
        values(self.slot)
    }
    /// Values in the block.
    pub fn len(&self) -> usize {
        self.slots * self.slot_len()
    }
    /// Whether the block is empty (no slots).
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// Its range in the observation.
    pub fn range(&self) -> std::ops::Range<usize> {
        self.offset..self.offset + self.len()
    }
}

/// Slot of a neighbour: p_j - p_i, p*_j - p*_i, zeta_j, mask.
pub(crate) const NEIGHBOUR_SLOT: &[(&str, usize)] = &[("rel_position", 2), ("rel_offset", 2), ("zeta", 2), ("mask", 1)];
/// Slot of a sensed obstacle: p*_{i,k} - p_i (eq. (9)), mask.
pub(crate) const OBSTACLE_SLOT: &[(&str, usize)] = &[("rel_boundary_point", 2), ("mask", 1)];
/// Values in a neighbour's and an obstacle's slot (each written as one fixed-size array).
pub(crate) const NEIGHBOUR_LEN: usize = values(NEIGHBOUR_SLOT);
pub(crate) const OBSTACLE_LEN: usize = values(OBSTACLE_SLOT);

/// Values in a slot: the sum of its fields' lengths (const, for the writer's array sizes).
const fn values(slot: &[(&str, usize)]) -> usize {
    let (mut i, mut sum) = (0, 0);
    while i < slot.len() {
        sum += slot[i].1;
        i += 1;
    }
    sum
}

/// The observation layout: blocks in order, each at its offset.
pub(crate) fn obs_blocks(
    max_degree: usize,
    k_obstacles: usize,
    preset: ObsPreset,
    n: usize,
    m: usize,
) -> Vec<ObsBlock> {
    let mut blocks = Vec::new();
    let mut offset = 0;
    let mut push = |kind: BlockKind, slots, slot, doc| {
        let b = ObsBlock { kind, name: kind.name(), offset, slots, slot, doc };
        offset += b.len();
        blocks.push(b);
    };
    push(BlockKind::Zeta, 1, &[("zeta", 2)], "own avoidance state zeta_i (eq. (10))");
    push(BlockKind::UGroup, 1, &[("u_group", 2)], "the broadcast group command u_g (eq. (6))");
    push(
        BlockKind::Neighbours,
        max_degree,
        NEIGHBOUR_SLOT,
        "per neighbour slot (graph order, zero-padded to the maximum degree)",
    );
    push(
        BlockKind::Obstacles,
        k_obstacles,
        OBSTACLE_SLOT,
        "per sensed obstacle, nearest first within sensing_radius, zero-padded",
    );
    if preset == ObsPreset::Global {
        push(BlockKind::Positions, n, &[("position", 2)], "absolute positions of all robots");
        push(BlockKind::ObstacleGeometry, m, &[("center", 2), ("radius", 1)], "obstacle centres and radii");
    }
    blocks
}

/// Everything a face needs to build its spaces and to name what a step returns.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct EnvSpec {
    /// PettingZoo names of the controlled robots (`agent_i`, i the robot index).
    pub agents: Vec<String>,
    /// Robot indices of the agents.
    pub controlled: Vec<usize>,
    /// Robots in the scenario (controlled or not).
    pub num_robots: usize,
    pub num_obstacles: usize,
    /// Env step, seconds.
    pub dt: f64,
    /// Truncation horizon, steps.
    pub max_cycles: usize,
    /// One agent's observation: blocks in order.
    pub obs_blocks: Vec<ObsBlock>,
    /// One agent's observation (obs_dim,).
    pub observation: ArraySpec,
    /// One agent's action (2,): a velocity in units of u_max.
    pub action: ArraySpec,
    /// The global state (state_dim,).
    pub state: ArraySpec,
    /// Reward term names, in the column order of `reward_terms`.
    pub reward_terms: Vec<&'static str>,
    /// Every output of a step, per env (a batch adds a leading B axis).
    pub outputs: Vec<ArraySpec>,
}

/// A family's first layout (`sample(0)`, what an env starts on) and the neighbour slots its
/// observation has: as many as any of the family's graphs can need.
pub(crate) fn family_layout(family: &Family) -> Result<(Scenario, usize)> {
    let (_, _, deg) = family.fixed_shape()?;
    let first = family.sample(0)?.scenario;
    let max_degree = first.graph.max_degree().max(deg);
    Ok((first, max_degree))
}

impl EnvSpec {
    /// The spec of an env of `sc` with `opts`, without building the env: the same value and
    /// the same errors (options, output size) as `Env::new(sc, opts)?.spec()`.
    pub fn of_scenario(sc: &Scenario, opts: &EnvOptions) -> Result<Self> {
        EnvSpec::build(sc, opts, &opts.resolve(sc)?, sc.graph.max_degree())
    }

    /// The spec of the envs of a family (every layout has it), as `Env::from_family` gives.
    pub fn of_family(family: &Family, opts: &EnvOptions) -> Result<Self> {
        let (first, max_degree) = family_layout(family)?;
        EnvSpec::build(&first, opts, &opts.resolve(&first)?, max_degree)
    }

    /// The spec from resolved options; an env whose outputs are over the size limit is refused.
    /// `max_degree` is the most neighbours the scenario's (or family's) graphs give a robot;
    /// `neighbour_slots` may only raise it.
    pub(crate) fn build(sc: &Scenario, opts: &EnvOptions, r: &Resolved, max_degree: usize) -> Result<Self> {
        let max_degree = match opts.neighbour_slots {
            None => max_degree,
            Some(s) if s >= max_degree && s <= MAX_NEIGHBOUR_SLOTS => s,
            Some(s) => {
                return Err(Error::options(
                    "neighbour_slots",
                    format!(
                        "must be in [{max_degree}, {MAX_NEIGHBOUR_SLOTS}] (the graph's maximum degree is {max_degree}), got {s}"
                    ),
                ))
            }
        };
        let (n, m) = (sc.num_agents(), sc.num_obstacles());
        let blocks = obs_blocks(max_degree, r.k_obstacles, opts.observation, n, m);
        let spec = EnvSpec::new(&r.controlled, n, m, sc.sim().dt, r.max_cycles, blocks, opts.mode);
        let bytes = spec.dims().bytes();
        if bytes > MAX_ENV_OUTPUT_BYTES {
            return Err(Error::limit(
                "scenario",
                format!(
                    "one env's outputs need {bytes} bytes (observation {} x {} floats), over the limit of {}",
                    r.controlled.len(),
                    spec.obs_dim(),
                    MAX_ENV_OUTPUT_BYTES
                ),
            ));
        }
        Ok(spec)
    }

    /// The spec of an env with `controlled` robots, the given observation blocks and sizes.
    pub(crate) fn new(
        controlled: &[usize],
        n: usize,
        m: usize,
        dt: f64,
        max_cycles: usize,
        obs_blocks: Vec<ObsBlock>,
        mode: Mode,
    ) -> Self {
        let obs_dim = obs_blocks.last().map_or(0, |b| b.offset + b.len());
        let state_dim = state_dim(n, m);
        let dims = Dims { k: controlled.len(), n, obs: obs_dim, state: state_dim, terms: Term::COUNT };
        let bound = OBS_BOUND as f64;
        let outputs = FIELDS
            .iter()
            .map(|f| {
                let (low, high) = match f.name {
                    "obs" | "state" => (Some(-bound), Some(bound)),
                    "cost" => (Some(0.0), Some(1.0)),
                    _ if f.dtype == DType::Bool => (Some(0.0), Some(1.0)),
                    _ => (None, None),
                };
                ArraySpec {
                    name: f.name.to_string(),
                    shape: dims.shape(f.dims),
                    dtype: f.dtype.name(),
                    low,
                    high,
                    per_agent: f.dims.first() == Some(&crate::env::outputs::Dim::K),
                    doc: f.doc.to_string(),
                }
            })
            .collect();
        EnvSpec {
            agents: controlled.iter().map(|i| format!("agent_{i}")).collect(),
            controlled: controlled.to_vec(),
            num_robots: n,
            num_obstacles: m,
            dt,
            max_cycles,
            observation: ArraySpec {
                name: "observation".into(),
                shape: vec![obs_dim],
                dtype: "float32",
                low: Some(-bound),
                high: Some(bound),
                per_agent: false,
                doc: "one agent's observation (see obs_blocks)".into(),
            },
            action: ArraySpec {
                name: "action".into(),
                shape: vec![2],
                dtype: "float32",
                low: Some(-1.0),
                high: Some(1.0),
                per_agent: false,
                doc: match mode {
                    Mode::Replace => "one agent's velocity in units of u_max",
                    Mode::Residual => "one agent's velocity added to the paper's u_i, in units of residual_scale",
                    Mode::Steer => "[turn, scale] of the agent's avoidance term zeta_i: a0 quarter turns, times 1 + a1",
                    Mode::Saturate => {
                        "[turn, cap] of the agent's avoidance term zeta_i within R_safe of an obstacle: a0 quarter \
                         turns, its length capped at zeta_limit x 4^a1 (elsewhere zeta_limit)"
                    }
                    Mode::Brace => {
                        "[stiffness, pace]: the agent's formation term times 4^a0 (bounded so that the \
                         formation loop stays stable at the env step), the coordinator's command and the capped \
                         avoidance term times the group's pace, the least 4^min(0, a1) of its robots"
                    }
                }
                .to_owned()
                    + " (clipped to the box; non-finite is an error)",
            },
            state: ArraySpec {
                name: "state".into(),
                shape: vec![state_dim],
                dtype: "float32",
                low: Some(-bound),
                high: Some(bound),
                per_agent: false,
                doc: "p (2N), zeta (2N), gamma (2), goal (2), obstacles (3m)".into(),
            },
            obs_blocks,
            reward_terms: Term::ALL.iter().map(|t| t.name()).collect(),
            outputs,
        }
    }

    /// Length of one agent's observation.
    pub fn obs_dim(&self) -> usize {
        self.observation.shape[0]
    }
    /// Length of the global state.
    pub fn state_dim(&self) -> usize {
        self.state.shape[0]
    }
    /// Sizes of one env's outputs.
    pub fn dims(&self) -> Dims {
        Dims {
            k: self.controlled.len(),
            n: self.num_robots,
            obs: self.obs_dim(),
            state: self.state_dim(),
            terms: Term::COUNT,
        }
    }
    /// The block named `name`.
    pub fn block(&self, name: &str) -> Option<&ObsBlock> {
        self.obs_blocks.iter().find(|b| b.name == name)
    }
    /// The spec as JSON text (for the binding and the server).
    pub fn to_json(&self) -> String {
        // Serialising plain data with string keys cannot fail.
        serde_json::to_string(self).expect("EnvSpec serialises")
    }
}

/// Length of the global state: p (2N), zeta (2N), gamma (2), goal (2), obstacles (3m).
pub(crate) fn state_dim(n: usize, m: usize) -> usize {
    4 * n + 4 + 3 * m
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn blocks_tile_the_observation() {
        let blocks = obs_blocks(2, 2, ObsPreset::Global, 3, 2);
        let mut end = 0;
        for b in &blocks {
            assert_eq!(b.offset, end, "{} starts at {}", b.name, b.offset);
            end += b.len();
        }
        // zeta 2 + u_g 2 + 2 neighbours x 7 + 2 obstacles x 3 + 3 positions x 2 + 2 x 3.
        assert_eq!(end, 2 + 2 + 14 + 6 + 6 + 6);
        let spec = EnvSpec::new(&[0, 2], 3, 2, 0.01, 100, blocks, Mode::Replace);
        assert_eq!(spec.obs_dim(), 36);
        assert_eq!(spec.agents, ["agent_0", "agent_2"]);
        let obs = spec.outputs.iter().find(|o| o.name == "obs").unwrap();
        assert_eq!(obs.shape, [2, 36]);
    }

    #[test]
    fn the_public_constructors_give_the_env_spec() {
        use crate::env::Env;
        use crate::scenario::builtin;
        let opts: EnvOptions = serde_json::from_str(r#"{"controlled": [0, 2], "observation": "global"}"#).unwrap();
        for name in ["paper_fig1_v0", "paper_fig2_v0"] {
            let sc = builtin::load(name).unwrap();
            let env = Env::new(sc.clone(), opts.clone()).unwrap();
            assert_eq!(&EnvSpec::of_scenario(&sc, &opts).unwrap(), env.spec(), "{name}");
        }
        let mut fixed = 0;
        for name in builtin::family_names() {
            let family = builtin::family(name).unwrap();
            match Env::from_family(std::sync::Arc::new(family.clone()), EnvOptions::default()) {
                Ok(env) => {
                    assert_eq!(&EnvSpec::of_family(&family, &EnvOptions::default()).unwrap(), env.spec(), "{name}");
                    fixed += 1;
                }
                Err(e) => assert_eq!(EnvSpec::of_family(&family, &EnvOptions::default()).unwrap_err(), e, "{name}"),
            }
        }
        assert!(fixed > 0, "no family of a fixed shape among the built-ins");
        let bad: EnvOptions = serde_json::from_str(r#"{"controlled": [7]}"#).unwrap();
        let sc = builtin::load("paper_fig1_v0").unwrap();
        assert_eq!(
            EnvSpec::of_scenario(&sc, &bad).unwrap_err(),
            Env::new(sc, bad).err().unwrap(),
            "the same error as building the env"
        );
    }
}
