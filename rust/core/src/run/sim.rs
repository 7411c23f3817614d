//! Whole runs: a scenario integrated over its horizon, sampled every dt, with metrics.

use crate::error::{Error, Result};
use crate::integrate::{Integrator, WorldState};
use crate::model::dynamics::{law_input, AgentInput, Layout};
use crate::run::controller::Controller;
use crate::run::metrics::{Metrics, Observing, Recorder};
use crate::scenario::LawSampling;
use crate::scenario::Scenario;
use crate::Real;

/// Most values a run records, over all its series: (t_final / dt + 1) samples of 4N + 5 values
/// each (t, p, zeta, gamma, formation error, centroid distance), 400 MB of f64. A longer or
/// larger run is refused before anything is allocated ([`Error::Limit`] on `sim.t_final`): step
/// an env instead, which records nothing.
pub const MAX_RECORDED_VALUES: usize = 50_000_000;

/// The number of values a run of `sc` records, or the limit error.
pub fn recorded_values(sc: &Scenario) -> Result<usize> {
    let samples = sc.steps + 1;
    let per_sample = 4 * sc.num_agents() + 5;
    match samples.checked_mul(per_sample) {
        Some(v) if v <= MAX_RECORDED_VALUES => Ok(v),
        _ => Err(Error::limit(
            "sim.t_final",
            format!(
                "a run records {samples} samples x {per_sample} values ({} robots), more than the limit of \
                 {MAX_RECORDED_VALUES} values (400 MB); shorten sim.t_final, raise sim.dt, or step an env, \
                 which records nothing",
                sc.num_agents()
            ),
        )),
    }
}

/// A finished run: samples at t_k = k dt, k = 0..=steps, flattened row-major.
#[derive(Clone, Debug)]
pub struct Trajectory {
    pub n: usize,
    /// (T,)
    pub t: Vec<Real>,
    /// (T, N, 2)
    pub p: Vec<Real>,
    /// (T, N, 2)
    pub zeta: Vec<Real>,
    /// (T, 2)
    pub gamma: Vec<Real>,
    /// (T,) formation error per sample.
    pub formation_error: Vec<Real>,
    /// (T,) centroid distance to the goal per sample.
    pub centroid_distance: Vec<Real>,
    pub metrics: Metrics,
}

/// A run in progress, advanced in chunks so that a caller can show progress.
pub struct Simulator {
    sc: Scenario,
    state: WorldState,
    integ: Integrator,
    rec: Recorder,
    t: Vec<Real>,
    p: Vec<Real>,
    zeta: Vec<Real>,
    gamma: Vec<Real>,
    held: Vec<AgentInput>,
    controller: Controller,
}

impl Simulator {
    /// Starts a run at the scenario's initial state, under the paper's law; a run over
    /// [`MAX_RECORDED_VALUES`] is an error.
    pub fn new(sc: Scenario) -> Result<Self> {
        Self::build(sc, Controller::Paper)
    }

    /// Starts a run under one of the reference controllers ([`Controller`]).
    pub fn with_controller(sc: &Scenario, controller: Controller) -> Result<Self> {
        Self::build(controller.scenario(sc)?, controller)
    }

    fn build(sc: Scenario, controller: Controller) -> Result<Self> {
        recorded_values(&sc)?;
        let state = WorldState::initial(&sc);
        let integ = Integrator::new(&sc);
        let rec = Recorder::new(&sc, &state.y, &state.active);
        let cap = sc.steps + 1;
        let n = sc.num_agents();
        let mut s = Simulator {
            t: Vec::with_capacity(cap),
            p: Vec::with_capacity(cap * 2 * n),
            zeta: Vec::with_capacity(cap * 2 * n),
            gamma: Vec::with_capacity(cap * 2),
            held: vec![AgentInput::Law; n],
            controller,
            sc,
            state,
            integ,
            rec,
        };
        s.controller.inputs(&s.sc, &s.state.y, &mut s.held);
        s.record();
        Ok(s)
    }

    fn record(&mut self) {
        let l = Layout { n: self.sc.num_agents() };
        let t = self.state.step as Real * self.sc.sim().dt;
        let y = &self.state.y;
        self.t.push(t);
        self.p.extend_from_slice(&y[..l.zeta()]);
        self.zeta.extend_from_slice(&y[l.zeta()..l.gamma()]);
        self.gamma.extend_from_slice(&y[l.gamma()..l.gamma() + 2]);
        self.rec.sample(&self.sc, t, y);
    }

    /// Env steps in the whole run.
    pub fn total_steps(&self) -> usize {
        self.sc.steps
    }

    /// Env steps done so far.
    pub fn steps_done(&self) -> usize {
        self.state.step as usize
    }

    /// Advances up to `k` env steps (fewer at the end of the horizon); returns how many were done.
    pub fn run(&mut self, k: usize) -> Result<usize> {
        let todo = k.min(self.sc.steps - self.steps_done());
        // `law_sampling` applies to the paper's law; held baselines recompute at each step.
        let hold_law = self.sc.sim().law_sampling == LawSampling::ZeroOrderHold
            && matches!(self.controller, Controller::Paper | Controller::PaperNoIntegral);
        for _ in 0..todo {
            if hold_law {
                for i in 0..self.sc.num_agents() {
                    self.held[i] = AgentInput::Replace(law_input(&self.sc, &self.state.y, i));
                }
                self.integ.invalidate();
            } else if self.controller.held() {
                self.controller.inputs(&self.sc, &self.state.y, &mut self.held);
                self.integ.invalidate();
            }
            let mut obs = Observing { sc: &self.sc, rec: &mut self.rec };
            self.integ.advance(&self.sc, &mut self.state, &self.held, &mut obs)?;
            self.record();
        }
        Ok(todo)
    }

    /// Runs to the horizon if needed and returns the trajectory and metrics.
    pub fn finish(mut self) -> Result<Trajectory> {
        let rest = self.sc.steps - self.steps_done();
        self.run(rest)?;
        let t_end = self.state.step as Real * self.sc.sim().dt;
        let fe = self.rec.formation_error.clone();
        let cd = self.rec.centroid_distance.clone();
        let metrics = self.rec.finish(&self.sc, t_end, &self.state.y, self.integ.stats);
        Ok(Trajectory {
            n: self.sc.num_agents(),
            t: self.t,
            p: self.p,
            zeta: self.zeta,
            gamma: self.gamma,
            formation_error: fe,
            centroid_distance: cd,
            metrics,
        })
    }

    /// Metrics of the run up to now (the horizon's metrics once all steps are done).
    pub fn metrics_so_far(&self) -> Metrics {
        let t_end = self.state.step as Real * self.sc.sim().dt;
        self.rec.clone().finish(&self.sc, t_end, &self.state.y, self.integ.stats)
    }

    /// The scenario being run.
    pub fn scenario(&self) -> &Scenario {
        &self.sc
    }
}

/// Runs a scenario over its horizon.
pub fn simulate(sc: &Scenario) -> Result<Trajectory> {
    Simulator::new(sc.clone())?.finish()
}

/// Runs a scenario over its horizon under a reference controller.
pub fn simulate_with(sc: &Scenario, controller: Controller) -> Result<Trajectory> {
    Simulator::with_controller(sc, controller)?.finish()
}
