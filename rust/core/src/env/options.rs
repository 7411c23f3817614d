//! Env options (the keyword arguments of `parallel_env`) and their validation.

use serde::{Deserialize, Deserializer, Serialize};

use crate::error::{Error, Result};
use crate::scenario::Scenario;
use crate::Real;

/// How a controlled agent's action becomes u_i.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Mode {
    /// u_i = u_max * action.
    #[default]
    Replace,
    /// u_i = the paper's u_i (eq. (2)) + residual_scale * action (`residual_scale` defaults to
    /// u_max).
    Residual,
    /// The paper's u_i (eq. (2)) with its avoidance term zeta_i (eq. (11)) turned by
    /// action[0] * 90 degrees and scaled by 1 + action[1]:
    /// u_i = uf_i + ug + (1 + a1) R(a0 pi/2) zeta_i. A zero action is the law; a turn lets a robot
    /// slide round an obstacle where the law's terms cancel (its deadlocks); a1 = -1 drops the
    /// term (then only a shield avoids).
    Steer,
    /// The paper's u_i with its avoidance term zeta_i (eq. (11)) capped in length at
    /// `zeta_limit` x 4^action[1] m/s and turned by action[0] * 90 degrees:
    /// u_i = uf_i + ug + R(a0 pi/2) zeta_i min(1, S / |zeta_i|), S = zeta_limit 4^a1, while the
    /// robot is within R_safe of an obstacle (where eq. (8) acts); elsewhere the action is
    /// ignored and S = zeta_limit. The cap keeps zeta_i's diffused push (the group avoids
    /// together, in formation) but not the wind-up that deadlocks the law; a zero action is the
    /// law with the cap at `zeta_limit`. At the goal the diffused zeta settles to a common bias
    /// that the integral term cancels: robots that turned or capped it differently there would
    /// hold the formation off its shape, so the goal (outside every annulus) is the rule's.
    Saturate,
    /// The paper's u_i with zeta_i capped at `zeta_limit` (mode `saturate`'s zero action), its
    /// formation term (eq. (3)) stiffened by k_i = 4^action[0] (at most 4, less where the formation
    /// loop held over dt would overshoot: 1.5 / (dt c_f lambda_max(L)), at least 1) and
    /// the rest slowed by a pace the group shares, s = min over the controlled robots of
    /// 4^min(0, action[1]) in [1/4, 1]: u_i = k_i uf_i + s (ug + zeta_i min(1, zeta_limit /
    /// |zeta_i|)). Neither moves the law's equilibrium (in formation, at the goal): k_i scales a
    /// term that is zero there, and one s for every robot slows the group without pulling it out
    /// of shape. A stiffer formation keeps its shape against the shield's and the barrier's push
    /// on one robot; a slower group gives a robot that meets an obstacle time, so that its
    /// neighbours do not run on. A zero action is mode `saturate`'s, bit for bit.
    Brace,
}

/// Safety layer on top of the mode.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Shield {
    /// The mode's u_i as it is.
    #[default]
    None,
    /// Adds the paper's avoidance term zeta_i (eqs. (10), (11)) to the policy's u_i (replace only).
    Paper,
    /// CBF-QP filter of u_i (`model::shield`): the u closest to the mode's u_i with
    /// dh_k/dt >= -cbf_kappa h_k for every obstacle k, h_k = ||p_i - c_k|| - R_k - cbf_margin;
    /// u_i is then held over the env step, which keeps h_k >= 0 for cbf_kappa dt <= 1.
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

/// `shield: null` (Python's None) means no shield.
fn shield_or_null<'de, D: Deserializer<'de>>(d: D) -> std::result::Result<Shield, D::Error> {
    Ok(Option::<Shield>::deserialize(d)?.unwrap_or_default())
}

/// Env options (the keyword arguments of `parallel_env`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EnvOptions {
    /// Robots driven by the policy (indices); default all.
    pub controlled: Option<Vec<usize>>,
    pub mode: Mode,
    #[serde(deserialize_with = "shield_or_null")]
    pub shield: Shield,
    /// Speed of a unit action, m/s.
    pub u_max: Real,
    /// Modes `saturate` and `brace`: the cap on zeta_i's length in u_i at a zero action, m/s.
    pub zeta_limit: Real,
    /// Speed of a unit residual action in mode `residual`, m/s; default `u_max`. The paper's
    /// own u_i is about 0.1 u_max, so a smaller scale keeps exploration near the law.
    pub residual_scale: Option<Real>,
    /// Env steps (of dt each) an action is held for: one `step` then advances
    /// `action_repeat * dt`, exactly as that many `step` calls with the same action would,
    /// with rewards (and reward terms) summed, costs, collision and shield corrections their
    /// maximum, clearance its minimum, and stopping at the episode's end.
    pub action_repeat: usize,
    pub observation: ObsPreset,
    /// Obstacles observed per agent (nearest first, within `sensing_radius`); default
    /// min(2, number of obstacles), at most the number of obstacles.
    pub k_obstacles: Option<usize>,
    /// Neighbour slots in the observation (zero-padded), at least the graph's maximum degree
    /// (a family's: the most its graphs can need); default that degree. A fixed count gives
    /// every layout of a family whose graphs vary one observation size.
    pub neighbour_slots: Option<usize>,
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
    /// Keep the run's metrics (as `simulate` reports them).
    pub record_metrics: bool,
}

impl Default for EnvOptions {
    fn default() -> Self {
        EnvOptions {
            controlled: None,
            mode: Mode::Replace,
            shield: Shield::None,
            u_max: 10.0,
            zeta_limit: 16.0,
            residual_scale: None,
            action_repeat: 1,
            observation: ObsPreset::Local,
            k_obstacles: None,
            neighbour_slots: None,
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

/// Largest length, speed or tolerance option (m, m/s), as the scenario's coordinates.
pub const MAX_OPTION: Real = crate::scenario::MAX_COORDINATE;
/// Smallest speed option (`u_max`, `residual_scale`), m/s: actions are divided by it.
pub const MIN_SPEED: Real = 1e-6;

/// Largest `action_repeat`: 1e4 steps (100 s at dt = 10 ms) per decision.
pub const MAX_ACTION_REPEAT: usize = 10_000;

/// Most neighbour slots an observation may have (`neighbour_slots`).
pub const MAX_NEIGHBOUR_SLOTS: usize = 10_000;

/// Longest episode an env accepts, steps (`max_cycles`): 1e9 steps is 115 days at dt = 10 ms.
pub const MAX_CYCLES: usize = 1_000_000_000;

/// What the options resolve to on a scenario.
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct Resolved {
    pub controlled: Vec<usize>,
    pub k_obstacles: usize,
    pub max_cycles: usize,
}

impl EnvOptions {
    /// Checks the options against a scenario; errors name the option (`options.u_max: ...`).
    pub(crate) fn resolve(&self, sc: &Scenario) -> Result<Resolved> {
        let n = sc.num_agents();
        let controlled = match &self.controlled {
            None => (0..n).collect::<Vec<_>>(),
            Some(c) => {
                if c.is_empty() {
                    return Err(Error::options("controlled", "must name at least one agent"));
                }
                let mut seen = vec![false; n];
                for &i in c {
                    if i >= n {
                        return Err(Error::options("controlled", format!("agent {i} does not exist ({n} agents)")));
                    }
                    if seen[i] {
                        return Err(Error::options("controlled", format!("agent {i} listed twice")));
                    }
                    seen[i] = true;
                }
                let mut c = c.clone();
                c.sort_unstable();
                c
            }
        };
        // Bounds far outside any use, so that every output stays finite.
        let speed = |name: &str, x: Real| {
            if x.is_finite() && (MIN_SPEED..=MAX_OPTION).contains(&x) {
                Ok(())
            } else {
                Err(Error::options(name, format!("must be in [{MIN_SPEED:e}, {MAX_OPTION:e}], got {x:e}")))
            }
        };
        let pos = |name: &str, x: Real| {
            if x.is_finite() && x > 0.0 && x <= MAX_OPTION {
                Ok(())
            } else {
                Err(Error::options(name, format!("must be > 0 and <= {MAX_OPTION:e}, got {x:e}")))
            }
        };
        speed("u_max", self.u_max)?;
        speed("zeta_limit", self.zeta_limit)?;
        if let Some(r) = self.residual_scale {
            speed("residual_scale", r)?;
            if self.mode != Mode::Residual {
                return Err(Error::options(
                    "residual_scale",
                    "applies to mode 'residual' only; use u_max in mode 'replace'",
                ));
            }
        }
        if self.action_repeat == 0 || self.action_repeat > MAX_ACTION_REPEAT {
            return Err(Error::options(
                "action_repeat",
                format!("must be in 1..={MAX_ACTION_REPEAT}, got {}", self.action_repeat),
            ));
        }
        pos("sensing_radius", self.sensing_radius)?;
        pos("success_tol", self.success_tol)?;
        pos("cbf_kappa", self.cbf_kappa)?;
        for (name, x) in
            [("cost_margin", self.cost_margin), ("cbf_margin", self.cbf_margin), ("reset_noise", self.reset_noise)]
        {
            if !(x.is_finite() && (0.0..=MAX_OPTION).contains(&x)) {
                return Err(Error::options(name, format!("must be in [0, {MAX_OPTION:e}], got {x:e}")));
            }
        }
        let dt = sc.sim().dt;
        if self.shield == Shield::Cbf && self.cbf_kappa * dt > 1.0 {
            return Err(Error::options("cbf_kappa", format!("kappa * dt must be <= 1, got {} * {dt}", self.cbf_kappa)));
        }
        if self.shield == Shield::Paper && self.mode != Mode::Replace {
            let mode = match self.mode {
                Mode::Residual => "residual",
                Mode::Steer => "steer",
                Mode::Brace => "brace",
                _ => "saturate",
            };
            return Err(Error::options(
                "shield",
                format!("'paper' adds zeta_i to the policy's u_i, but mode '{mode}' already contains it; use mode 'replace'"),
            ));
        }
        let max_cycles = match self.max_cycles {
            Some(0) => return Err(Error::options("max_cycles", "must be >= 1, got 0")),
            Some(c) if c > MAX_CYCLES => {
                return Err(Error::options("max_cycles", format!("must be <= {MAX_CYCLES}, got {c}")))
            }
            Some(c) => c,
            None => sc.steps,
        };
        let m = sc.num_obstacles();
        let k_obstacles = match self.k_obstacles {
            None => m.min(2),
            Some(k) if k > m => {
                return Err(Error::options("k_obstacles", format!("must be <= the number of obstacles ({m}), got {k}")))
            }
            Some(k) => k,
        };
        Ok(Resolved { controlled, k_obstacles, max_cycles })
    }
}
